"""The simulator, Warp only (no torch, no RL): contact law, materials, soil DEM, settled beds, rock and bucket
geometry, the excavator, and the World that couples them for N envs."""
