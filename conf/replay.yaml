# Re-render recorded episodes: `python -m rockrl.replay episode=PATH.npz` or `'episode=[a.npz,b.npz]'`
# (rockrl/replay.py; `python -m rockrl.replay PATH.npz ...` is read as episode=...). Config of the replay entry
# point only: an episode file holds everything it renders.
defaults:
  - override hydra/job_logging: disabled    # writes only the videos
  - override hydra/hydra_logging: disabled
  - _self_

episode: null          # an episode .npz (rockrl.teleop, evaluate video=true), or a list of them
out: null              # output folder; null = next to each episode
formats: [mp4, gif]    # mp4 and/or gif
colour_by: speed       # speed | depth
fps: null              # frames per second; null = real time

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
