"""Dump a short deterministic simulation (world at sim=ci with a rock landing on the soil; a calibration rig
substep sequence is covered by the world's SoilDEM) to an .npz, to compare two code versions bitwise.

    PYTHONPATH=. python scripts/bitwise_check.py OUT.npz [overrides ...]
"""
from __future__ import annotations

import sys

import numpy as np

from rockrl.config import compose
from rockrl.sim.world import World


def main():
    out = sys.argv[1]
    w = World(compose(["sim=ci", *sys.argv[2:]]), device="cpu", num_envs=2)
    w.reset_all_default(rock_x=-9.5)
    for _ in range(40):  # 0.67 s: the rock drops 0.5 m and lands on the grains
        w.step()
    st = w.soil.state_numpy()
    arrays = {k: np.asarray(v) for k, v in st.items()}
    arrays.update(rock_pos=w.rock_pos.numpy(), rock_vel=w.rock_vel.numpy(), rock_omega=w.rock_omega.numpy(),
                  tspring=w.soil.nbr_tspring.numpy(), force=w.soil.force.numpy())
    np.savez(out, **arrays)
    print(out, {k: v.shape for k, v in arrays.items()}, "substeps", w.substeps)


if __name__ == "__main__":
    main()
