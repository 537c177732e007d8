"""Test-session settings."""

import torch

# The suite's tensors are small (a few envs, 128-wide MLPs): one intra-op thread is as fast, and it keeps
# torch's thread pool from spin-waiting against Warp's CPU kernels (or a busy machine) on 2-core CI runners.
torch.set_num_threads(1)
