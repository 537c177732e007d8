"""rockrl: learn to capture large rocks with a standard excavator bucket on GPU DEM soil.

Pipeline: conf/ (Hydra) -> rockrl.task.env.RockCaptureEnv (TorchRL) -> rockrl.sim.World (Warp kernels).
`rockrl.sim` knows nothing of torch or RL; `rockrl.task.env` knows nothing of PPO; entry points compose.
"""

import time

__version__ = "0.1.0"
IMPORTED_AT = time.perf_counter()  # s: the entry points' start-up figures count from here (rockrl.train)
