"""Fit of a preset's particle block to its macro table: ``python -m rockrl.calibrate material=dirt fit=true``.

The fitted quantities are the Mohr-Coulomb parameters of the direct shear test (rockrl.calibrate): the peak
friction angle phi (rad) and the cohesion c (Pa), against the table's ``internal_friction_rad`` and
``cohesion_pa``. The particle parameters varied are those SoilDEM can change per env -- the inter-particle
friction (``particle.friction``, through SoilDEM.friction_scale), ``particle.cohesion_scale`` (through
SoilDEM.cohesion_scale) and the rolling friction (``particle.rolling_friction``, through SoilDEM.rolling_scale)
-- so a whole CMA-ES generation is ONE batched SoilDEM: candidate k owns envs
[k S, (k + 1) S), the same S = seeds x normal stresses specimens as every other candidate (common random
numbers: the candidates differ by their parameters only, not by their packings).

The specimens are prepared (rained and settled, rockrl.sim.bed) once, at the start parameters; a candidate's
parameters act from the consolidation on. A bed of the fitted preset is settled at the fitted values, so the
fitted preset's own check (``python -m rockrl.calibrate material=<fitted>``) is the confirmation.

Optimiser: CMA-ES (the ``cma`` package) on x = log(value / start value) per parameter, box-bounded; the start
is the first candidate of the first generation (it is measured, and reported as "start"). Objective: the sum
of ((measured - table) / tolerance)^2 over the matched quantities (``fitting.match``: phi and c), measured as
the mean over the specimen seeds (one Mohr-Coulomb fit per seed); the report gives the 95 % interval of that
mean and says whether it is inside the tolerance (else the seeds do not resolve the table: run more). The fit stops at the first generation whose best candidate is within the
tolerances, or after ``fitting.max_generations``; the result is the best candidate of the whole history.

Stiffness (``fitting.stiffness: true``): then ``particle.stiffness_scale`` s (the multiplier on the mapped k_n) is
fitted to the table's Young's modulus with the oedometer (rockrl.calibrate.oedometer), at the shear fit's values.
k_n sets the time step, which is global to a SoilDEM, so these candidates run one after another, not batched: a
secant on log E against log s (:func:`fit_stiffness`; the first step assumes E ~ s^0.5, between the x1.31 and x1.60
that twice k_n gave dirt and sand, CALIBRATION.md). The report gives each candidate's dt and DEM substeps per 60 Hz
control step, which grow as sqrt(s) and divide the env-steps/s by about as much. The shear fit ran at the start
stiffness: the fitted preset's own check (``python -m rockrl.calibrate material=<fitted>``) confirms both together.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from rockrl.calibrate import material_variant, mohr_coulomb, oedometer, prepare_specimen, shear_box, shear_levels
from rockrl.sim.materials import SoilMaterial
from rockrl.util.console import say
from rockrl.util.errors import require
from rockrl.util.jsonio import write_json

# fitted particle key -> SoilDEM per-env multiplier that realises it
PER_ENV_SCALE = {"friction": "friction_scale", "cohesion_scale": "cohesion_scale", "rolling_friction": "rolling_scale"}


def fit_tolerances(material: SoilMaterial, tol) -> tuple[float, float]:
    """(phi tolerance rad, c tolerance Pa): c +- ``cohesion_fraction`` of the table, or +- ``cohesion_pa_below_1kpa``
    where the table's c < 1 kPa."""
    c = material.bulk_cohesion_pa
    c_tol = float(tol["cohesion_fraction"]) * c if c >= 1000.0 else float(tol["cohesion_pa_below_1kpa"])
    return float(tol["friction_angle_rad"]), c_tol


MATCHED = ("friction_angle_rad", "cohesion_pa")


def misfits(phi: float, c: float, material: SoilMaterial, tol) -> dict:
    """(measured - table) / tolerance of phi (rad) and c (Pa): |value| <= 1 is within tolerance."""
    phi_tol, c_tol = fit_tolerances(material, tol)
    return {"friction_angle_rad": (phi - material.internal_friction_angle) / phi_tol,
            "cohesion_pa": (c - material.bulk_cohesion_pa) / c_tol}


def objective(misfit: dict, match) -> float:
    """Sum of the squared misfits of the matched quantities (``fitting.match``)."""
    return float(sum(misfit[k] ** 2 for k in match))


def fit_params(material: SoilMaterial, names) -> list[str]:
    """The particle keys to fit, checked: per-env in SoilDEM, with a start value > 0 (the scale is relative to
    it); cohesion_scale is dropped for a cohesionless table (its cohesion force is 0: no scale changes it)."""
    names = [str(n) for n in names]
    for n in names:
        require(n in PER_ENV_SCALE, "fitting.params", f"entries must be one of {sorted(PER_ENV_SCALE)} "
                "(SoilDEM's per-env parameters)", n)
    if material.bulk_cohesion_pa <= 0.0:
        names = [n for n in names if n != "cohesion_scale"]
    require(len(names) >= 1, "fitting.params", "nothing to fit", names)
    for n in names:
        require(getattr(material, n) > 0.0, f"material.particle.{n}", "must be > 0 to be fitted", getattr(material, n))
    return names


def ci95(x) -> float:
    """Half-width of the 95 % interval of the mean of ``x`` (Student t; nan for a single value)."""
    from scipy.stats import t

    x = np.asarray(x, float)
    return float(t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


class ShearBatch:
    """Prepared direct-shear specimens (seeds x normal stresses) and their batched measurement.

    ``measure(values)``: values (K, len(params)) particle values of K candidates -> (per candidate the mean
    phi (rad) and c (Pa) over the seeds, their standard deviations and the per-seed fits; whether the run
    stayed healthy); all K S envs run in one SoilDEM.
    """

    def __init__(self, material: SoilMaterial, sim_cfg, shear_cfg, params, seeds: int, seed: int, device: str):
        require(seeds >= 1, "fitting.seeds", "must be >= 1", seeds)
        self.material, self.sim_cfg, self.cfg, self.device = material, sim_cfg, shear_cfg, device
        self.params = list(params)
        self.levels = shear_levels(shear_cfg)
        self.seeds = int(seeds)
        self.stresses = self.levels * self.seeds  # env j: seed index j // levels, level j % levels
        L, W, H = float(shear_cfg.length), float(shear_cfg.width), float(shear_cfg.height)
        self.spec = prepare_specimen(material, sim_cfg, L, W, H, [seed + j for j in range(len(self.stresses))],
                                     device)
        self.start = np.array([getattr(material, p) for p in self.params], float)

    @property
    def specimens(self) -> int:
        return len(self.stresses)

    def measure(self, values) -> tuple[list[dict], bool]:
        values = np.atleast_2d(np.asarray(values, float))
        k, s = values.shape[0], self.specimens
        spec = {"pos": np.tile(self.spec["pos"], (k, 1, 1)), "radius": np.tile(self.spec["radius"], (k, 1))}
        scales = {name: np.ones(k * s) for name in PER_ENV_SCALE.values()}
        for j, p in enumerate(self.params):
            scales[PER_ENV_SCALE[p]] = np.repeat(values[:, j] / self.start[j], s)
        sh = shear_box(self.material, self.sim_cfg, self.cfg, spec, self.stresses * k, self.device,
                       scales=scales)
        n = len(self.levels)
        out = []
        for c in range(k):
            fits = [mohr_coulomb(sh["sigma_peak"][c * s + i * n: c * s + (i + 1) * n],
                                 sh["tau_peak"][c * s + i * n: c * s + (i + 1) * n]) for i in range(self.seeds)]
            phi = np.array([f[0] for f in fits])
            coh = np.array([f[1] for f in fits])
            out.append({"values": {p: float(values[c, j]) for j, p in enumerate(self.params)},
                        "friction_angle_rad": float(phi.mean()), "cohesion_pa": float(coh.mean()),
                        "friction_angle_std_rad": float(phi.std(ddof=1)) if len(phi) > 1 else float("nan"),
                        "cohesion_std_pa": float(coh.std(ddof=1)) if len(coh) > 1 else float("nan"),
                        "ci95_friction_angle_rad": ci95(phi), "ci95_cohesion_pa": ci95(coh),
                        "per_seed": [{"friction_angle_rad": f[0], "cohesion_pa": f[1], "r2": f[2]} for f in fits]})
        return out, bool(sh["healthy"])


def fit_particles(cfg: DictConfig, material: SoilMaterial, device: str) -> dict:
    """CMA-ES over the particle block (module docstring); returns the fit's record (calibration.json)."""
    import cma

    fc = cfg.fitting
    size = str(cfg.size)
    require(size in cfg.sizes, "size", f"must be one of {sorted(cfg.sizes)}", size)
    sz = cfg.sizes[size]
    shear_cfg = OmegaConf.merge(sz.shear, sz.get("fit_shear") or {})
    params = fit_params(material, fc.params)
    tol = OmegaConf.to_container(fc.tolerance, resolve=True)
    match = [str(k) for k in fc.match]
    for k in match:
        require(k in MATCHED, "fitting.match", f"entries must be one of {MATCHED}", k)
    popsize, max_gen = int(fc.popsize), int(fc.max_generations)
    require(popsize >= 2, "fitting.popsize", "must be >= 2", popsize)
    require(max_gen >= 1, "fitting.max_generations", "must be >= 1", max_gen)
    t0 = time.perf_counter()
    batch = ShearBatch(material, cfg.sim, shear_cfg, params, int(fc.seeds), int(cfg.seed), device)
    lo, hi = [], []
    for p, v in zip(params, batch.start):
        b = [float(x) for x in fc.bounds[p]]
        require(0.0 < b[0] <= v <= b[1], f"fitting.bounds.{p}", f"must hold the start value {v} and be > 0", b)
        lo.append(math.log(b[0] / v))
        hi.append(math.log(b[1] / v))
    es = cma.CMAEvolutionStrategy(np.zeros(len(params)), float(fc.sigma0),
                                  {"popsize": popsize, "bounds": [lo, hi], "seed": int(fc.cma_seed), "verbose": -9})
    es.inject([np.zeros(len(params))], force=True)  # measure the start itself first
    history, best = [], None
    for g in range(max_gen):
        xs = es.ask()
        values = batch.start[None] * np.exp(np.asarray(xs))
        t_gen = time.perf_counter()
        cands, healthy = batch.measure(values)
        for c in cands:
            c["misfit"] = misfits(c["friction_angle_rad"], c["cohesion_pa"], material, tol)
            c["objective"] = objective(c["misfit"], match)
            c["within_tolerance"] = all(abs(c["misfit"][k]) <= 1.0 for k in match)
        es.tell(xs, [c["objective"] for c in cands])
        gen_best = min(cands, key=lambda c: c["objective"])
        best = gen_best if best is None or gen_best["objective"] < best["objective"] else best
        history.append({"generation": g, "wall_s": time.perf_counter() - t_gen, "healthy": healthy,
                        "candidates": cands})
        say(f"fit {material.name} generation {g}: " + "; ".join(
            ", ".join(f"{p} {v:.3f}" for p, v in c["values"].items())
            + f" -> phi {c['friction_angle_rad']:.3f} rad, c {c['cohesion_pa']:.0f} Pa" for c in cands))
        if best["within_tolerance"]:
            break
    phi_tol, c_tol = fit_tolerances(material, tol)
    # the fit resolves the table only where the mean's 95 % interval is inside the tolerance (else: more seeds)
    resolved = all(best[f"ci95_{k}"] <= {"friction_angle_rad": phi_tol, "cohesion_pa": c_tol}[k] for k in match)
    return {
        "resolved": resolved,
        "material": material.name, "size": size, "device": device, "fit": True,
        "params": params, "match": match, "start": history[0]["candidates"][0], "fitted": best,
        "within_tolerance": bool(best["within_tolerance"]),
        "targets": {"friction_angle_rad": material.internal_friction_angle, "cohesion_pa": material.bulk_cohesion_pa},
        "tolerance": {"friction_angle_rad": phi_tol, "cohesion_pa": c_tol},
        "seeds": batch.seeds, "normal_stresses_pa": batch.levels,
        "envs_per_generation": popsize * batch.specimens, "particles_per_env": int(batch.spec["pos"].shape[1]),
        "shear": OmegaConf.to_container(shear_cfg, resolve=True),
        "generations": history, "wall_s": time.perf_counter() - t0,
    }


def fit_stiffness(material: SoilMaterial, measure, start: float, bounds, tolerance_fraction: float, max_evals: int,
                  control_hz: float = 60.0, first_slope: float = 0.5) -> dict:
    """Fit ``particle.stiffness_scale`` s so that ``measure(m)`` (Young's modulus, Pa, of ``material`` at scale s:
    ``m`` = material_variant(material, stiffness_scale=s)) meets the table's E within
    +- ``tolerance_fraction``: from ``start``, steps s <- s (E_table / E)^(1 / b) with b the log-log slope of the last
    two candidates (``first_slope`` for the first step; clipped to [0.05, 2] against noise), s kept within
    ``bounds``, at most ``max_evals`` measurements. Returns the candidates (s, E, misfit, dt, substeps per control
    step), the best one (smallest |log(E / E_table)|) and whether it is within the tolerance."""
    lo, hi = (float(b) for b in bounds)
    require(0.0 < lo <= float(start) <= hi, "fitting.bounds.stiffness_scale",
            f"must hold the start value {start} and be > 0", list(bounds))
    require(int(max_evals) >= 1, "fitting.stiffness_evals", "must be >= 1", max_evals)
    target = float(material.youngs_modulus)
    require(target > 0.0, "material.macro.youngs_modulus_pa", "must be > 0 to fit the stiffness", target)
    evals, s = [], float(start)
    for _ in range(int(max_evals)):
        m = material_variant(material, stiffness_scale=s)
        E = float(measure(m))
        evals.append({"stiffness_scale": s, "youngs_modulus_pa": E, "misfit": (E / target - 1.0) / tolerance_fraction,
                      "dt_s": m.stable_dt, "substeps_per_control_step": m.substeps_per(1.0 / control_hz)})
        if abs(E / target - 1.0) <= tolerance_fraction:
            break
        slope = first_slope
        if len(evals) >= 2:
            a, b = evals[-2], evals[-1]
            slope = math.log(b["youngs_modulus_pa"] / a["youngs_modulus_pa"]) / math.log(
                b["stiffness_scale"] / a["stiffness_scale"])
            slope = min(max(slope, 0.05), 2.0)
        s_next = min(max(s * (target / E) ** (1.0 / slope), lo), hi)
        if s_next == s:  # at a bound, and the table lies beyond it
            break
        s = s_next
    best = min(evals, key=lambda c: abs(math.log(c["youngs_modulus_pa"] / target)))
    return {"target_pa": target, "tolerance_fraction": float(tolerance_fraction), "candidates": evals, "fitted": best,
            "within_tolerance": abs(best["youngs_modulus_pa"] / target - 1.0) <= tolerance_fraction,
            "substeps_ratio": best["substeps_per_control_step"] / evals[0]["substeps_per_control_step"]}


def fitted_preset(material_cfg, fitted_values: dict) -> dict:
    """The material file's content with the fitted particle values (plain dict, ready for YAML)."""
    out = OmegaConf.to_container(material_cfg, resolve=True)
    for k, v in fitted_values.items():
        out["particle"][k] = round(float(v), 4)
    return out


def fit_report(res: dict) -> str:
    """Markdown: start, fitted, targets, then each generation's candidates."""
    t, tol = res["targets"], res["tolerance"]
    rows = [f"fit of {res['material']} (size {res['size']}, device {res['device']}): {', '.join(res['params'])}; "
            f"{res['seeds']} seeds x {len(res['normal_stresses_pa'])} normal stresses per candidate, "
            f"{res['envs_per_generation']} envs per generation; wall {res['wall_s']:.0f} s", "",
            "| | " + " | ".join(res["params"]) + " | phi (rad) | c (Pa) |",
            "|---|" + "---|" * (len(res["params"]) + 2)]

    def row(label, c):
        return (f"| {label} | " + " | ".join(f"{c['values'][p]:.4f}" for p in res["params"])
                + f" | {c['friction_angle_rad']:.3f} +- {c['friction_angle_std_rad']:.3f}"
                f" | {c['cohesion_pa']:.0f} +- {c['cohesion_std_pa']:.0f} |")

    rows += [row("start", res["start"]), row("fitted", res["fitted"]),
             f"| table | " + " | ".join("-" for _ in res["params"])
             + f" | {t['friction_angle_rad']:.3f} +- {tol['friction_angle_rad']:.3f}"
             f" | {t['cohesion_pa']:.0f} +- {tol['cohesion_pa']:.0f} |", "",
             f"matched: {', '.join(res['match'])}; within tolerance: {'yes' if res['within_tolerance'] else 'NO'} "
             "(means over seeds; +- is the seed standard deviation); 95 % interval of the fitted mean: phi +- "
             f"{res['fitted']['ci95_friction_angle_rad']:.3f} rad, c +- {res['fitted']['ci95_cohesion_pa']:.0f} Pa: "
             + ("inside the tolerance" if res["resolved"] else "WIDER than the tolerance (run more fitting.seeds)"),
             "", "history:"]
    for g in res["generations"]:
        rows.append(f"* generation {g['generation']} ({g['wall_s']:.0f} s): " + "; ".join(
            ", ".join(f"{p} {v:.4f}" for p, v in c["values"].items())
            + f" -> phi {c['friction_angle_rad']:.3f}, c {c['cohesion_pa']:.0f}" for c in g["candidates"]))
    if "stiffness_fit" in res:
        sf = res["stiffness_fit"]
        rows += ["", f"stiffness (oedometer, in sequence; {sf.get('wall_s', 0.0):.0f} s): table E "
                 f"{sf['target_pa']:.3g} Pa +- {100 * sf['tolerance_fraction']:.0f} %; within tolerance: "
                 f"{'yes' if sf['within_tolerance'] else 'NO'}; the fitted scale costs x{sf['substeps_ratio']:.2f} "
                 "substeps per control step (about as much env-steps/s)", "",
                 "| stiffness_scale | E (Pa) | dt (s) | substeps per control step |", "|---|---|---|---|"]
        rows += [f"| {c['stiffness_scale']:.3f} | {c['youngs_modulus_pa']:.3g} | {c['dt_s']:.3g} | "
                 f"{c['substeps_per_control_step']} |" for c in sf["candidates"]]
    return "\n".join(rows)


def run_fit(cfg: DictConfig, material: SoilMaterial, device: str, run_dir: Path) -> dict:
    """fit=true body: fit, then write calibration.json / .md and ``<name>.yaml`` (the fitted preset)."""
    res = fit_particles(cfg, material, device)
    values = res["fitted"]["values"]
    require(isinstance(cfg.fitting.stiffness, bool), "fitting.stiffness", "must be true or false", cfg.fitting.stiffness)
    if cfg.fitting.stiffness:  # then k_n, in sequence (module docstring)
        fc, t0 = cfg.fitting, time.perf_counter()
        sheared = material_variant(material, **values)
        stiff_cfg = cfg.sizes[str(cfg.size)].stiffness

        def measure(m: SoilMaterial) -> float:
            out = oedometer(m, cfg.sim, stiff_cfg, device, int(cfg.seed))
            say(f"fit {material.name} stiffness_scale {m.stiffness_scale:.3f}: E {out['youngs_modulus_pa']:.3g} Pa "
                f"(table {material.youngs_modulus:.3g}), {m.substeps_per(1.0 / float(cfg.sim.control_hz))} substeps")
            return out["youngs_modulus_pa"]

        res["stiffness_fit"] = fit_stiffness(sheared, measure, material.stiffness_scale, fc.bounds.stiffness_scale,
                                             float(fc.tolerance.youngs_fraction), int(fc.stiffness_evals),
                                             float(cfg.sim.control_hz))
        res["stiffness_fit"]["wall_s"] = time.perf_counter() - t0
        values = {**values, "stiffness_scale": res["stiffness_fit"]["fitted"]["stiffness_scale"]}
        res["fitted"] = {**res["fitted"], "values": values}  # a copy: the history keeps the candidate as measured
    res["command"] = " ".join(["python -m rockrl.calibrate"] + list(cfg.get("_overrides", [])))
    preset = run_dir / f"{material.name}.yaml"
    header = (f"# fitted by: {res['command']}\n# measured (mean of {res['seeds']} seeds): phi "
              f"{res['fitted']['friction_angle_rad']:.3f} rad, c {res['fitted']['cohesion_pa']:.0f} Pa; within "
              f"tolerance: {'yes' if res['within_tolerance'] else 'NO'} (calibration.md beside this file)\n")
    if "stiffness_fit" in res:
        sf = res["stiffness_fit"]["fitted"]
        header += (f"# stiffness: E {sf['youngs_modulus_pa']:.3g} Pa at stiffness_scale {sf['stiffness_scale']:.3f}, "
                   f"{sf['substeps_per_control_step']} DEM substeps per control step\n")
    preset.write_text(header + OmegaConf.to_yaml(OmegaConf.create(fitted_preset(cfg.material, values))))
    res["fitted_preset"] = str(preset)
    write_json(run_dir / "calibration.json", res, indent=1)
    txt = fit_report(res)
    (run_dir / "calibration.md").write_text(txt + "\n")
    say(txt, file=sys.stdout)
    say(f"rockrl.calibrate: wrote {preset}, {run_dir / 'calibration.json'}, {run_dir / 'calibration.md'}")
    return res
