"""Grid search of the three cylinder reference lengths (where q = 0 lies) against the paper's appendix-A table.

Usage: python scripts/fit_reference_lengths.py   (prints the best candidates; ~1 min on a CPU core)

Goal per table row (rock at the band's middle): bucket tip 1.5 m beyond the rock centre (-x), 1.0 m above the soil,
tip pointing down (angle from vertical 0 deg; forward = negative). Hard constraints: every row inside the strokes,
the tip beyond the band's far edge by the rock half size + 0.3 m and >= 0.5 m above the soil, the pin above the
rock top. The machine's pins and strokes stay as in conf/machine/cat365.yaml; only reference_length changes.
"""
import copy

import numpy as np
from omegaconf import OmegaConf

from rockrl.config import compose
from rockrl.util.errors import ConfigError
from rockrl.sim.excavator import Excavator, ExcavatorParams

SURFACE_Z = -1.30


def table_rows(machine: dict, refs) -> np.ndarray:
    """(rows, 4): tip x, tip z, tip angle from vertical (deg, + toward the machine), pin z."""
    d = copy.deepcopy(machine)
    for name, r in zip(("boom", "arm", "bucket"), refs):
        d["cylinders"][name]["reference_length"] = float(r)
    exc = Excavator(ExcavatorParams.from_cfg(d))  # ConfigError when a row leaves the strokes
    out = []
    for q in machine["initial_configuration"]["q"]:
        k = exc.forward_kinematics(np.array(q))
        if not k["valid"]:
            raise ConfigError("linkage does not close")
        tip, pin = k["bucket_tip"], k["bucket_pin"]
        d_tip = tip - pin
        out.append((tip[0], tip[1], np.degrees(np.arctan2(d_tip[0], -d_tip[1])), pin[1]))
    return np.array(out)


def main():
    machine = OmegaConf.to_container(compose([]).machine, resolve=True)
    edges = list(machine["initial_configuration"]["lower_edges"])
    far = np.array(edges + [edges[-1]])
    mid = np.array([edges[0] + 0.25] + [e - 0.25 for e in edges])
    cyl = machine["cylinders"]
    rows = np.array(machine["initial_configuration"]["q"])
    # every row inside the strokes <=> retracted - ref <= min(row q) and max(row q) <= extended - ref
    ranges = [np.round(np.arange(cyl[n]["retracted_length"] - rows[:, i].min(), cyl[n]["extended_length"]
                                 - rows[:, i].max() + 1e-9, 0.05), 2) for i, n in enumerate(("boom", "arm", "bucket"))]
    def search(grids):
        found = []
        for rb in grids[0]:
            for ra in grids[1]:
                for rk in grids[2]:
                    try:
                        R = table_rows(machine, (rb, ra, rk))
                    except ConfigError:
                        continue
                    h = R[:, 1] - SURFACE_Z
                    if not (np.all(R[:, 0] < far - 0.9) and np.all(h > 0.5) and np.all(R[:, 3] > SURFACE_Z + 1.6)):
                        continue
                    cost = np.sum((mid - R[:, 0] - 1.5) ** 2) + np.sum((h - 1.0) ** 2) + np.sum((R[:, 2] / 30) ** 2)
                    found.append((cost, rb, ra, rk))
        return sorted(found)

    coarse = search(ranges)
    # refine around the best coarse point on a 1 cm grid
    found = search([np.round(r + np.arange(-0.05, 0.051, 0.01), 2) for r in coarse[0][1:]])
    for cost, *refs in found[:5]:
        print(f"cost {cost:.2f} reference lengths {np.round(refs, 2).tolist()}")
        print(np.round(table_rows(machine, refs), 2))


if __name__ == "__main__":
    main()
