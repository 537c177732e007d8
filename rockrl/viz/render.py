"""Episode rendering: a side view (x-z) over a top view (x-y), rasterised with numpy (headless, no GUI).

Everything is drawn in the env-local world frame (the base frame at zero tilt: origin at the swing pin,
x to the rear of the machine, z up). Quantities the env reports in the tilted base frame (manipulator
links, goal) are rotated into it about the tilt pivot, as the simulator does (``rockrl.sim.world``).

- ``Stage``: what does not change during an episode (bed box, bucket geometry in frame B, goal size).
- ``Scene``: one instant (soil particles, rock spheres, bucket pose, links, tilt, goal); build it from a
  live ``World`` with ``scene_from_world`` or from a recorded episode (``rockrl.replay``).
- ``render_frame(stage, scene, layout)`` -> (H, W, 3) uint8 RGB.
- ``write_video(frames, path, fps)``: ``.mp4`` (imageio-ffmpeg, H.264) or ``.gif`` (imageio/Pillow).

Colours are flat so that tests and tools can find objects by exact colour: ``ROCK_RGB``, ``BUCKET_RGB``,
``LINK_RGB``, ``GOAL_RGB``. Soil particles are coloured by speed (viridis, 0 .. ``speed_max`` m/s) or by
depth below the initial surface (a sand ramp) and drawn far-to-near (painter's order with a per-pixel
depth test), so the nearest particle owns each pixel.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.path import Path as MplPath
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from rockrl.util.errors import ConfigError, require

BACKGROUND_RGB = (236, 240, 245)
BED_RGB = (120, 120, 120)
ROCK_RGB = (200, 40, 40)
BUCKET_RGB = (40, 70, 160)
BUCKET_SIDE_RGB = (40, 70, 160)  # blended at BUCKET_SIDE_ALPHA over what is behind
BUCKET_SIDE_ALPHA = 0.35
LINK_RGB = (235, 180, 0)
CYLINDER_RGB = (90, 90, 90)
GOAL_RGB = (0, 170, 0)
SEPARATOR_RGB = (60, 60, 60)
# sand ramp for depth colouring: surface -> bed bottom (stays far from ROCK_RGB and BUCKET_RGB)
DEPTH_TOP_RGB = np.array([232, 205, 150], np.float32)
DEPTH_BOTTOM_RGB = np.array([120, 88, 52], np.float32)
LINK_WIDTH = {"boom": 0.45, "arm": 0.35, "bucket": 0.15, "bucket_linkage": 0.12,
              "boom_cylinder": 0.18, "arm_cylinder": 0.16, "bucket_cylinder": 0.14}  # m, drawn thickness
TOP_LINK_WIDTH = 0.08  # m, links in the top view
BODY_RGB = (150, 150, 150)
TRACK_RGB = (70, 70, 70)
# drawing only (the physics uses the machine config): track height and the upper structure's box in the
# base frame, m (x rear, z up; a CAT 365-class house is ~4.5 m long, its deck ~1.2 m above the tracks)
TRACK_HEIGHT = 1.1
HOUSE_X = (-1.3, 3.4)
HOUSE_Z_ABOVE_GROUND = (1.2, 2.3)
HOUSE_HALF_WIDTH = 1.5


@dataclasses.dataclass
class Layout:
    """Pixel layout: both views share the x range and the scale ``px_per_m``.

    Defaults: x in [-14.5, 3.5] m at 50 px/m = 900 px (bed and machine); side view z in [-2.0, 6.0]
    (400 px); top view y in [-2.56, 2.56] (256 px); 4 px separator. 900 x 660 total (even sizes, as
    H.264 needs).
    """

    x_range: tuple[float, float] = (-14.5, 3.5)
    z_range: tuple[float, float] = (-2.0, 6.0)
    y_range: tuple[float, float] = (-2.56, 2.56)
    px_per_m: float = 50.0
    separator_px: int = 4
    colour_by: str = "speed"  # speed | depth
    speed_max: float = 0.5    # m/s at the top of the speed colour map

    def __post_init__(self):
        require(self.colour_by in ("speed", "depth"), "render.colour_by", "must be speed or depth", self.colour_by)
        require(self.px_per_m > 0 and self.speed_max > 0, "render.px_per_m", "scale and speed_max must be > 0")

    def size(self, lo_hi) -> int:
        return int(round((lo_hi[1] - lo_hi[0]) * self.px_per_m))

    @property
    def width(self) -> int:
        return self.size(self.x_range)

    @property
    def side_height(self) -> int:
        return self.size(self.z_range)

    @property
    def top_height(self) -> int:
        return self.size(self.y_range)

    @property
    def height(self) -> int:
        return self.side_height + self.separator_px + self.top_height

    def side_px(self, x, z) -> np.ndarray:
        """World (x, z) m -> (row, col) float pixels of the full frame (side view on top)."""
        x, z = np.asarray(x, np.float64), np.asarray(z, np.float64)
        return np.stack([(self.z_range[1] - z) * self.px_per_m, (x - self.x_range[0]) * self.px_per_m], -1)

    def top_px(self, x, y) -> np.ndarray:
        """World (x, y) m -> (row, col) float pixels of the full frame (+y drawn up)."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        row0 = self.side_height + self.separator_px
        return np.stack([row0 + (self.y_range[1] - y) * self.px_per_m, (x - self.x_range[0]) * self.px_per_m], -1)


@dataclasses.dataclass
class Stage:
    """Static geometry of an episode (m). Bucket arrays are in frame B (pin at the origin, x to the tip)."""

    x_min: float
    x_max: float
    y_half: float
    surface_z: float
    z_floor: float
    delta_prox: float                 # goal square half side, m
    bucket_shell: np.ndarray          # (K, 2) x-z closed polygon of the shell's steel section
    bucket_side: np.ndarray           # (M, 2) x-z convex outline of a side plate
    bucket_ears: np.ndarray           # (E, 2) x-z convex outline of the pin-boss plates (hinge, link pin)
    bucket_vertices: np.ndarray       # (V, 3) mesh vertices (top-view footprint = hull of their x-y)
    ground_z: float = -1.3            # machine: track contact plane (base frame), m
    track_length: float = 5.3         # m
    track_gauge: float = 2.75         # m, track centre to centre
    shoe_width: float = 0.65          # m

    @property
    def pivot(self) -> np.ndarray:
        """Tilt pivot (world): the machine rotates about (0, 0, surface_z), as in rockrl.sim.world."""
        return np.array([0.0, 0.0, self.surface_z])

    def as_arrays(self) -> dict:
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, d) -> "Stage":
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name not in d and f.default is not dataclasses.MISSING:
                continue  # recorded before the field existed: its default
            v = np.asarray(d[f.name])
            kw[f.name] = float(v) if v.ndim == 0 else v
        return cls(**kw)


@dataclasses.dataclass
class Scene:
    """One instant. World frame unless noted; m, m/s."""

    soil_pos: np.ndarray          # (P, 3)
    soil_speed: np.ndarray        # (P,) |v|
    soil_radius: np.ndarray       # (P,)
    rock_sphere_pos: np.ndarray   # (S, 3)
    rock_sphere_radius: np.ndarray  # (S,)
    bucket_xform: np.ndarray      # (7,) position, quaternion (x, y, z, w): frame B -> world
    links: dict                   # name -> (n, 2) polyline, tilted base frame (x, z)
    pitch_roll: np.ndarray        # (2,) rad
    goal: np.ndarray              # (2,) goal (x, z), tilted base frame
    t: float = 0.0                # s since the episode start
    q: np.ndarray | None = None   # (3,) cylinder strokes (m) the links were computed from


def tilt_matrix(pitch_roll) -> np.ndarray:
    """Base -> world rotation: pitch about +y, then roll about +x (rockrl.sim.world.tilt_rotation)."""
    pitch, roll = float(pitch_roll[0]), float(pitch_roll[1])
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    r_pitch = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    r_roll = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return r_roll @ r_pitch


def base_xz_to_world(points_xz, pitch_roll, pivot) -> np.ndarray:
    """(n, 2) base-frame (x, z) points in the machine's plane y = 0 -> (n, 3) world points."""
    p = np.asarray(points_xz, np.float64).reshape(-1, 2)
    p3 = np.stack([p[:, 0], np.zeros(len(p)), p[:, 1]], 1)
    return pivot + (p3 - pivot) @ tilt_matrix(pitch_roll).T


def bucket_to_world(points_B, xform) -> np.ndarray:
    """(n, 3) frame-B points -> world with the bucket transform (p, q_xyzw)."""
    xform = np.asarray(xform, np.float64)
    return Rotation.from_quat(xform[3:7]).apply(np.asarray(points_B, np.float64)) + xform[:3]


def _xz_to_B(points_xz) -> np.ndarray:
    p = np.asarray(points_xz, np.float64)
    return np.stack([p[:, 0], np.zeros(len(p)), p[:, 1]], 1)


# ------------------------------------------------------------------------------------------------------
# numpy rasteriser (pixels are (row, col); a pixel is covered when its centre is inside the shape)
# ------------------------------------------------------------------------------------------------------


def _clip_box(img, rows, cols, pad):
    h, w = img.shape[:2]
    r0, r1 = int(max(0, np.floor(rows.min() - pad))), int(min(h, np.ceil(rows.max() + pad) + 1))
    c0, c1 = int(max(0, np.floor(cols.min() - pad))), int(min(w, np.ceil(cols.max() + pad) + 1))
    return r0, r1, c0, c1


def _blend(img, mask, r0, c0, rgb, alpha):
    region = img[r0:r0 + mask.shape[0], c0:c0 + mask.shape[1]]
    if alpha >= 1.0:
        region[mask] = rgb
    else:
        region[mask] = (alpha * np.asarray(rgb, np.float32) + (1 - alpha) * region[mask]).astype(np.uint8)


def fill_polygon(img, poly_px, rgb, alpha=1.0):
    """Fill the polygon (n, 2) (row, col) pixel coordinates (even-odd rule)."""
    poly = np.asarray(poly_px, np.float64)
    if len(poly) < 3:
        return
    r0, r1, c0, c1 = _clip_box(img, poly[:, 0], poly[:, 1], 1)
    if r1 <= r0 or c1 <= c0:
        return
    rr, cc = np.mgrid[r0:r1, c0:c1]
    pts = np.stack([rr.ravel() + 0.5, cc.ravel() + 0.5], 1)
    mask = MplPath(poly).contains_points(pts).reshape(rr.shape)
    _blend(img, mask, r0, c0, rgb, alpha)


def draw_polyline(img, pts_px, width_px, rgb, closed=False):
    """Thick polyline: pixels within width/2 of any segment (round joints)."""
    pts = np.asarray(pts_px, np.float64)
    if closed:
        pts = np.concatenate([pts, pts[:1]])
    half = max(0.5, 0.5 * width_px)
    for a, b in zip(pts[:-1], pts[1:]):
        seg = np.stack([a, b])
        r0, r1, c0, c1 = _clip_box(img, seg[:, 0], seg[:, 1], half + 1)
        if r1 <= r0 or c1 <= c0:
            continue
        rr, cc = np.mgrid[r0:r1, c0:c1]
        p = np.stack([rr + 0.5, cc + 0.5], -1)
        d = b - a
        s = np.clip(((p - a) @ d) / max(d @ d, 1e-12), 0.0, 1.0)
        dist = np.linalg.norm(p - (a + s[..., None] * d), axis=-1)
        _blend(img, dist <= half, r0, c0, rgb, 1.0)


def fill_discs(img, centres_px, radii_px, colours, depth):
    """Filled discs; where discs overlap the one with the smallest ``depth`` (nearest) wins.

    centres_px (n, 2) (row, col), radii_px (n,), colours (n, 3) uint8, depth (n,) (any unit).
    """
    c = np.asarray(centres_px, np.float64).reshape(-1, 2)
    if len(c) == 0:
        return
    h, w = img.shape[:2]
    radii = np.maximum(np.asarray(radii_px, np.float64), 0.5)
    idx_all, src_all = [], []
    for r in np.unique(np.ceil(radii)):  # one stencil per integer radius bucket
        sel = np.nonzero(np.ceil(radii) == r)[0]
        k = int(r)
        dr, dc = np.mgrid[-k:k + 1, -k:k + 1]
        dr, dc = dr.ravel(), dc.ravel()
        base_r = np.floor(c[sel, 0]).astype(np.int64)
        base_c = np.floor(c[sel, 1]).astype(np.int64)
        rows = base_r[:, None] + dr[None, :]
        cols = base_c[:, None] + dc[None, :]
        inside = ((rows + 0.5 - c[sel, 0:1]) ** 2 + (cols + 0.5 - c[sel, 1:2]) ** 2 <= radii[sel, None] ** 2)
        inside &= (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        src = np.broadcast_to(sel[:, None], rows.shape)
        idx_all.append((rows * w + cols)[inside])
        src_all.append(src[inside])
    idx = np.concatenate(idx_all)
    src = np.concatenate(src_all)
    if len(idx) == 0:
        return
    key = np.asarray(depth, np.float64)[src]
    order = np.lexsort((-key, idx))  # by pixel, then farthest first: the last entry per pixel is nearest
    idx, src = idx[order], src[order]
    last = np.ones(len(idx), bool)
    last[:-1] = idx[1:] != idx[:-1]
    flat = img.reshape(-1, 3)
    flat[idx[last]] = np.asarray(colours, np.uint8)[src[last]]


# ------------------------------------------------------------------------------------------------------


def soil_colours(scene: Scene, stage: Stage, layout: Layout) -> np.ndarray:
    """(P, 3) uint8 per particle: viridis of |v| / speed_max, or the sand ramp by depth below the surface."""
    if layout.colour_by == "speed":
        u = np.clip(np.asarray(scene.soil_speed, np.float64) / layout.speed_max, 0.0, 1.0)
        return (colormaps["viridis"](u)[:, :3] * 255).astype(np.uint8)
    depth = (stage.surface_z - np.asarray(scene.soil_pos)[:, 2]) / max(stage.surface_z - stage.z_floor, 1e-6)
    u = np.clip(depth, 0.0, 1.0)[:, None]
    return ((1 - u) * DEPTH_TOP_RGB + u * DEPTH_BOTTOM_RGB).astype(np.uint8)


def render_frame(stage: Stage, scene: Scene, layout: Layout | None = None) -> np.ndarray:
    """One RGB frame (layout.height, layout.width, 3) uint8: side view (x-z) above top view (x-y)."""
    L = layout or Layout()
    img = np.empty((L.height, L.width, 3), np.uint8)
    img[:] = BACKGROUND_RGB
    img[L.side_height:L.side_height + L.separator_px] = SEPARATOR_RGB
    s = L.px_per_m
    pivot = stage.pivot
    soil = np.asarray(scene.soil_pos, np.float64).reshape(-1, 3)
    srad = np.asarray(scene.soil_radius, np.float64) * s
    scol = soil_colours(scene, stage, L)
    rock = np.asarray(scene.rock_sphere_pos, np.float64).reshape(-1, 3)
    rrad = np.asarray(scene.rock_sphere_radius, np.float64) * s
    rcol = np.tile(np.array(ROCK_RGB, np.uint8), (len(rock), 1))
    # soil and rock together, so that soil in front of the rock hides it (side view: viewer at -y)
    centres_side = L.side_px(np.concatenate([soil[:, 0], rock[:, 0]]), np.concatenate([soil[:, 2], rock[:, 2]]))
    fill_discs(img, centres_side, np.concatenate([srad, rrad]), np.concatenate([scol, rcol]),
               depth=np.concatenate([soil[:, 1], rock[:, 1]]))
    centres_top = L.top_px(np.concatenate([soil[:, 0], rock[:, 0]]), np.concatenate([soil[:, 1], rock[:, 1]]))
    fill_discs(img, centres_top, np.concatenate([srad, rrad]), np.concatenate([scol, rcol]),
               depth=-np.concatenate([soil[:, 2], rock[:, 2]]))  # viewer above: highest is nearest

    # bed box (rigid walls and bottom)
    box_side = L.side_px([stage.x_min, stage.x_min, stage.x_max, stage.x_max],
                         [stage.surface_z + 0.3, stage.z_floor, stage.z_floor, stage.surface_z + 0.3])
    draw_polyline(img, box_side, 2, BED_RGB)
    box_top = L.top_px([stage.x_min, stage.x_max, stage.x_max, stage.x_min], [-stage.y_half, -stage.y_half,
                                                                              stage.y_half, stage.y_half])
    draw_polyline(img, box_top, 2, BED_RGB, closed=True)

    # machine body (drawing only): tracks and house, tilted with the base
    g = stage.ground_z
    tl = 0.5 * stage.track_length
    for xz, rgb in ((((-tl, g), (tl, g), (tl, g + TRACK_HEIGHT), (-tl, g + TRACK_HEIGHT)), TRACK_RGB),
                    (((HOUSE_X[0], g + HOUSE_Z_ABOVE_GROUND[0]), (HOUSE_X[1], g + HOUSE_Z_ABOVE_GROUND[0]),
                      (HOUSE_X[1], g + HOUSE_Z_ABOVE_GROUND[1]), (HOUSE_X[0], g + HOUSE_Z_ABOVE_GROUND[1])), BODY_RGB)):
        pw = base_xz_to_world(np.array(xz), scene.pitch_roll, pivot)
        fill_polygon(img, L.side_px(pw[:, 0], pw[:, 2]), rgb)
    R = tilt_matrix(scene.pitch_roll)
    hw = 0.5 * stage.shoe_width
    for (y0, y1), rgb in (((-HOUSE_HALF_WIDTH, HOUSE_HALF_WIDTH), BODY_RGB),
                          ((-0.5 * stage.track_gauge - hw, -0.5 * stage.track_gauge + hw), TRACK_RGB),
                          ((0.5 * stage.track_gauge - hw, 0.5 * stage.track_gauge + hw), TRACK_RGB)):
        x0, x1 = (HOUSE_X if rgb == BODY_RGB else (-tl, tl))
        corners = np.array([[x0, y0, g], [x1, y0, g], [x1, y1, g], [x0, y1, g]])
        pw = pivot + (corners - pivot) @ R.T
        fill_polygon(img, L.top_px(pw[:, 0], pw[:, 1]), rgb)

    # bucket: side plate (translucent, the cavity stays visible), steel section, top-view footprint
    for outline in (stage.bucket_side, stage.bucket_ears):
        side_w = bucket_to_world(_xz_to_B(outline), scene.bucket_xform)
        fill_polygon(img, L.side_px(side_w[:, 0], side_w[:, 2]), BUCKET_SIDE_RGB, BUCKET_SIDE_ALPHA)
    shell_w = bucket_to_world(_xz_to_B(stage.bucket_shell), scene.bucket_xform)
    fill_polygon(img, L.side_px(shell_w[:, 0], shell_w[:, 2]), BUCKET_RGB)
    verts = bucket_to_world(stage.bucket_vertices, scene.bucket_xform)[:, :2]
    hull = verts[ConvexHull(verts).vertices]
    fill_polygon(img, L.top_px(hull[:, 0], hull[:, 1]), BUCKET_SIDE_RGB, BUCKET_SIDE_ALPHA)
    draw_polyline(img, L.top_px(hull[:, 0], hull[:, 1]), 2, BUCKET_RGB, closed=True)

    # manipulator (tilted base frame -> world), cylinders under the links
    # (the "bucket" polyline is skipped: the bucket's own section is drawn; top view: thin centre lines
    # so that the rock under the boom stays visible)
    for name in sorted(scene.links, key=lambda n: 0 if n.endswith("cylinder") else 1):
        if name == "bucket":
            continue
        pw = base_xz_to_world(scene.links[name], scene.pitch_roll, pivot)
        rgb = CYLINDER_RGB if name.endswith("cylinder") else LINK_RGB
        draw_polyline(img, L.side_px(pw[:, 0], pw[:, 2]), LINK_WIDTH.get(name, 0.15) * s, rgb)
        if not name.endswith("cylinder"):
            draw_polyline(img, L.top_px(pw[:, 0], pw[:, 1]), TOP_LINK_WIDTH * s, rgb)

    # goal square (side 2 delta_prox in the base x-z plane); top view: the same x extent at |y| < delta_prox
    # (the goal has no y: it lies in the machine's plane)
    gx, gz = float(scene.goal[0]), float(scene.goal[1])
    d = stage.delta_prox
    sq = base_xz_to_world([[gx - d, gz - d], [gx + d, gz - d], [gx + d, gz + d], [gx - d, gz + d]],
                          scene.pitch_roll, pivot)
    draw_polyline(img, L.side_px(sq[:, 0], sq[:, 2]), 3, GOAL_RGB, closed=True)
    draw_polyline(img, L.top_px([sq[0, 0], sq[1, 0], sq[1, 0], sq[0, 0]], [-d, -d, d, d]), 3, GOAL_RGB, closed=True)
    return img


_FONT = None
LABEL_RGB = (25, 25, 25)


def text_mask(text: str, size_pt: float = 11.0) -> np.ndarray:
    """(h, w) float alpha in [0, 1] of ``text`` in DejaVu Sans (matplotlib's bundled font; no display needed)."""
    global _FONT
    from matplotlib import font_manager, ft2font

    if _FONT is None:
        _FONT = ft2font.FT2Font(font_manager.findfont("DejaVu Sans"))
    _FONT.clear()
    _FONT.set_size(size_pt, 72)
    _FONT.set_text(text)
    _FONT.draw_glyphs_to_bitmap(antialiased=True)
    return np.asarray(_FONT.get_image(), np.float32) / 255.0


def draw_text(img, text: str, row: int, col: int, rgb=LABEL_RGB, size_pt: float = 11.0) -> int:
    """Blend ``text`` into ``img`` with its top-left corner at (row, col); returns its width in px."""
    a = text_mask(text, size_pt)
    h, w = min(a.shape[0], img.shape[0] - row), min(a.shape[1], img.shape[1] - col)
    if h > 0 and w > 0:
        region = img[row:row + h, col:col + w].astype(np.float32)
        alpha = a[:h, :w, None]
        img[row:row + h, col:col + w] = (alpha * np.asarray(rgb, np.float32) + (1 - alpha) * region).astype(np.uint8)
    return a.shape[1]


def label_frame(img: np.ndarray, scene: Scene, layout: Layout | None = None, title: str = "") -> np.ndarray:
    """Labels on a rendered frame (in place; returns it): ``title`` (e.g. the scenario) and the time at the top left
    of the side view, and a colour legend at the top right: rock, bucket, goal, and the soil's colour scale."""
    L = layout or Layout()
    draw_text(img, f"{title}   t = {float(scene.t):5.2f} s".strip(), 6, 8, size_pt=12)
    row, col = 6, L.width - 190
    for name, rgb in (("rock", ROCK_RGB), ("bucket", BUCKET_RGB), ("goal (2 x delta_prox)", GOAL_RGB)):
        img[row + 3:row + 13, col:col + 10] = rgb
        draw_text(img, name, row, col + 16)
        row += 18
    ramp = np.linspace(0.0, 1.0, 100)
    if L.colour_by == "speed":
        colours = (colormaps["viridis"](ramp)[:, :3] * 255).astype(np.uint8)
        name, lo, hi = "soil speed", "0", f"{L.speed_max:g} m/s"
    else:
        colours = ((1 - ramp[:, None]) * DEPTH_TOP_RGB + ramp[:, None] * DEPTH_BOTTOM_RGB).astype(np.uint8)
        name, lo, hi = "soil depth", "surface", "bottom"
    img[row + 3:row + 13, col:col + 100] = colours[None, :, :]
    draw_text(img, name, row, col + 106)
    draw_text(img, lo, row + 15, col, size_pt=9)
    draw_text(img, hi, row + 15, col + 100 - text_mask(hi, 9).shape[1], size_pt=9)
    return img


# ------------------------------------------------------------------------------------------------------


def stage_from_world(world, delta_prox: float) -> Stage:
    b, m = world.bucket, world.machine
    return Stage(x_min=world.x_min, x_max=world.x_max, y_half=world.y_half, surface_z=world.surface_z,
                 z_floor=world.z_floor, delta_prox=float(delta_prox),
                 bucket_shell=np.asarray(b.profile.shell_outline, np.float32),
                 bucket_side=np.asarray(b.profile.side_outline, np.float32),
                 bucket_ears=np.asarray(b.profile.ear_outline, np.float32),
                 bucket_vertices=np.asarray(b.vertices, np.float32), ground_z=float(m.ground_z),
                 track_length=float(m.track_length), track_gauge=float(m.track_gauge),
                 shoe_width=float(m.shoe_width))


def bucket_xform_from_kinematics(kinematics, q, pitch_roll, pivot) -> np.ndarray:
    """Bucket transform (p, q_xyzw) from the cylinder strokes q (m): frame B has its origin at the bucket
    pin and its x axis towards the cutting-edge tip, in the machine plane, then the base tilt."""
    k = kinematics.forward_kinematics(q)
    d = np.asarray(k["bucket_tip"]) - np.asarray(k["bucket_pin"])
    theta = np.arctan2(-d[1], d[0])  # rotation about +y maps x to (cos, 0, -sin)
    rot = tilt_matrix(pitch_roll) @ Rotation.from_euler("y", theta).as_matrix()
    pin = base_xz_to_world(np.asarray(k["bucket_pin"])[None], pitch_roll, pivot)[0]
    return np.concatenate([pin, Rotation.from_matrix(rot).as_quat()])


def rock_spheres_from_pose(world, env_index: int) -> np.ndarray:
    """(S, 3) world centres of the env's rock spheres from the rock's pose (CoM, quaternion xyzw)."""
    S = world.spheres_per_env
    ss = slice(env_index * S, (env_index + 1) * S)
    keep = world.sphere_radius.numpy()[ss] > 0
    local = np.array(world.sphere_local.numpy()[ss][keep], np.float64)
    pos = np.array(world.rock_pos.numpy()[env_index], np.float64)
    return Rotation.from_quat(np.array(world.rock_rot.numpy()[env_index], np.float64)).apply(local) + pos


def scene_from_world(world, env_index: int, goal, kinematics, t: float = 0.0, after_reset: bool = False) -> Scene:
    """Scene of one env of a live World. ``kinematics``: rockrl.sim.excavator.Excavator (link polylines).

    ``after_reset``: the World writes the bucket transform and the rock's sphere centres in the first
    substep of a step, so right after a reset they still hold the previous state; then the bucket is
    placed from q (linkage kinematics) and the spheres from the rock's pose instead.
    """
    # copy: on the CPU device wp.array.numpy() is zero-copy, so snapshot() arrays alias the live state
    snap = {k: np.array(v, copy=True) for k, v in world.snapshot(env_index).items()}
    xform, spheres = snap["bucket_xform"], snap["rock_sphere_pos"]
    if after_reset:
        xform = bucket_xform_from_kinematics(kinematics, snap["q"], snap["pitch_roll"],
                                             np.array([float(c) for c in world.pivot]))
        spheres = rock_spheres_from_pose(world, env_index).astype(np.float32)
    return Scene(soil_pos=snap["soil_pos"], soil_speed=np.linalg.norm(snap["soil_vel"], axis=-1),
                 soil_radius=snap["soil_radius"], rock_sphere_pos=spheres,
                 rock_sphere_radius=snap["rock_sphere_radius"], bucket_xform=xform,
                 links=kinematics.link_polylines(snap["q"]), pitch_roll=snap["pitch_roll"],
                 goal=np.asarray(goal, np.float64).reshape(2), t=float(t), q=snap["q"])


def write_video(frames, path: str | os.PathLike, fps: float = 30.0) -> Path:
    """Frames (list of (H, W, 3) uint8) -> .mp4 (H.264 via imageio-ffmpeg) or .gif. Returns the path."""
    import imageio.v2 as imageio

    path = Path(path)
    frames = [np.ascontiguousarray(f) for f in frames]
    require(len(frames) >= 1, "video", "no frames to write", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401  (ships its own ffmpeg binary)
        except ImportError:
            raise ConfigError("video: writing .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg)") from None
        with imageio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=7,
                                pixelformat="yuv420p", macro_block_size=2) as w:
            for f in frames:
                w.append_data(f)
    elif suffix == ".gif":
        imageio.mimsave(path, frames, format="GIF", duration=1000.0 / fps, loop=0)
    else:
        raise ConfigError(f"video: unknown video type {suffix!r} for {path} (use .mp4 or .gif)")
    return path
