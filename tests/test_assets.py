"""Rock meshes, mass properties, sphere clumps, the bucket mesh (rockrl.sim.geometry, scripts/make_rocks.py)."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from omegaconf import OmegaConf

from rockrl.sim.geometry import (
    ClumpSettings, RockSet, bucket_profile, distance_to_surface, heap_volume_1to1, load_rock_mesh,
    make_bucket_mesh, mass_properties, point_in_cavity, points_inside, rock_shape_from_mesh, winding_number,
)
from rockrl.config import default_config
from rockrl.util.errors import AssetError, ConfigError
from scripts_loader import load_script

REPO = Path(__file__).resolve().parents[1]
ROCKS = ["rock_I", "rock_II", "rock_III", "rock_IV"]


def _make_rocks_module():
    return load_script("make_rocks")


def _clump(**changes) -> ClumpSettings:
    """The shipped rocks.clump with ``changes``."""
    return ClumpSettings.from_cfg({**default_config().rocks.clump, **changes})


def _write(mesh, path):
    mesh.export(str(path))
    return path


# ---------------------------------------------------------------------------------------------- rocks

def test_generator_reproduces_shipped_rocks(tmp_path):
    written = _make_rocks_module().write_rocks(tmp_path)
    for p in written:
        shipped = REPO / "assets" / "rocks" / p.name
        assert p.read_bytes() == shipped.read_bytes(), f"{p.name} differs from the shipped file: rerun the script"


def test_shipped_rocks_closed_sized_and_distinct(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative asset paths must resolve against the repo root from anywhere
    ext = {}
    for name in ROCKS:
        path = REPO / "assets" / "rocks" / f"{name}.obj"
        assert path.stat().st_size < 150_000
        mesh = load_rock_mesh(f"assets/rocks/{name}.obj")  # relative to the repo root
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
        ext[name] = np.sort(mesh.extents)[::-1]
        assert 0.8 <= ext[name][0] <= 1.2, (name, ext[name])
    for name in ("rock_I", "rock_II"):  # training rocks are roundish
        assert ext[name][2] / ext[name][0] > 0.6, (name, ext[name])
    assert ext["rock_III"][2] / ext["rock_III"][0] < 0.4   # flat slab
    assert ext["rock_IV"][0] / ext["rock_IV"][1] > 1.8     # elongated


def test_mass_properties_match_trimesh_for_a_density():
    rho = 2130.0
    shape = rock_shape_from_mesh("assets/rocks/rock_I.obj")
    mesh = trimesh.load(str(REPO / "assets/rocks/rock_I.obj"), force="mesh")
    mesh.density = rho
    assert shape.mass(rho) == pytest.approx(mesh.mass, rel=1e-12)
    np.testing.assert_allclose(shape.com, mesh.center_mass, atol=1e-12)
    np.testing.assert_allclose(shape.inertia(rho), mesh.moment_inertia, rtol=1e-10, atol=1e-9)
    assert shape.mass(2000.0) > 400.0  # a ~1 m boulder is about half a tonne


def test_sphere_and_box_inertia_analytic(tmp_path):
    r, rho = 0.5, 2000.0
    volume, com, inertia_unit = mass_properties(load_rock_mesh(_write(trimesh.creation.icosphere(4, radius=r), tmp_path / "ball.obj")))
    m_exact = rho * 4.0 / 3.0 * np.pi * r ** 3
    assert rho * volume == pytest.approx(m_exact, rel=5e-3)  # 5120-face polyhedron vs the true sphere
    np.testing.assert_allclose(com, 0.0, atol=1e-9)
    i_exact = 0.4 * m_exact * r ** 2
    np.testing.assert_allclose(rho * inertia_unit, i_exact * np.eye(3), rtol=0, atol=1e-2 * i_exact)
    a, b, c = 1.0, 0.6, 0.3  # a box is a polyhedron: its mass properties must be exact
    box = rock_shape_from_mesh(_write(trimesh.creation.box((a, b, c)), tmp_path / "box.obj"))
    m = rho * a * b * c
    assert box.mass(rho) == pytest.approx(m, rel=1e-12)
    np.testing.assert_allclose(box.inertia(rho), np.diag([m * (b * b + c * c), m * (a * a + c * c), m * (a * a + b * b)]) / 12,
                               rtol=1e-9, atol=1e-9)
    # lowest point below the CoM: the mesh's bottom face, or a clump sphere protruding through it
    assert c / 2 <= box.half_height <= c / 2 + _clump().protrusion + 1e-12


def test_distance_and_winding_exact_on_a_box():
    half = np.array([0.5, 0.3, 0.2])
    box = trimesh.creation.box(2 * half)
    p = np.random.default_rng(1).uniform(-1.0, 1.0, (500, 3))
    q = np.abs(p) - half
    exact = np.where((q <= 0).all(1), -q.max(1), np.linalg.norm(np.maximum(q, 0), axis=1))  # box SDF magnitude
    np.testing.assert_allclose(distance_to_surface(p, box.vertices, box.faces), exact, atol=1e-9)
    inside = (q < 0).all(1)
    np.testing.assert_array_equal(winding_number(p, box.vertices, box.faces) > 0.5, inside)
    np.testing.assert_array_equal(points_inside(p, box), inside)


@pytest.mark.parametrize("name", ROCKS)
def test_clump_inside_covering_and_spanning(name):
    settings = _clump()
    shape = rock_shape_from_mesh(f"assets/rocks/{name}.obj", settings=settings)
    mesh = load_rock_mesh(f"assets/rocks/{name}.obj")
    c_mesh = shape.sphere_centres + shape.com
    r = shape.sphere_radii
    assert 1 <= len(r) <= settings.max_spheres
    assert r.min() >= settings.min_radius - 1e-12 and r.max() <= settings.max_radius + 1e-12
    # inside: every centre in the mesh, no sphere out by more than the allowed protrusion (independent check)
    assert points_inside(c_mesh, mesh).all()
    out = r - distance_to_surface(c_mesh, mesh.vertices, mesh.faces)
    assert out.max() <= settings.protrusion + 1e-9, out.max()
    # covering: Monte-Carlo volume fraction of the mesh inside some sphere (independent sample)
    rng = np.random.default_rng(7)
    pts = rng.uniform(mesh.bounds[0], mesh.bounds[1], (4000, 3))
    pts = pts[points_inside(pts, mesh)]
    covered = (np.linalg.norm(pts[:, None] - c_mesh[None], axis=-1) <= r).any(1).mean()
    print(f"{name}: {len(r)} spheres, volume covered {covered:.3f}, surface {shape.quality.surface_coverage:.3f}, "
          f"extent ratio {np.round(shape.quality.extent_ratio, 3)}")
    assert covered >= 0.85, covered
    # spanning: clump bounding box matches the mesh's within ~5 % (6 % allowed)
    lo, hi = (c_mesh - r[:, None]).min(0), (c_mesh + r[:, None]).max(0)
    np.testing.assert_allclose((hi - lo) / mesh.extents, 1.0, atol=0.06)
    # surface fidelity: how far the mesh surface lies outside the clump (corners are rounded off)
    surf, _ = trimesh.sample.sample_surface(mesh, 3000, seed=3)
    surf = np.concatenate([surf, mesh.vertices])
    gap = (np.linalg.norm(surf[:, None] - c_mesh[None], axis=-1) - r).min(1)
    print(f"{name}: surface-to-clump gap max {gap.max():.3f} m, 95th pct {np.percentile(gap, 95):.3f} m")
    assert gap.max() < 0.065 and np.percentile(gap, 95) < 0.035  # soil particle radius is 0.08 m


def test_clump_of_a_ball_is_one_central_sphere(tmp_path):
    r = 0.4
    settings = _clump(max_spheres=8, max_radius=0.5, protrusion=0.0)
    shape = rock_shape_from_mesh(_write(trimesh.creation.icosphere(2, radius=r), tmp_path / "ball.obj"), settings=settings)
    h = 2 * r / settings.grid_cells  # candidate grid spacing
    big = np.argmax(shape.sphere_radii)
    assert np.linalg.norm(shape.sphere_centres[big]) <= h
    assert r - h <= shape.sphere_radii[big] <= r
    assert len(shape.sphere_radii) == 1  # it alone covers the surface; more spheres would add < min_gain
    assert shape.quality.surface_coverage == 1.0 and shape.quality.volume_coverage > 0.94  # ~(0.393/0.4)^3


def test_rockset_padded_arrays_from_cfg():
    cfg = OmegaConf.load(REPO / "conf/rocks/train.yaml")
    rs = RockSet.from_cfg(cfg, REPO)
    G, S = rs.sphere_radius.shape
    assert rs.names == ["rock_I", "rock_II"] and G == 2 and rs.sphere_local.shape == (G, S, 3)
    assert S == rs.num_spheres.max()
    for g, shape in enumerate(rs.shapes):
        n = rs.num_spheres[g]
        assert (rs.sphere_radius[g, n:] == 0).all() and (rs.sphere_radius[g, :n] > 0).all()
        np.testing.assert_allclose(rs.sphere_local[g, :n], shape.sphere_centres, atol=1e-6)
        reach = np.linalg.norm(rs.sphere_local[g, :n], axis=1) + rs.sphere_radius[g, :n]
        assert rs.bounding_radius[g] == pytest.approx(reach.max(), rel=1e-6)
        lowest = max(shape.com[2] - load_rock_mesh(shape.path).vertices[:, 2].min(),
                     (rs.sphere_radius[g, :n] - rs.sphere_local[g, :n, 2]).max())
        assert rs.half_height[g] == pytest.approx(lowest, rel=1e-6)
        assert rs.volume[g] == pytest.approx(shape.volume, rel=1e-6)
        np.testing.assert_allclose(rs.inertia_unit[g], shape.inertia_unit, rtol=1e-6)
    unseen = RockSet.from_cfg(OmegaConf.load(REPO / "conf/rocks/unseen.yaml"), REPO)
    assert unseen.names == ["rock_III", "rock_IV"]
    with pytest.raises(ConfigError, match="rocks.names"):
        RockSet.from_cfg({"names": ["a"], "paths": ["assets/rocks/rock_I.obj", "assets/rocks/rock_II.obj"]})
    with pytest.raises(ConfigError, match="rocks.clump"):
        RockSet.from_cfg({"names": ["a"], "paths": ["assets/rocks/rock_I.obj"], "clump": {"spheres": 3}})


def test_bad_meshes_raise_one_line_asset_errors(tmp_path):
    def err(path):
        with pytest.raises(AssetError) as e:
            load_rock_mesh(path)
        msg = str(e.value)
        assert "\n" not in msg and str(Path(path).name) in msg, msg
        return msg

    assert "not found" in err(tmp_path / "nope.obj")
    garbage = tmp_path / "garbage.obj"
    garbage.write_bytes(np.random.default_rng(0).bytes(3000))
    assert "not a valid .obj" in err(garbage)
    bad_ply = tmp_path / "junk.ply"
    bad_ply.write_bytes(np.random.default_rng(1).bytes(3000))
    assert "cannot read" in err(bad_ply)
    text = tmp_path / "words.stl"
    text.write_text("this is not a mesh\n")
    assert "no triangles" in err(text)
    tri = tmp_path / "triangle.obj"
    tri.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert "watertight" in err(tri)
    big = tmp_path / "mm.obj"
    _write(trimesh.creation.box((800.0, 600.0, 500.0)), big)
    assert "metres" in err(big)


def test_documented_repairs(tmp_path):
    box = trimesh.creation.box((1.0, 0.8, 0.6))
    # a missing face (one triangle of a box side): fill_holes closes it
    holed = _write(trimesh.Trimesh(box.vertices, box.faces[:-1], process=False), tmp_path / "holed.obj")
    assert load_rock_mesh(holed).volume == pytest.approx(0.48, rel=1e-9)
    # unmerged vertices (triangle soup) and inverted winding: merge_vertices + fix_normals
    soup = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(-1, 3)[:, ::-1], process=False)
    assert not soup.is_watertight
    fixed = load_rock_mesh(_write(soup, tmp_path / "soup.stl"))
    assert fixed.is_watertight and fixed.volume == pytest.approx(0.48, rel=1e-6)  # STL stores float32


# --------------------------------------------------------------------------------------------- bucket

def test_bucket_capacity_width_tip_and_frame():
    b = make_bucket_mesh(width=2.0, tip_radius=2.0)
    print(f"bucket: struck {b.struck_volume:.3f} m^3, heaped {b.heaped_volume:.3f} m^3, mass {b.mass:.0f} kg, "
          f"cavity centre {np.round(b.cavity_centre, 3)}, {len(b.faces)} faces")
    assert 0.85 * 3.8 <= b.heaped_volume <= 1.15 * 3.8
    assert 0.6 * b.heaped_volume < b.struck_volume < b.heaped_volume
    assert 2700.0 <= b.mass <= 3800.0
    # side plates: inner faces at y = +-width/2
    y_left = b.vertices[np.unique(b.faces[b.body_ids == 1]), 1]
    y_right = b.vertices[np.unique(b.faces[b.body_ids == 2]), 1]
    assert y_left.max() == pytest.approx(-1.0, abs=1e-12) and y_right.min() == pytest.approx(1.0, abs=1e-12)
    assert y_right.max() - y_right.min() == pytest.approx(b.plate_thickness)
    # tip: the steel reaching farthest from the pin is the cutting edge at ~ (tip_radius, 0, 0)
    np.testing.assert_allclose(b.tip, [2.0, 0.0, 0.0])
    reach = np.linalg.norm(b.vertices[:, [0, 2]], axis=1)
    assert 2.0 <= reach.max() <= 2.02
    assert np.linalg.norm(b.vertices[reach.argmax(), [0, 2]] - [2.0, 0.0]) < 0.03
    # frame: the mouth opens toward +z_B, the back bulges to -z_B, the cavity centre lies in the cavity
    assert b.mouth_normal[2] > 0.8
    assert b.vertices[:, 2].min() < -0.6
    assert point_in_cavity(b.cavity_centre, b)
    # the pin region: the origin lies inside the pin-boss plates' outline, outside the cavity
    assert not point_in_cavity(np.zeros(3), b)
    ear = b.profile.ear_outline  # convex: the origin is inside iff it is on the same side of every edge
    edge = np.roll(ear, -1, 0) - ear
    side = edge[:, 0] * -ear[:, 1] - edge[:, 1] * -ear[:, 0]  # 2-D cross(edge, origin - start)
    assert (side > 0).all() or (side < 0).all()
    # conservative bounding sphere
    assert (np.linalg.norm(b.vertices - b.bounding_sphere_centre, axis=1) <= b.bounding_sphere_radius + 1e-12).all()
    assert b.thickness == 0.0  # closed slabs: the collision adds no thickness


def test_bucket_mesh_closed_plates_agree_with_cavity():
    b = make_bucket_mesh()
    mesh = trimesh.Trimesh(b.vertices, b.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    for body in range(5):
        part = trimesh.Trimesh(b.vertices, b.faces[b.body_ids == body])
        assert part.is_watertight and part.volume > 0, body
    np.testing.assert_allclose(b.face_normals, mesh.face_normals, atol=1e-12)
    assert b.mass == pytest.approx(7850.0 * mesh.volume, rel=1e-9)
    rng = np.random.default_rng(3)
    lo, hi = b.vertices.min(0), b.vertices.max(0) + [0.0, 0.0, 1.0]
    pts = rng.uniform(lo, hi, (300_000, 3))
    box_volume = np.prod(hi - lo)
    # Monte-Carlo volumes of point_in_cavity vs the analytic struck and SAE J296 heaped volumes
    assert point_in_cavity(pts, b).mean() * box_volume == pytest.approx(b.struck_volume, rel=0.02)
    assert point_in_cavity(pts, b, heaped=True).mean() * box_volume == pytest.approx(b.heaped_volume, rel=0.02)
    # the steel does not intrude into the cavity, and lies right behind its inner surface
    cav = pts[point_in_cavity(pts, b)][:1500]
    assert (winding_number(cav, b.vertices, b.faces) < 0.5).all()
    p = b.profile
    mid = 0.5 * (p.inner + p.outer)[4:-8]  # mid-plane of the shell (leave out the bevelled edge)
    y = rng.uniform(-0.95, 0.95, len(mid))
    steel = np.stack([mid[:, 0], y, mid[:, 1]], 1)
    assert (winding_number(steel, b.vertices, b.faces) > 0.5).all()
    assert not point_in_cavity(steel, b).any()


def test_heap_formula_and_scaling():
    assert heap_volume_1to1(2.0, 2.0) == pytest.approx(2.0 ** 3 / 6)  # square: pyramid of height L/2
    assert heap_volume_1to1(1.0, 3.0) == pytest.approx(heap_volume_1to1(3.0, 1.0))
    b2, b19 = make_bucket_mesh(tip_radius=2.0), make_bucket_mesh(tip_radius=1.9, width=1.8)
    np.testing.assert_allclose(b19.tip, [1.9, 0.0, 0.0])
    assert b19.struck_volume == pytest.approx(b2.struck_volume * 0.95 ** 2 * 0.9, rel=1e-9)  # section ~ R^2
    prof = bucket_profile(2.0)
    outline = prof.shell_outline
    assert outline.shape[1] == 2 and len(outline) == 2 * len(prof.inner)
    with pytest.raises(ConfigError, match="bucket.width"):
        make_bucket_mesh(width=0.0)


def test_rock_larger_than_the_bucket_or_smaller_than_a_grain_is_a_one_line_error(tmp_path):
    from rockrl.sim.geometry import check_rocks_fit, make_bucket_mesh, rock_shape_from_mesh
    from rockrl.config import compose
    from rockrl.sim.world import World

    bucket = make_bucket_mesh()  # 3.81 m^3 heaped, 1.80 m mouth, 2.0 m wide
    paths = {"boulder": trimesh.creation.box((2.5, 2.5, 2.5)),  # 15.6 m^3: more than the bucket holds
             "ball": trimesh.creation.icosphere(subdivisions=3, radius=0.93),  # 3.3 m^3, but 1.86 m across the mouth
             "pebble": trimesh.creation.box((0.2, 0.15, 0.1))}  # below a sim=ci grain (0.28-0.31 m)
    shapes = {}
    for name, mesh in paths.items():
        _write(mesh, tmp_path / f"{name}.obj")
        shapes[name] = rock_shape_from_mesh(tmp_path / f"{name}.obj")
    for name, match in (("boulder", "larger than the bucket can hold .heaped capacity 3.81"),
                        ("ball", "smallest extent 1.8. m exceeds the bucket's opening 1.8 m"),
                        ("pebble", "smaller than a soil grain")):
        with pytest.raises(AssetError, match=match) as e:
            check_rocks_fit([shapes[name]], bucket, grain_diameter=0.308)
        assert "\n" not in str(e.value) and f"{name}.obj" in str(e.value)
    check_rocks_fit([rock_shape_from_mesh("assets/rocks/rock_I.obj")], bucket, 0.308)  # a shipped rock fits
    # the world checks its rocks against its bucket and its soil's largest grain
    with pytest.raises(AssetError, match="smaller than a soil grain"):
        World(compose(["sim=ci", f"rocks.paths=[{tmp_path / 'pebble.obj'}]", "rocks.names=[pebble]"]), device="cpu")
