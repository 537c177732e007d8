# What a run writes into its run dir (Hydra's outputs/<date>/<time> or hydra.run.dir=...).
name: default
csv: true                 # metrics.csv, one row per logged iteration (appended on resume)
tensorboard: true         # tb/ event files: tensorboard --logdir outputs
log_interval: 1           # iterations between log rows
checkpoint_interval: 10   # iterations between checkpoints/last.pt (also written at the end and on Ctrl-C)
episode_window: 100       # success rate / mean return over the last this-many episodes (paper: 100)
progress_bar: true        # tqdm with env steps/s, success rate, mean episode return
plots: true               # training_curves.png at the end (smoothed as the paper, w_s = 0.9)
