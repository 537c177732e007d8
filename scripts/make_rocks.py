"""Generate the shipped rock meshes assets/rocks/rock_{I,II,III,IV}.obj deterministically.

    python scripts/make_rocks.py [--out assets/rocks]

Training rocks (roundish boulders, like the paper's rocks I and II):
    I   noise-perturbed ellipsoid (icosphere, 1280 faces) with a few flat fracture facets, 1.00 m long
    II  faceted boulder: convex hull of jittered points on an ellipsoid, 0.95 m long
Unseen rocks (clearly different shapes, for the unseen-rock scenario):
    III flat slab: squarish superellipsoid (exponent 4) 1.15 x 0.80 x 0.34 m with surface noise
    IV  elongated angular block: convex hull of jittered pentagonal sections along its axis, 1.18 m long

Each recipe uses its own fixed seed; vertices are rounded to 1e-6 m before writing so the written text
is identical run to run (a test regenerates into a temp dir and compares bytes). Star-shaped radial
perturbations of an icosphere and convex hulls are both watertight by construction.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

REPO_ROOT = Path(__file__).resolve().parents[1]
ROCK_NAMES = ("rock_I", "rock_II", "rock_III", "rock_IV")


def _radial_rock(semi_axes, exponent, bumps, facets, seed, subdivisions=3):
    """Star-shaped rock: r(u) of a superellipsoid, times smooth random bumps, clipped by random planes."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    u = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    a = np.asarray(semi_axes, float)
    # superellipsoid |x/a|^p + |y/b|^p + |z/c|^p = 1 along direction u: r = (sum |u_i/a_i|^p)^(-1/p)
    r = np.sum(np.abs(u / a) ** exponent, axis=1) ** (-1.0 / exponent)
    # smooth bumps: Gaussian caps on the sphere of random centres, widths, signed amplitudes
    dirs = rng.normal(size=(bumps, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    amp = rng.uniform(-0.08, 0.08, bumps)
    width = rng.uniform(0.15, 0.5, bumps)
    r = r * (1.0 + (amp * np.exp(-(1.0 - u @ dirs.T) / width)).sum(axis=1))
    # fracture facets: plane n.x = d cuts the rock; along a ray r is capped at d / (u.n)
    for _ in range(facets):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        d = rng.uniform(0.80, 0.92) * np.sum(np.abs(a * n) ** 2) ** 0.5  # ~support distance of the ellipsoid
        un = u @ n
        cap = np.where(un > 1e-6, d / np.maximum(un, 1e-6), np.inf)
        r = np.minimum(r, cap)
    return trimesh.Trimesh(u * r[:, None], sphere.faces, process=False)


def _hull_rock(semi_axes, n_points, jitter, seed):
    """Faceted boulder: convex hull of radially jittered random points on an ellipsoid."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n_points, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    p = p * (1.0 + jitter * rng.uniform(-1, 1, size=(n_points, 1))) * np.asarray(semi_axes, float)
    return trimesh.convex.convex_hull(p)


def _prism_rock(half_length, section_radius, sides, stations, jitter, seed):
    """Angular elongated block: convex hull of jittered polygonal cross-sections along x (tapered ends).

    stations: relative section scales from one end to the other; a hull of sections keeps every dihedral
    angle blunt enough for a sphere clump (no needle corners, unlike hulls of arbitrary random points).
    """
    rng = np.random.default_rng(seed)
    xs = np.linspace(-half_length, half_length, len(stations))
    pts = []
    for x, scale in zip(xs, stations):
        phase = rng.uniform(0, 2 * np.pi)
        ang = phase + np.arange(sides) * 2 * np.pi / sides + rng.uniform(-0.25, 0.25, sides)
        rad = section_radius * scale * (1.0 + jitter * rng.uniform(-1, 1, sides))
        off = rng.uniform(-0.04, 0.04, 2)
        pts.append(np.stack([np.full(sides, x) + rng.uniform(-0.03, 0.03, sides),
                             rad * np.cos(ang) + off[0], 0.85 * rad * np.sin(ang) + off[1]], 1))
    return trimesh.convex.convex_hull(np.concatenate(pts))


RECIPES = {
    # name: (builder, kwargs, largest extent in m)
    "rock_I": (_radial_rock, dict(semi_axes=(0.50, 0.42, 0.36), exponent=2.0, bumps=14, facets=5, seed=11), 1.00),
    "rock_II": (_hull_rock, dict(semi_axes=(0.50, 0.44, 0.38), n_points=48, jitter=0.10, seed=22), 0.95),
    "rock_III": (_radial_rock, dict(semi_axes=(0.58, 0.40, 0.17), exponent=4.0, bumps=10, facets=3, seed=33), 1.15),
    "rock_IV": (_prism_rock, dict(half_length=0.6, section_radius=0.31, sides=5,
                                  stations=(0.55, 1.0, 0.95, 0.5), jitter=0.12, seed=44), 1.18),
}


def make_rock(name: str) -> trimesh.Trimesh:
    """Build one rock: recipe, recentre on its CoM, scale to the target largest extent, round to 1e-6 m."""
    builder, kwargs, extent = RECIPES[name]
    mesh = builder(**kwargs)
    trimesh.repair.fix_normals(mesh)
    v = mesh.vertices - mesh.center_mass
    v *= extent / (v.max(0) - v.min(0)).max()
    mesh = trimesh.Trimesh(np.round(v, 6) + 0.0, mesh.faces, process=False)  # +0.0 turns -0.0 into 0.0
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, name
    return mesh


def obj_text(mesh: trimesh.Trimesh, name: str) -> str:
    """Minimal Wavefront OBJ (v / f, 1-based), fixed 6-decimal formatting so output is byte-stable."""
    lines = [f"# {name}: generated by scripts/make_rocks.py (units: m)", f"o {name}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


def write_rocks(out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in ROCK_NAMES:
        path = out / f"{name}.obj"
        path.write_text(obj_text(make_rock(name), name))
        paths.append(path)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO_ROOT / "assets" / "rocks"))
    args = ap.parse_args()
    for p in write_rocks(args.out):
        m = trimesh.load(p, force="mesh")
        print(f"{p.name}: {len(m.faces)} faces, extents {np.round(m.extents, 3).tolist()} m, "
              f"volume {m.volume:.4f} m^3, {p.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main()
