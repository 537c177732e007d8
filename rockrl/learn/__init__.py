"""Learning: PPO networks, loss and update (TorchRL), demonstrations and expert labels, multi-GPU ranks, and the
Gymnasium / Stable-Baselines3 bridge. Imports the task layer, never the entry points."""
