# What a run writes into its run dir (Hydra's outputs/<date>/<time> or hydra.run.dir=...).
name: default
csv: true                 # metrics.csv, one row per logged iteration (appended on resume)
tensorboard: true         # tb/ event files: tensorboard --logdir outputs
# Experiment trackers beside them (rockrl.util.tracking, TorchRL's loggers; pip install rockrl[tracking]): [wandb],
# [mlflow] or both. They get the same rows, the config, and from rockrl.evaluate the scenario table and videos.
trackers: []
wandb:
  project: rockrl
  entity: null            # your W&B team or user (null: your default)
  offline: false          # true: no network; `wandb sync <run dir>/wandb/offline-run-*` later
mlflow:
  tracking_uri: null      # an MLflow server (http://host:5000) or database (sqlite:///mlflow.db); null: $MLFLOW_TRACKING_URI
log_interval: 1           # iterations between log rows
checkpoint_interval: 10   # iterations between checkpoints/last.pt (also written at the end and on Ctrl-C)
checkpoint_wall_s: []     # wall-clock marks (s, cumulative over resumes): checkpoints/wall_<s>s.pt once each is passed,
                          # e.g. [600, 1200] for the policy after 10 and 20 minutes of training
episode_window: 100       # success rate / mean return over the last this-many episodes (paper: 100)
progress_bar: true        # tqdm with env steps/s, success rate, mean episode return
plots: true               # training_curves.png at the end (smoothed as the paper, w_s = 0.9)
# Validation (rockrl.train; off at 0): every validate_interval iterations the deterministic policy (the Gaussian's
# mean, as rockrl.evaluate runs it) plays validate_episodes fixed episodes (env seed validate_seed, the same ones
# each time, distinct from training's) in an env of validate_envs envs; val_success / val_return go to metrics.csv
# and tensorboard, and the best so far (success, then return) to checkpoints/best.pt + best.json. Why: PPO's
# deterministic success moves by several points between checkpoints (RESULTS.md), more than its training window shows.
validate_interval: 0      # iterations; 0 = off
validate_envs: 16         # envs of the validation env (on a GPU: e.g. 256)
validate_episodes: 16     # episodes per validation (a multiple of validate_envs: whole batches)
validate_seed: 1000000    # env seed of the validation episodes
