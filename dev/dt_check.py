"""Time-step fidelity check of the soil DEM at several dt_fraction values (docs/dt_study.md).

    PYTHONPATH=. python dev/dt_check.py [--fractions 0.1,0.15,0.2,0.25] [--out dt_check.json] [--no-bed]

Per material (dirt, sand) at the default fidelity's radius (0.08 m, polydispersity 0.10), dt = f * t_c of the
lightest pair (material.stable_dt):
  * binary normal collision of the two lightest spheres, production normal law (restitution e, no friction):
    measured restitution vs e; the undamped (e = 1) peak overlap vs v0 / omega and the energy error;
  * resting column: 12 lightest spheres stacked on the bed bottom under gravity with the production contact
    materials (friction, rolling, cohesion), released at touching: max overlap vs the static bottom-contact
    overlap (12 m g + cohesion) / k, residual speed after 1 s; the same column undamped (e = 1, no friction,
    no cohesion): total-energy drift over 1 s;
  * 3-D packing: the cached production bed (settled at dt 0.1 t_c, sim=default; --own-bed: also the bank settled
    at the candidate dt) run 0.6 s at the candidate dt: mean grain speed every 0.1 s, max speed, max overlap, health flags (a dt beyond the packing's stability limit blows up here).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from rockrl.config import compose
from rockrl.sim.bed import BedBank
from rockrl.sim.contact import make_contact_material
from rockrl.sim.dem import SoilDEM
from rockrl.sim.materials import SoilMaterial, load_material_cfg

G = 9.81
BOX = dict(x_min=-5.0, x_max=5.0, y_half_width=5.0, depth=5.0, surface_z=0.0)  # bottom at z = -5


def material(name, f, radius=0.08, poly=0.10, contact_damping="explicit"):
    return SoilMaterial.from_cfg(load_material_cfg(name), radius, poly, f, contact_damping)


def binary(mat, e, v0=0.5, phases=8):
    """Over ``phases`` initial gaps (contact onset at different fractions of a step): mean, min, max."""
    runs = [_binary(mat, e, v0, gap=1e-5 + 0.5 * v0 * mat.stable_dt * k / phases) for k in range(phases)]
    out = {"e_target": e}
    for key in ("e_measured", "e_rel_error", "peak_overlap_rel", "contact_steps", "energy_ratio"):
        vals = [r[key] for r in runs]
        out[key] = float(np.mean(vals))
        out[key + "_min"], out[key + "_max"] = float(np.min(vals)), float(np.max(vals))
    return out


def _binary(mat, e, v0, gap):
    r = mat.min_radius
    cm = make_contact_material(mat.k_normal, e, mat.soil_soil.k_tangential_ratio, 0.0)
    dem = SoilDEM(1, 2, mat, BOX, gravity=(0.0, 0.0, 0.0))  # dt = material.stable_dt
    dem.soil_soil = cm
    dem.set_state(np.array([[-r - gap, 0, 0], [r + gap, 0, 0]]), np.array([[0.5 * v0, 0, 0], [-0.5 * v0, 0, 0]]),
                  radius=np.array([r, r]))
    m = mat.mass_of(r)
    m_eff = 0.5 * m
    ov_max, steps_in = 0.0, 0
    steps = int(3 * mat.contact_time / dem.dt) + 20
    for _ in range(steps):
        dem.substep()
        p = dem.pos.numpy()
        ov = 2 * r - (p[1, 0] - p[0, 0])
        ov_max = max(ov_max, ov)
        steps_in += int(ov > 0)
    v = dem.vel.numpy()
    e_meas = (v[1, 0] - v[0, 0]) / v0
    omega = math.sqrt(mat.k_normal / m_eff)
    ke0 = 0.5 * m_eff * v0 ** 2
    ke1 = 0.5 * m_eff * (v[1, 0] - v[0, 0]) ** 2
    return {"e_measured": float(e_meas), "e_rel_error": float(e_meas / e - 1),
            "peak_overlap_rel": float(ov_max / (v0 / omega)), "contact_steps": steps_in,
            "energy_ratio": float(ke1 / ke0)}


def column(mat, n=12, seconds=1.0, undamped=False):
    r = mat.min_radius
    dem = SoilDEM(1, n, mat, BOX, {"neighbor": {"max_speed": 2.0}})
    if undamped:
        el = make_contact_material(mat.k_normal, 1.0, mat.soil_soil.k_tangential_ratio, 0.0)
        dem.soil_soil = dem.soil_ground = dem.soil_wall = el
    z0 = -5.0 + r
    pos = np.array([[0.0, 0.0, z0 + 2 * r * i] for i in range(n)])
    dem.set_state(pos, radius=np.full(n, r))
    m = mat.mass_of(r)
    k = mat.k_normal

    def energy():
        st = dem.state_numpy()
        p, v = st["pos"][0].astype(np.float64), st["vel"][0].astype(np.float64)
        ke = 0.5 * m * float((v ** 2).sum())
        pe = m * G * float(p[:, 2].sum())
        el = 0.0
        ovb = max(0.0, r - (p[0, 2] + 5.0))
        el += 0.5 * k * ovb ** 2
        for i in range(n - 1):
            ov = max(0.0, 2 * r - (p[i + 1, 2] - p[i, 2]))
            el += 0.5 * k * ov ** 2
        return ke + pe + el

    e0 = energy()
    steps = int(round(seconds / dem.dt))
    chunk = max(1, steps // 50)
    ov_max, drift = 0.0, 0.0
    done = 0
    while done < steps:
        dem.simulate(chunk)
        done += chunk
        ov_max = max(ov_max, float(dem.max_overlap()[0]))
        drift = max(drift, abs(energy() - e0))
    st = dem.state_numpy()
    speed = np.linalg.norm(st["vel"][0], axis=1)
    static = (n * m * G + (0.0 if undamped else mat.soil_ground.cohesion_force)) / k
    e_scale = n * m * G * (2 * r * n) / 2  # potential energy of the column above the bottom
    out = {"max_overlap_m": ov_max, "max_overlap_over_static": ov_max / static,
           "max_overlap_over_radius": ov_max / r, "final_max_speed": float(speed.max()),
           "health": int(dem.health().numpy()[0])}
    if undamped:
        out["energy_drift_rel"] = drift / e_scale
    return out


def packing(mat, name, seconds=0.6, settled_at=0.1, bed_damping="explicit"):
    """``bed_damping``: the contact damping the bank was settled with (the 0.1 bed: explicit, the production one)."""
    cfg = compose(["sim=default", f"material={name}", f"sim.dt_fraction={settled_at}",
                   f"sim.contact_damping={bed_damping}"])
    base = SoilMaterial.from_cfg(cfg.material, cfg.sim.particle.radius, cfg.sim.particle.polydispersity, settled_at,
                                 bed_damping)
    bank = BedBank.get_or_build(base, cfg.sim)
    ne = min(2, bank.size)
    dem = SoilDEM(ne, bank.particles_per_env, mat, cfg.sim.bed, cfg.sim)
    dem.set_state(bank.pos[:ne], bank.vel[:ne], bank.omega[:ne], bank.radius[:ne])
    steps = int(round(seconds / dem.dt))
    t0 = time.time()
    series = []
    for k in range(6):
        dem.simulate(steps // 6)
        series.append(float(np.linalg.norm(dem.vel.numpy(), axis=1).mean()))
    wall = time.time() - t0
    st = dem.state_numpy()
    speed = np.linalg.norm(st["vel"], axis=2)
    return {"particles_per_env": bank.particles_per_env, "envs": ne, "steps": steps, "wall_s": wall,
            "settled_at": settled_at, "mean_speed_series": series,
            "mean_speed": float(speed.mean()), "max_speed": float(speed.max()),
            "max_overlap_over_radius": float(dem.max_overlap().max() / mat.particle_radius),
            "health": [int(h) for h in dem.health().numpy()]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fractions", default="0.1,0.15,0.2,0.25")
    ap.add_argument("--out", default="dt_check.json")
    ap.add_argument("--no-bed", action="store_true")
    ap.add_argument("--own-bed", action="store_true", help="also the bed bank settled at the candidate dt "
                    "(built and cached on first use, ~1 min each on CPU)")
    ap.add_argument("--contact-damping", default="explicit", choices=("explicit", "implicit"),
                    help="sim.contact_damping of the candidate (the own bed is settled with it too)")
    ap.add_argument("--materials", default="dirt,sand")
    a = ap.parse_args()
    res = {}
    for name in a.materials.split(","):
        for f in [float(x) for x in a.fractions.split(",")]:
            mat = material(name, f, contact_damping=a.contact_damping)
            row = {"dt_s": mat.stable_dt, "substeps_60hz": math.ceil((1 / 60) / mat.stable_dt),
                   "binary_production": binary(mat, mat.restitution),
                   "binary_undamped": binary(mat, 1.0),
                   "column": column(mat), "column_undamped": column(mat, undamped=True)}
            if not a.no_bed:
                row["packing"] = packing(mat, name)
                if a.own_bed:
                    row["packing_own_bed"] = packing(mat, name, settled_at=f, bed_damping=a.contact_damping)
            res[f"{name}@{f}"] = row
            print(name, f, json.dumps(row), flush=True)
    with open(a.out, "w") as fh:
        json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
