"""The task on top of the simulator: the TorchRL env (observation, action, episode), the paper's reward,
per-episode randomisation, sim-to-real realism, safety metrics and the scripted controllers. Knows nothing of PPO."""
