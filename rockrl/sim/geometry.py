"""Rock and bucket assets: rock meshes -> mass properties and collision sphere clumps; the bucket mesh.

Pure numpy + trimesh (+ scipy): no Warp here. ``rockrl.sim.world`` turns the arrays into Warp arrays.

Rocks (all SI: metres, m^3, kg):
    ``load_rock_mesh(path)``       read + repair + validate a watertight triangle mesh (AssetError otherwise).
    ``rock_shape_from_mesh(path)`` -> ``RockShape``: volume, CoM, inertia per unit density, sphere clump.
    ``RockSet.from_cfg(cfg.rocks, repo_root)`` -> padded (G, S_max, ...) arrays for all rock geometries.
    Mass properties come from the closed mesh (trimesh's exact polyhedral integrals); the clump is only
    the collision shape. Clump frame = mesh axes with origin at the mesh CoM.

Bucket (frame B, the contract with the excavator model):
    origin at the arm-bucket hinge pin; x_B from the pin toward the cutting-edge tip, the tip at
    (tip_radius, 0, 0); y_B along the width (side plates' inner faces at y = +-width/2);
    z_B = x_B x y_B. The cavity opens toward +z_B (a bucket hanging tip-down opens toward +x of the base
    frame, i.e. toward the machine); the back of the shell bulges to -z_B.
    ``bucket_profile(...)`` -> ``BucketProfile`` (2-D x-z outline), ``make_bucket_mesh(...)`` ->
    ``BucketGeometry`` (closed steel-plate slabs, struck/heaped SAE J296 volumes, cavity centre, mass,
    bounding sphere), ``point_in_cavity(points_B, bucket)``.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import cdist

from rockrl.util.errors import AssetError, require

REPO_ROOT = Path(__file__).resolve().parents[2]

# Largest extent accepted for a rock mesh, m. Outside this the file is almost surely in the wrong unit
# (mm or cm) or not a rock: the bucket opening is ~2 m, the soil bed 8.5 m x 3.2 m.
ROCK_EXTENT_RANGE_M = (0.05, 5.0)

STEEL_DENSITY = 7850.0  # kg/m^3, structural steel (bucket plates)


# ----------------------------------------------------------------------------------------------------
# Geometry helpers (exact, vectorised, chunked so memory stays ~10 MB)
# ----------------------------------------------------------------------------------------------------

def winding_number(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Generalised winding number of a closed, outward-wound triangle mesh at each point (N,).

    Sum of the signed solid angles of all triangles / 4 pi (Van Oosterom & Strackee 1983): 1 inside,
    0 outside, exact for any closed mesh (no ray casting, no spatial index needed). Evaluated in float32
    (only the 0/1 decision is used; the error is ~1e-6 except within ~1e-6 m of the surface).
    """
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    tri = np.asarray(vertices, dtype=np.float32)[np.asarray(faces)]  # (F,3,3)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        r = tri[None] - points[s:s + chunk, None, None, :]  # (n,F,3,3) corners relative to the point
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = (np.sqrt((v * v).sum(-1)) for v in (a, b, c))
        det = (a * np.cross(b, c)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out[s:s + chunk] = (2.0 * np.arctan2(det, den)).sum(axis=1, dtype=np.float64) / (4.0 * np.pi)
    return out


def points_inside(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Bool (N,): point inside the closed mesh. Convex-hull half-spaces first (cheap, exact for convex
    meshes); the winding number decides only for points inside the hull of a non-convex mesh."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    hull = ConvexHull(np.asarray(mesh.vertices))
    in_hull = (points @ hull.equations[:, :3].T + hull.equations[:, 3]).max(axis=1) <= 0.0
    if mesh.is_convex:
        return in_hull
    inside = in_hull.copy()
    inside[in_hull] = winding_number(points[in_hull], mesh.vertices, mesh.faces) > 0.5
    return inside


def distance_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Exact Euclidean distance from each point to the nearest triangle of the mesh (N,), m.

    Per point-triangle pair: the distance to the plane if the point projects inside the triangle, else
    the distance to the nearest of its three edges (segments). Brute force over all faces, written as
    matrix products of per-face constants, so it stays exact for large faces (unlike nearest-centroid
    shortcuts) and fast for the ~1-3k-face rocks.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F,3,3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    start = tri                                   # edge k runs from corner k to corner k+1
    edge = np.roll(tri, -1, axis=1) - tri         # (F,3,3)
    inward = np.cross(n[:, None, :], edge)        # in-plane edge normals pointing into the triangle
    edge_len2 = np.maximum((edge * edge).sum(-1), 1e-300)
    out = np.empty(len(p))
    for s in range(0, len(p), chunk):
        q = p[s:s + chunk]
        q2 = (q * q).sum(-1)[:, None]
        height = np.abs(q @ n.T - (tri[:, 0] * n).sum(-1))
        inside = np.ones(height.shape, bool)
        d2_edge = np.full(height.shape, np.inf)
        for k in range(3):
            a, e = start[:, k], edge[:, k]
            inside &= q @ inward[:, k].T >= (a * inward[:, k]).sum(-1)
            along = q @ e.T - (a * e).sum(-1)              # (q - a).e
            t = np.clip(along / edge_len2[:, k], 0.0, 1.0)
            qa2 = q2 - 2.0 * (q @ a.T) + (a * a).sum(-1)   # |q - a|^2
            d2_edge = np.minimum(d2_edge, qa2 - 2.0 * t * along + t * t * edge_len2[:, k])
        d = np.where(inside, height, np.sqrt(np.maximum(d2_edge, 0.0)))
        out[s:s + chunk] = d.min(axis=1)
    return out


# ----------------------------------------------------------------------------------------------------
# Rock meshes
# ----------------------------------------------------------------------------------------------------

def resolve_asset_path(path: str | os.PathLike, repo_root: str | os.PathLike | None = None) -> Path:
    """Absolute paths are kept; relative ones are tried against the CWD, then the repo root."""
    p = Path(os.path.expanduser(str(path)))
    if p.is_absolute() or p.exists():
        return p.resolve()
    return (Path(repo_root) if repo_root is not None else REPO_ROOT).joinpath(p).resolve()


def _one_line(e: Exception) -> str:
    return " ".join(f"{type(e).__name__}: {e}".split())[:200]


def load_rock_mesh(path: str | os.PathLike, repo_root: str | os.PathLike | None = None) -> trimesh.Trimesh:
    """Load a closed rock mesh in metres; raise AssetError (one line naming the file) if unusable.

    Repair contract, applied in this order before validating: merge duplicate vertices, drop degenerate
    and duplicate faces, fill simple holes (trimesh.repair.fill_holes: closes boundary loops such as a
    missing face of a box), make winding consistent and outward (trimesh.repair.fix_normals). The mesh is
    rejected if it is then still not watertight, has no or non-finite vertices, non-positive volume, or a
    largest extent outside ROCK_EXTENT_RANGE_M (wrong units).
    """
    p = resolve_asset_path(path, repo_root)
    if not p.is_file():
        raise AssetError(f"{p}: rock mesh file not found")
    if p.suffix.lower() in (".obj", ".off"):  # text formats: reject binary junk before trimesh guesses codecs
        try:
            p.read_bytes().decode("utf-8")
        except UnicodeDecodeError:
            raise AssetError(f"{p}: not a valid {p.suffix} file (binary / non-UTF-8 content)") from None
    try:
        mesh = trimesh.load(str(p), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise AssetError(f"{p}: cannot read mesh ({_one_line(e)})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise AssetError(f"{p}: file contains no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise AssetError(f"{p}: mesh has non-finite vertex coordinates")
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise AssetError(f"{p}: mesh has only degenerate faces")
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
    trimesh.repair.fix_normals(mesh, multibody=True)
    if not mesh.is_watertight:
        raise AssetError(f"{p}: mesh is not watertight (open boundary left after merge_vertices + fill_holes)")
    if not mesh.is_winding_consistent:
        raise AssetError(f"{p}: mesh winding cannot be made consistent (non-manifold or self-overlapping faces)")
    if not mesh.volume > 0:
        raise AssetError(f"{p}: mesh encloses no positive volume ({mesh.volume:.3g} m^3)")
    ext = float(mesh.extents.max())
    lo, hi = ROCK_EXTENT_RANGE_M
    if not lo <= ext <= hi:
        raise AssetError(f"{p}: largest extent {ext:.4g} m is outside [{lo}, {hi}] m (mesh must be in metres)")
    return mesh


@dataclass(frozen=True)
class ClumpSettings:
    """Sphere-clump generation settings (``rocks.clump``; the values are in conf/rocks/*.yaml), lengths in m.

    max_spheres: sphere budget per rock. min_radius/max_radius: allowed sphere radii. protrusion: how far
    a sphere may stick out of the mesh (lets the clump reach convex corners). surface_tolerance: a surface
    sample counts as represented when it lies within this distance of a sphere (a collision error the
    soil, with particles of radius ~0.08 m, cannot resolve). grid_cells: interior candidate grid
    resolution along the largest extent. surface_samples: surface points used to score coverage.
    surface_weight: share of the greedy score given to surface (vs volume) coverage. min_gain: stop adding
    spheres once the best one adds less than this (fraction of the total score). corner_fraction: share
    of max_spheres reserved for the corner pass (worst-represented surface points first).
    """

    max_spheres: int
    min_radius: float
    max_radius: float
    protrusion: float
    surface_tolerance: float
    grid_cells: int
    surface_samples: int
    surface_weight: float
    min_gain: float
    corner_fraction: float

    @classmethod
    def from_cfg(cls, cfg, key: str = "rocks.clump") -> "ClumpSettings":
        cfg = dict(cfg)
        unknown = set(cfg) - set(cls.__dataclass_fields__)
        require(not unknown, key, f"unknown settings {sorted(unknown)}")
        missing = sorted(set(cls.__dataclass_fields__) - set(cfg))
        require(not missing, f"{key}.{missing[0]}" if missing else key, "missing")
        s = cls(**cfg)
        require(isinstance(s.max_spheres, int) and s.max_spheres >= 1, f"{key}.max_spheres", "must be an int >= 1", s.max_spheres)
        require(s.min_radius > 0, f"{key}.min_radius", "must be > 0", s.min_radius)
        require(s.max_radius >= s.min_radius, f"{key}.max_radius", "must be >= min_radius", s.max_radius)
        require(s.protrusion >= 0, f"{key}.protrusion", "must be >= 0", s.protrusion)
        require(s.surface_tolerance >= 0, f"{key}.surface_tolerance", "must be >= 0", s.surface_tolerance)
        require(0.0 <= s.corner_fraction <= 1.0, f"{key}.corner_fraction", "must be in [0, 1]", s.corner_fraction)
        require(0.0 <= s.min_gain < 1.0, f"{key}.min_gain", "must be in [0, 1)", s.min_gain)
        require(0.0 <= s.surface_weight <= 1.0, f"{key}.surface_weight", "must be in [0, 1]", s.surface_weight)
        require(isinstance(s.grid_cells, int) and s.grid_cells >= 6, f"{key}.grid_cells", "must be an int >= 6", s.grid_cells)
        require(isinstance(s.surface_samples, int) and s.surface_samples >= 100, f"{key}.surface_samples", "must be an int >= 100", s.surface_samples)
        return s


@dataclass
class ClumpQuality:
    """How well a clump represents its mesh (all measured on the clump's own sample sets)."""

    volume_coverage: float   # fraction of interior grid points inside some sphere
    surface_coverage: float  # fraction of surface samples within surface_tolerance of some sphere
    max_protrusion: float    # max over spheres of (radius - distance of centre to surface), m
    extent_ratio: np.ndarray  # clump bounding-box extents / mesh extents, per axis (3,)


def sphere_clump(mesh: trimesh.Trimesh, settings: ClumpSettings, seed: int = 0):
    """Greedy sphere clump for a closed mesh. Returns (centres (S,3) in mesh coords, radii (S,), quality).

    Candidates are interior grid points with radius = min(distance to surface + protrusion, max_radius)
    (so a sphere sticks out by at most ``protrusion``), dropped if below min_radius. Coverage pass (the
    first (1 - corner_fraction) of the budget): each greedy step adds
    the candidate that newly covers the largest weighted (surface fraction, volume fraction) of still-
    uncovered surface samples and interior grid points, until max_spheres or the gain drops below
    min_gain. Corner pass (the rest): repeatedly add the candidate that comes closest to the surface
    sample lying farthest outside the clump, until all are within surface_tolerance. Deterministic.
    """
    v, f = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    lo, hi = v.min(0), v.max(0)
    h = (hi - lo).max() / settings.grid_cells
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    # grid through the box centre (a symmetric shape gets its central candidate)
    axes = [mid[i] + h * np.arange(-np.floor(half[i] / h), np.floor(half[i] / h) + 1) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    grid = grid[points_inside(grid, mesh)]
    if len(grid) == 0:
        raise AssetError(f"mesh too thin for a clump at grid spacing {h:.3g} m (increase clump.grid_cells)")
    depth = distance_to_surface(grid, v, f)
    radius = np.minimum(depth + settings.protrusion, settings.max_radius)
    ok = radius >= settings.min_radius
    if not ok.any():  # thinner than 2*min_radius everywhere: use the deepest point at min_radius
        ok = depth == depth.max()
        radius = np.where(ok, settings.min_radius, radius)
    cand_c, cand_r, cand_d = grid[ok], radius[ok], depth[ok]

    surf, _ = trimesh.sample.sample_surface(mesh, settings.surface_samples, seed=seed)
    # plus the mesh vertices (corners of a faceted rock are what area sampling misses; this also
    # includes the extreme vertices, so the clump is pushed to span the mesh's bounding box)
    step = max(1, len(v) // settings.surface_samples)
    surf = np.concatenate([surf, v[::step], v[np.argmin(v, 0)], v[np.argmax(v, 0)]])
    d_s = cdist(cand_c, surf)
    cover_s = (d_s <= (cand_r + settings.surface_tolerance)[:, None]).astype(np.float32)
    d_v = cdist(cand_c, grid)
    cover_v = (d_v <= cand_r[:, None]).astype(np.float32)
    w_s = np.full(len(surf), settings.surface_weight / len(surf), np.float32)
    w_v = np.full(len(grid), (1.0 - settings.surface_weight) / len(grid), np.float32)
    chosen = []
    n_coverage = settings.max_spheres - int(round(settings.corner_fraction * settings.max_spheres))
    for _ in range(n_coverage):
        gain = cover_s @ w_s + cover_v @ w_v
        i = int(np.argmax(gain))
        if gain[i] < settings.min_gain:
            break
        chosen.append(i)
        w_s[cover_s[i] > 0] = 0.0
        w_v[cover_v[i] > 0] = 0.0
    # corner pass: the remaining budget goes to the surface sample farthest outside the clump (area
    # sampling under-weights corners and edges, where a rolling rock touches the ground first)
    surf_gap = (d_s[chosen] - cand_r[chosen, None]).min(0) if chosen else np.full(len(surf), np.inf)
    while len(chosen) < settings.max_spheres:
        j = int(np.argmax(surf_gap))
        if surf_gap[j] <= settings.surface_tolerance:
            break
        reach = d_s[:, j] - cand_r  # how far sample j stays outside each candidate
        i = int(np.argmin(reach - 1e-3 * cand_r))  # closest reach; prefer the larger sphere on near-ties
        if reach[i] >= surf_gap[j]:
            break  # no candidate gets closer to this corner
        chosen.append(i)
        surf_gap = np.minimum(surf_gap, d_s[i] - cand_r[i])
    idx = np.array(chosen)
    centres, radii = cand_c[idx], cand_r[idx]
    cmin = (centres - radii[:, None]).min(0)
    cmax = (centres + radii[:, None]).max(0)
    quality = ClumpQuality(
        volume_coverage=float(cover_v[idx].max(0).mean()),
        surface_coverage=float(cover_s[idx, :settings.surface_samples].max(0).mean()),
        max_protrusion=float((radii - cand_d[idx]).max()),
        extent_ratio=(cmax - cmin) / (hi - lo),
    )
    return centres, radii, quality


@dataclass
class RockShape:
    """One rock geometry. Frame: mesh axes, origin at the CoM (for sphere_centres, inertia).

    mass = rho * volume, inertia about the CoM = rho * inertia_unit (rho in kg/m^3).
    """

    name: str
    path: str
    volume: float               # m^3
    com: np.ndarray             # (3,) centre of mass in mesh coordinates, m
    inertia_unit: np.ndarray    # (3,3) inertia per unit density about the CoM, mesh axes, m^5
    extents: np.ndarray         # (3,) axis-aligned bounding-box extents of the mesh, m
    lowest_below_com: float     # m: CoM z minus lowest mesh vertex z (mesh axes)
    sphere_centres: np.ndarray  # (S,3) relative to the CoM, m
    sphere_radii: np.ndarray    # (S,) m
    quality: ClumpQuality = field(repr=False)

    def mass(self, density: float) -> float:
        """kg, for a homogeneous density in kg/m^3."""
        return density * self.volume

    def inertia(self, density: float) -> np.ndarray:
        """(3,3) kg m^2 about the CoM, mesh axes."""
        return density * self.inertia_unit

    @property
    def bounding_radius(self) -> float:
        """m: max |centre| + radius over the clump spheres (broad-phase radius about the CoM)."""
        return float((np.linalg.norm(self.sphere_centres, axis=1) + self.sphere_radii).max())

    @property
    def half_height(self) -> float:
        """m: how far the rock (mesh or clump, whichever is lower) reaches below its CoM in mesh axes.

        Placing the CoM at z_surface + drop + half_height puts the lowest point ``drop`` above the soil.
        """
        return float(max(self.lowest_below_com, (self.sphere_radii - self.sphere_centres[:, 2]).max()))


def mass_properties(mesh: trimesh.Trimesh) -> tuple[float, np.ndarray, np.ndarray]:
    """(volume m^3, CoM (3,) in mesh coords, inertia per unit density (3,3) about the CoM in mesh axes, m^5)
    of a closed mesh, from trimesh's exact polyhedral volume integrals at density 1."""
    mesh = mesh.copy()
    mesh.density = 1.0
    return float(mesh.volume), np.asarray(mesh.center_mass, float).copy(), np.asarray(mesh.moment_inertia, float).copy()


@functools.lru_cache(maxsize=32)
def _rock_shape_cached(path: str, mtime: float, name: str, settings: ClumpSettings) -> RockShape:
    mesh = load_rock_mesh(path)
    volume, com, inertia_unit = mass_properties(mesh)
    centres, radii, quality = sphere_clump(mesh, settings)
    v = np.asarray(mesh.vertices)
    return RockShape(
        name=name, path=path, volume=volume, com=com, inertia_unit=inertia_unit,
        extents=np.asarray(mesh.extents, float).copy(),
        lowest_below_com=float(com[2] - v[:, 2].min()),
        sphere_centres=centres - com, sphere_radii=radii, quality=quality,
    )


def rock_shape_from_mesh(path: str | os.PathLike, name: str | None = None, repo_root=None,
                         settings: ClumpSettings | None = None, **clump_kwargs) -> RockShape:
    """Mass properties and collision clump of a rock mesh file (cached per file content time + settings).

    ``settings``: None = the shipped ``rocks.clump``; ``clump_kwargs`` override its fields, e.g. ``max_spheres=32``.
    """
    if settings is None:
        from rockrl.config import default_config

        settings = ClumpSettings.from_cfg(default_config().rocks.clump)
    if clump_kwargs:
        settings = ClumpSettings.from_cfg({**settings.__dict__, **clump_kwargs})
    p = resolve_asset_path(path, repo_root)
    if not p.is_file():
        raise AssetError(f"{p}: rock mesh file not found")
    shape = _rock_shape_cached(str(p), p.stat().st_mtime, name or p.stem, settings)
    return shape


@dataclass
class RockSet:
    """All rock geometries of a conf/rocks config as padded float32 arrays (G geometries, S_max spheres).

    Padding spheres have radius 0 and centre 0; use num_spheres to skip them.
    """

    names: list[str]
    shapes: list[RockShape]
    sphere_local: np.ndarray     # (G,S_max,3) sphere centres relative to the CoM, mesh axes, m
    sphere_radius: np.ndarray    # (G,S_max) m, 0 for padding
    num_spheres: np.ndarray      # (G,) int32
    volume: np.ndarray           # (G,) m^3
    inertia_unit: np.ndarray     # (G,3,3) inertia per unit density about the CoM, m^5
    bounding_radius: np.ndarray  # (G,) m
    half_height: np.ndarray      # (G,) m, lowest point below the CoM (see RockShape.half_height)

    @classmethod
    def from_shapes(cls, shapes: list[RockShape]) -> "RockSet":
        G, S = len(shapes), max(len(s.sphere_radii) for s in shapes)
        local = np.zeros((G, S, 3), np.float32)
        rad = np.zeros((G, S), np.float32)
        for g, s in enumerate(shapes):
            local[g, :len(s.sphere_radii)] = s.sphere_centres
            rad[g, :len(s.sphere_radii)] = s.sphere_radii
        return cls(
            names=[s.name for s in shapes], shapes=list(shapes), sphere_local=local, sphere_radius=rad,
            num_spheres=np.array([len(s.sphere_radii) for s in shapes], np.int32),
            volume=np.array([s.volume for s in shapes], np.float32),
            inertia_unit=np.stack([s.inertia_unit for s in shapes]).astype(np.float32),
            bounding_radius=np.array([s.bounding_radius for s in shapes], np.float32),
            half_height=np.array([s.half_height for s in shapes], np.float32),
        )

    @classmethod
    def from_cfg(cls, cfg, repo_root: str | os.PathLike | None = None) -> "RockSet":
        """``cfg`` = cfg.rocks: {names: [...], paths: [...], clump: {...}} (paths relative to repo_root)."""
        names, paths = list(cfg.get("names") or []), list(cfg.get("paths") or [])
        require(len(paths) >= 1, "rocks.paths", "needs at least one mesh path", paths)
        require(len(names) == len(paths), "rocks.names", f"must have one name per path ({len(paths)})", names)
        require(len(set(names)) == len(names), "rocks.names", "must be unique", names)
        settings = ClumpSettings.from_cfg(cfg["clump"])
        shapes = [rock_shape_from_mesh(p, name=n, repo_root=repo_root, settings=settings)
                  for n, p in zip(names, paths)]
        return cls.from_shapes(shapes)

    def __len__(self) -> int:
        return len(self.shapes)


def check_rocks_fit(shapes, bucket, grain_diameter: float) -> None:
    """Reject a rock the task cannot use, with a one-line AssetError naming its file: one larger than the bucket can
    hold (its volume above the bucket's heaped capacity, or its smallest extent wider than the bucket's mouth, the
    opening from the cutting edge to the top plate, or its internal width: it cannot go in), or one smaller than a
    soil grain (its largest extent below ``grain_diameter``, m, the largest grain's: it would sink between the grains
    and the clump-soil contact, which takes the rock for the larger body, no longer holds)."""
    mouth = float(np.linalg.norm(np.asarray(bucket.profile.mouth_top) - np.asarray(bucket.profile.tip)))
    opening = min(mouth, float(bucket.width))
    for s in shapes:
        ext = np.sort(np.asarray(s.extents, float))
        if s.volume > bucket.heaped_volume:
            raise AssetError(f"{s.path}: rock {s.name!r} of {s.volume:.3g} m^3 is larger than the bucket can hold "
                             f"(heaped capacity {bucket.heaped_volume:.3g} m^3)")
        if ext[0] > opening:
            raise AssetError(f"{s.path}: rock {s.name!r} is larger than the bucket can hold: its smallest extent "
                             f"{ext[0]:.3g} m exceeds the bucket's opening {opening:.3g} m")
        if ext[-1] < grain_diameter:
            raise AssetError(f"{s.path}: rock {s.name!r} is smaller than a soil grain: largest extent {ext[-1]:.3g} m "
                             f"< grain diameter {grain_diameter:.3g} m")


# ----------------------------------------------------------------------------------------------------
# Bucket
# ----------------------------------------------------------------------------------------------------

def _polygon_area_centroid(poly: np.ndarray) -> tuple[float, np.ndarray]:
    """Signed area (positive = counter-clockwise in the (x, z) plane) and centroid of a closed polygon."""
    x, z = poly[:, 0], poly[:, 1]
    xn, zn = np.roll(x, -1), np.roll(z, -1)
    cross = x * zn - xn * z
    area = 0.5 * cross.sum()
    centroid = np.array([((x + xn) * cross).sum(), ((z + zn) * cross).sum()]) / (6.0 * area)
    return float(area), centroid


def heap_volume_1to1(opening_length: float, width: float) -> float:
    """m^3 of a 1:1 (45 deg) heap on an L x W strike-plane rectangle (SAE J296 / ISO 7451 heaped rule).

    Hip roof rising at 45 deg from all four edges: with a = min(L, W), b = max(L, W) its volume is
    a^2 b / 4 - a^3 / 12 (a square gives the pyramid L^3 / 6).
    """
    a, b = min(opening_length, width), max(opening_length, width)
    return a * a * b / 4.0 - a ** 3 / 12.0


@dataclass
class BucketProfile:
    """2-D x-z section of the bucket in frame B (m). The section is the same across the width.

    inner: (N,2) inner (cavity-side) surface of the shell, from the mouth's top edge ``mouth_top`` down the
        top plate, round the back and bottom, to the cutting-edge tip (tip_radius, 0).
    outer: (N,2) outer surface of the shell (inner offset by the local plate thickness, away from the cavity).
    cavity: (N+1,2) struck cavity polygon, counter-clockwise in (x, z): inner curve closed by the strike
        line tip -> mouth_top (the SAE J296 strike plane).
    side_outline: (K,2) convex outline of the side plates (covers the shell section).
    ear_outline: (E,2) convex outline of the two pin-boss plates around the hinge pin at the origin.
    """

    inner: np.ndarray
    outer: np.ndarray
    thickness: np.ndarray
    cavity: np.ndarray
    side_outline: np.ndarray
    ear_outline: np.ndarray
    tip: np.ndarray
    mouth_top: np.ndarray

    @property
    def shell_outline(self) -> np.ndarray:
        """(2N,2) closed polygon of the shell's steel section (for rendering)."""
        return np.concatenate([self.inner, self.outer[::-1]])


def bucket_profile(tip_radius: float = 2.0, shell_thickness: float = 0.04, lip_thickness: float = 0.08,
                   lip_length: float = 0.35, edge_thickness: float = 0.015, samples: int = 48) -> BucketProfile:
    """The bucket's x-z section (frame B, m), scaled with tip_radius (shape tuned at tip_radius = 2.0 m).

    Shape at tip_radius 2.0: strike line from the tip (2.0, 0) to the mouth's top edge (0.30, 0.60), opening
    1.80 m; top plate at x = 0.30 from z = 0.60 to -0.25; back and bottom a convex cubic Bezier from
    (0.30, -0.25) via (0.45, -0.85), (1.45, -0.80) to the tip, 1.03 m deep below the strike line. With a
    2.0 m width this gives struck 2.68 m^3 and heaped (1:1) 3.82 m^3, the CAT 365's 3.8 m^3 class.
    Plate thickness: shell_thickness, the last lip_length of the bottom is the cutting edge (lip_thickness),
    bevelled to edge_thickness over its final 0.1 m so that no steel reaches beyond the tip radius.
    """
    require(tip_radius > 0.5, "bucket.tip_radius", "must be > 0.5 m", tip_radius)
    require(0 < edge_thickness <= lip_thickness and shell_thickness > 0, "bucket.thickness",
            "need 0 < edge_thickness <= lip_thickness and shell_thickness > 0")
    s = tip_radius / 2.0
    mouth_top = np.array([0.30, 0.60]) * s
    back_top = np.array([0.30, -0.25]) * s
    c1, c2 = np.array([0.45, -0.85]) * s, np.array([1.45, -0.80]) * s
    tip = np.array([tip_radius, 0.0])
    t = np.linspace(0.0, 1.0, samples)[:, None]
    back = (1 - t) ** 3 * back_top + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t ** 2 * c2 + t ** 3 * tip
    top = mouth_top + np.linspace(0.0, 1.0, 5)[:-1, None] * (back_top - mouth_top)
    inner = np.concatenate([top, back])
    # outward normals (away from the cavity). The cavity polygon is CCW in (x, z), so the outward normal
    # of a segment with direction (dx, dz) is (dz, -dx). Vertex normals use the miter (bisector) length
    # so the plate keeps its thickness across the top-back corner.
    seg = np.diff(inner, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    seg_n = np.stack([seg[:, 1], -seg[:, 0]], 1)
    vert_n = np.concatenate([seg_n[:1], seg_n[:-1] + seg_n[1:], seg_n[-1:]])
    vert_n /= np.linalg.norm(vert_n, axis=1, keepdims=True)
    miter = 1.0 / np.concatenate([[1.0], (vert_n[1:-1] * seg_n[1:]).sum(1), [1.0]])
    # arc length back from the tip decides the lip
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(inner, axis=0), axis=1))])
    from_tip = arc[-1] - arc
    thick = np.where(from_tip <= lip_length, lip_thickness, shell_thickness)
    bevel = 0.10
    thick = np.where(from_tip <= bevel, edge_thickness + (lip_thickness - edge_thickness) * from_tip / bevel, thick)
    outer = inner + (thick * miter)[:, None] * vert_n
    cavity = inner.copy()  # closing edge tip -> mouth_top is implicit (polygon closes back to index 0)
    area, _ = _polygon_area_centroid(cavity)
    assert area > 0, "cavity polygon must be counter-clockwise in (x, z)"
    side_pts = np.concatenate([inner, outer])
    side_outline = side_pts[ConvexHull(side_pts).vertices]
    x_back = float(outer[:len(top), 0].min())  # outer face of the top plate
    ear_pts = np.array([[x_back, -0.25 * s - shell_thickness], [x_back, 0.60 * s],
                        [-0.05 * s, 0.60 * s], [-0.22 * s, 0.10 * s], [-0.16 * s, -0.16 * s]])
    ear_outline = ear_pts[ConvexHull(ear_pts).vertices]
    return BucketProfile(inner=inner, outer=outer, thickness=thick, cavity=cavity, side_outline=side_outline,
                         ear_outline=ear_outline, tip=tip, mouth_top=mouth_top)


def _xz_to_3d(p2: np.ndarray, y: float) -> np.ndarray:
    return np.stack([p2[:, 0], np.full(len(p2), y), p2[:, 1]], 1)


def _closed_body(vertices: np.ndarray, faces: list) -> trimesh.Trimesh:
    body = trimesh.Trimesh(vertices, np.asarray(faces, np.int64), process=False)
    trimesh.repair.fix_normals(body)  # consistent, outward winding for this closed slab
    assert body.is_watertight and body.volume > 0
    return body


def _prism(outline: np.ndarray, y0: float, y1: float) -> trimesh.Trimesh:
    """Closed slab: a convex x-z polygon extruded over y in [y0, y1]."""
    n = len(outline)
    v = np.concatenate([_xz_to_3d(outline, y0), _xz_to_3d(outline, y1),
                        _xz_to_3d(outline.mean(0, keepdims=True), y0), _xz_to_3d(outline.mean(0, keepdims=True), y1)])
    c0, c1 = 2 * n, 2 * n + 1
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [[c0, j, i], [c1, n + i, n + j], [i, j, n + j], [i, n + j, n + i]]
    return _closed_body(v, faces)


def _strip(inner: np.ndarray, outer: np.ndarray, y0: float, y1: float) -> trimesh.Trimesh:
    """Closed slab: the plate section between an inner and an outer curve, extruded over y in [y0, y1]."""
    n = len(inner)
    v = np.concatenate([_xz_to_3d(inner, y0), _xz_to_3d(inner, y1), _xz_to_3d(outer, y0), _xz_to_3d(outer, y1)])
    i0, i1, o0, o1 = 0, n, 2 * n, 3 * n
    faces = []
    for i in range(n - 1):
        j = i + 1
        faces += [[i0 + i, i0 + j, i1 + j], [i0 + i, i1 + j, i1 + i],   # inner (cavity) face
                  [o0 + i, o1 + j, o0 + j], [o0 + i, o1 + i, o1 + j],   # outer face
                  [i0 + i, o0 + j, i0 + j], [i0 + i, o0 + i, o0 + j],   # y0 end
                  [i1 + i, i1 + j, o1 + j], [i1 + i, o1 + j, o1 + i]]   # y1 end
    for i in (0, n - 1):  # the two edges of the plate: mouth top edge and cutting edge
        faces += [[i0 + i, i1 + i, o1 + i], [i0 + i, o1 + i, o0 + i]]
    return _closed_body(v, faces)


@dataclass
class BucketGeometry:
    """The bucket in frame B (see module docstring): closed steel-plate slabs, one mesh for all envs.

    Collision contract: the plates are modelled as closed slabs with their real thickness (plate_thickness,
    lip_thickness), wound outward (face normals point out of the steel). A soil particle or rock sphere of
    radius r touches the bucket when its centre is within r + thickness/2 of the mesh surface, where
    ``thickness`` (the extra collision thickness around the surfaces) is 0.0 because the steel is already
    in the mesh. The struck cavity (point_in_cavity) is bounded exactly by the plates' inner faces.
    """

    vertices: np.ndarray        # (V,3) m, frame B
    faces: np.ndarray           # (F,3) int32, outward winding per slab
    face_normals: np.ndarray    # (F,3) outward unit normals
    body_ids: np.ndarray        # (F,) int32: 0 shell, 1/2 side plates (-y/+y), 3/4 pin-boss ears
    width: float                # internal width between side plates, m
    tip_radius: float           # pin to cutting-edge tip, m
    tip: np.ndarray             # (3,) cutting-edge tip (mid-width), m
    thickness: float            # extra collision thickness around the mesh surfaces, m (0: closed slabs)
    plate_thickness: float      # shell and side plate thickness, m (modelled in the mesh)
    lip_thickness: float        # cutting edge (lip) thickness, m
    struck_volume: float        # m^3, SAE J296 struck capacity (inner section area x width)
    heaped_volume: float        # m^3, SAE J296 heaped (struck + 1:1 heap on the strike plane)
    cavity_centre: np.ndarray   # (3,) centroid of the struck volume, m: the "bucket centre" observation
    mouth_normal: np.ndarray    # (3,) unit normal of the strike plane pointing out of the cavity (opening)
    mass: float                 # kg, steel plates (STEEL_DENSITY x enclosed slab volume)
    bounding_sphere_centre: np.ndarray  # (3,) m, frame B
    bounding_sphere_radius: float       # m, every vertex within it (conservative for broad-phase culling)
    profile: BucketProfile

    def point_in_cavity(self, points_B: np.ndarray, heaped: bool = False) -> np.ndarray:
        """See module-level ``point_in_cavity``."""
        return point_in_cavity(points_B, self, heaped=heaped)


def point_in_cavity(points_B: np.ndarray, bucket: BucketGeometry, heaped: bool = False) -> np.ndarray:
    """Bool per point (..., 3) in frame B: inside the struck cavity (section polygon x |y| <= width/2).

    heaped=True also accepts the 1:1 heap above the strike plane (SAE J296 heaped volume): height above
    the plane <= distance to the nearest edge of the strike rectangle.
    """
    pts = np.asarray(points_B, dtype=np.float64)
    shape = pts.shape[:-1]
    pts = pts.reshape(-1, 3)
    xz = pts[:, [0, 2]]
    poly = bucket.profile.cavity
    edge = np.roll(poly, -1, axis=0) - poly
    # CCW convex polygon: inside iff left of every edge (cross(edge, p - start) >= 0)
    cross = edge[None, :, 0] * (xz[:, None, 1] - poly[None, :, 1]) - edge[None, :, 1] * (xz[:, None, 0] - poly[None, :, 0])
    half_w = 0.5 * bucket.width
    inside = (cross >= 0).all(axis=1) & (np.abs(pts[:, 1]) <= half_w)
    if heaped:
        tip, top = bucket.profile.tip, bucket.profile.mouth_top
        length = float(np.linalg.norm(top - tip))
        along = (xz - tip) @ ((top - tip) / length)
        height = (xz - tip) @ bucket.mouth_normal[[0, 2]]
        cap = np.minimum(np.minimum(along, length - along), half_w - np.abs(pts[:, 1]))
        inside |= (height > 0) & (height <= cap)
    return inside.reshape(shape)


def make_bucket_mesh(width: float = 2.0, tip_radius: float = 2.0, plate_thickness: float = 0.04,
                     lip_thickness: float = 0.08, ear_spacing: float = 0.80, ear_thickness: float = 0.05,
                     samples: int = 48) -> BucketGeometry:
    """Procedural CAT 365-class bucket (frame B, m). Defaults: 2.0 m internal width, 2.0 m tip radius,
    struck 2.68 m^3, heaped 3.82 m^3, ~3.2 t of steel (40 mm shell and sides, 80 mm lip, 50 mm pin bosses).

    Bodies (each a closed, outward-wound slab): the shell (top plate + back + bottom + lip) spanning
    y in [-width/2, width/2]; two side plates outside it, y in +-[width/2, width/2 + plate_thickness];
    two pin-boss ears around the hinge pin (origin) at y = +-ear_spacing/2, behind the top plate.
    """
    require(width > 0.3, "bucket.width", "must be > 0.3 m", width)
    require(0 < ear_spacing < width, "bucket.ear_spacing", "must be in (0, width)", ear_spacing)
    prof = bucket_profile(tip_radius, plate_thickness, lip_thickness, samples=samples)
    hw = 0.5 * width
    bodies = [
        _strip(prof.inner, prof.outer, -hw, hw),
        _prism(prof.side_outline, -hw - plate_thickness, -hw),
        _prism(prof.side_outline, hw, hw + plate_thickness),
        _prism(prof.ear_outline, -0.5 * ear_spacing - ear_thickness, -0.5 * ear_spacing),
        _prism(prof.ear_outline, 0.5 * ear_spacing, 0.5 * ear_spacing + ear_thickness),
    ]
    mesh = trimesh.util.concatenate(bodies)
    body_ids = np.concatenate([np.full(len(b.faces), i, np.int32) for i, b in enumerate(bodies)])
    steel_volume = sum(b.volume for b in bodies)
    area, centroid = _polygon_area_centroid(prof.cavity)
    opening = prof.mouth_top - prof.tip
    length = float(np.linalg.norm(opening))
    mouth_n2 = np.array([opening[1], -opening[0]]) / length  # outward normal of the closing edge tip -> top
    v = np.asarray(mesh.vertices)
    lo, hi = v.min(0), v.max(0)
    centre = 0.5 * (lo + hi)
    return BucketGeometry(
        vertices=v.copy(), faces=np.asarray(mesh.faces, np.int32), face_normals=np.asarray(mesh.face_normals).copy(),
        body_ids=body_ids, width=float(width), tip_radius=float(tip_radius),
        tip=np.array([prof.tip[0], 0.0, prof.tip[1]]), thickness=0.0, plate_thickness=float(plate_thickness),
        lip_thickness=float(lip_thickness), struck_volume=area * width,
        heaped_volume=area * width + heap_volume_1to1(length, width),
        cavity_centre=np.array([centroid[0], 0.0, centroid[1]]),
        mouth_normal=np.array([mouth_n2[0], 0.0, mouth_n2[1]]),
        mass=STEEL_DENSITY * steel_volume, bounding_sphere_centre=centre,
        bounding_sphere_radius=float(np.linalg.norm(v - centre, axis=1).max()), profile=prof,
    )
