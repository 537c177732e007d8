"""Rendering, videos and replays (CPU, sim=ci, headless): image content where the physics says it is."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from rockrl.config import compose
from rockrl.task.env import make_env
from rockrl.viz.render import (BUCKET_RGB, GOAL_RGB, ROCK_RGB, TRACK_RGB, Layout, Scene, base_xz_to_world,
                           bucket_xform_from_kinematics, fill_discs, render_frame, rock_spheres_from_pose, scene_from_world,
                           stage_from_world, write_video)
from rockrl.replay import load_episode, main as replay_main, record_policy_episode, save_episode, scenes
from rockrl.sim.excavator import Excavator


@pytest.fixture(scope="module")
def cfg():
    return compose(["sim=ci", "task.horizon=14"])


@pytest.fixture(scope="module")
def env(cfg):
    return make_env(cfg, num_envs=1, device="cpu")


@pytest.fixture(scope="module")
def live(env, cfg):
    """The env after 20 zero-action steps: the rock has dropped onto the soil."""
    td = env.reset()
    for _ in range(20):
        td.set("action", torch.zeros(1, 3))
        td = env.step_mdp(env.step(td))
    kin = Excavator(env.world.machine)
    stage = stage_from_world(env.world, cfg.task.delta_prox)
    scene = scene_from_world(env.world, 0, td["raw", "goal"][0].numpy(), kin, t=20 * env.world.control_dt)
    return stage, scene, kin


def _mask(img, rgb):
    return np.all(img == np.array(rgb, np.uint8), axis=-1)


def _silhouette_area_m2(centres_uv, radii, n=200_000, seed=0):
    """Monte Carlo area of a union of discs (m^2): an estimate independent of the rasteriser."""
    rng = np.random.default_rng(seed)
    lo, hi = (centres_uv - radii[:, None]).min(0), (centres_uv + radii[:, None]).max(0)
    p = lo + (hi - lo) * rng.random((n, 2))
    inside = (((p[:, None, :] - centres_uv[None]) ** 2).sum(-1) <= radii[None] ** 2).any(1)
    return float(inside.mean() * np.prod(hi - lo))


def test_fill_discs_area_and_nearest_wins():
    img = np.zeros((60, 80, 3), np.uint8)
    fill_discs(img, [[30, 30], [30, 42]], [10, 10], np.array([[255, 0, 0], [0, 255, 0]], np.uint8), depth=[1.0, 0.0])
    red, green = _mask(img, (255, 0, 0)).sum(), _mask(img, (0, 255, 0)).sum()
    assert abs(green - math.pi * 100) < 0.04 * math.pi * 100  # the nearer disc is whole
    assert img[30, 36, 1] == 255 and img[30, 25, 0] == 255  # overlap owned by the nearer (green) disc
    assert red < green
    img2 = np.zeros_like(img)  # same discs, depths swapped: now red is whole
    fill_discs(img2, [[30, 30], [30, 42]], [10, 10], np.array([[255, 0, 0], [0, 255, 0]], np.uint8), depth=[0.0, 1.0])
    assert abs(_mask(img2, (255, 0, 0)).sum() - math.pi * 100) < 0.04 * math.pi * 100


def test_frame_shows_rock_bucket_goal_where_they_are(live):
    stage, scene, kin = live
    L = Layout()
    img = render_frame(stage, scene, L)
    assert img.shape == (L.height, L.width, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # soil colours, objects, background

    # rock, side view: pixel area ~ the silhouette of its spheres (minus soil in front of it), centroid
    # near the projected spheres' silhouette centroid
    side = img[:L.side_height]
    rock = _mask(side, ROCK_RGB)
    sp, sr = scene.rock_sphere_pos, scene.rock_sphere_radius
    area_px = _silhouette_area_m2(sp[:, [0, 2]], sr) * L.px_per_m ** 2
    assert 0.5 * area_px < rock.sum() < 1.05 * area_px
    rows, cols = np.nonzero(rock)
    want = L.side_px(sp[:, 0], sp[:, 2]).mean(0)
    assert np.hypot(rows.mean() - want[0], cols.mean() - want[1]) < 0.2 * L.px_per_m
    # top view: rock pixels around its (x, y)
    top = img[L.side_height + L.separator_px:]
    r_top, c_top = np.nonzero(_mask(top, ROCK_RGB))
    wt = L.top_px(sp[:, 0].mean(), sp[:, 1].mean()) - np.array([L.side_height + L.separator_px, 0])
    assert len(r_top) > 0.5 * math.pi * (sr.max() * L.px_per_m) ** 2
    assert np.hypot(r_top.mean() - wt[0], c_top.mean() - wt[1]) < 0.2 * L.px_per_m

    # bucket: steel pixels at the cutting-edge tip given by the linkage kinematics (independent of the
    # World's bucket transform that placed the drawing)
    tip = base_xz_to_world(kin.link_polylines(scene.q)["bucket"][-1:], scene.pitch_roll, stage.pivot)[0]
    tr, tc = L.side_px(tip[0], tip[2])
    win = _mask(img[int(tr) - 4:int(tr) + 5, int(tc) - 4:int(tc) + 5], BUCKET_RGB)
    assert win.any()
    assert _mask(side, BUCKET_RGB).sum() > 100

    # goal square outline: green on its corners, not at its centre
    gx, gz = scene.goal
    d = stage.delta_prox
    for cx, cz in ((gx - d, gz - d), (gx + d, gz + d)):
        w = base_xz_to_world([[cx, cz]], scene.pitch_roll, stage.pivot)[0]
        r, c = L.side_px(w[0], w[2]).astype(int)
        assert _mask(img[r - 1:r + 2, c - 1:c + 2], GOAL_RGB).any()
    w = base_xz_to_world([[gx, gz]], scene.pitch_roll, stage.pivot)[0]
    r, c = L.side_px(w[0], w[2]).astype(int)
    assert not _mask(img[r - 2:r + 3, c - 2:c + 3], GOAL_RGB).any()


def test_rock_moves_with_its_spheres(live):
    stage, scene, _ = live
    L = Layout()
    base = render_frame(stage, scene, L)
    moved = Scene(**{**scene.__dict__, "rock_sphere_pos": scene.rock_sphere_pos + np.array([1.0, 0.0, 1.5])})
    img = render_frame(stage, moved, L)
    r0, c0 = np.nonzero(_mask(base[:L.side_height], ROCK_RGB))
    r1, c1 = np.nonzero(_mask(img[:L.side_height], ROCK_RGB))
    assert c1.mean() - c0.mean() == pytest.approx(1.0 * L.px_per_m, abs=4)
    assert r0.mean() - r1.mean() == pytest.approx(1.5 * L.px_per_m, abs=8)  # lifted clear of the soil: whole
    empty = Scene(**{**scene.__dict__, "rock_sphere_pos": np.zeros((0, 3)), "rock_sphere_radius": np.zeros(0)})
    assert not _mask(render_frame(stage, empty, L), ROCK_RGB).any()


def test_soil_colour_by_speed_and_depth(live):
    stage, scene, _ = live
    L = Layout(colour_by="speed")
    fast = Scene(**{**scene.__dict__, "soil_speed": np.full_like(scene.soil_speed, 10.0)})
    img = render_frame(stage, fast, L)
    assert _mask(img, (253, 231, 36)).sum() > 1000  # viridis(1): every particle at or above speed_max
    still = Scene(**{**scene.__dict__, "soil_speed": np.zeros_like(scene.soil_speed)})
    assert _mask(render_frame(stage, still, L), (68, 1, 84)).sum() > 1000  # viridis(0)
    img = render_frame(stage, scene, Layout(colour_by="depth")).astype(float)
    L = Layout()
    r_top = int(L.side_px(0, stage.surface_z - 0.1)[0])
    r_bot = int(L.side_px(0, stage.z_floor + 0.1)[0])
    c0, c1 = L.side_px([stage.x_min + 0.5, stage.x_max - 0.5], [0, 0])[:, 1].astype(int)
    # deeper particles are darker (the ramp goes from light sand at the surface to dark at the bottom)
    assert img[r_bot, c0:c1].sum(-1).mean() < img[r_top, c0:c1].sum(-1).mean() - 40


def test_reset_frame_poses_match_world(env, live):
    """The reset frame's bucket (from q) and rock spheres (from the rock pose) agree with what the World
    computes itself in a step: bucket to the float32 kinematics, spheres to one substep of motion."""
    _, _, kin = live
    # a tilted base exercises the tilt convention: the machine body is set pitched and rolled (it swings back
    # on its springs during the step); the World places the bucket with the body's pitch/roll and heave
    m = env.world.machine
    u = env.world.base_u.numpy().copy()
    u[0, 1:] = [m.tilt_reference[0] + 0.1, m.tilt_reference[1] + 0.05]
    env.world.base_u.assign(u)
    env.world.step()  # zero speed command: the bucket holds still, the rock may still settle
    snap = env.world.snapshot(0)
    tilt = np.array(env.world.pitch_roll.numpy()[0], np.float64)
    assert abs(tilt[0]) > 0.01 and abs(tilt[1]) > 0.005
    pivot = np.array([float(c) for c in env.world.pivot]) + np.array([0.0, 0.0, float(env.world.base_heave.numpy()[0])])
    x = bucket_xform_from_kinematics(kin, np.array(snap["q"]), tilt, pivot)
    w = np.array(snap["bucket_xform"], float)
    assert np.allclose(x[:3], w[:3], atol=2e-3)
    assert abs(abs(float(np.dot(x[3:], w[3:]))) - 1.0) < 1e-5  # same rotation (q and -q)
    # the World placed the spheres at the start of the last substep, the pose is from its end
    w_ = env.world
    v, omega = np.linalg.norm(w_.rock_vel.numpy()[0]), np.linalg.norm(w_.rock_omega.numpy()[0])
    reach = np.linalg.norm(snap["rock_sphere_pos"] - snap["rock_pos"], axis=1).max()
    tol = (v + omega * reach) * w_.dt + 1e-4
    assert np.abs(rock_spheres_from_pose(w_, 0) - snap["rock_sphere_pos"]).max() < tol


def test_machine_drawing_tilts_with_the_base(live):
    """Pitch rotates the drawn tracks about the pivot: their bottom edge at x = -2 m rises by 2 tan(pitch)."""
    stage, scene, _ = live
    L = Layout()
    col = int(L.side_px(-2.0, 0.0)[1])

    def bottom_row(pitch):
        img = render_frame(stage, Scene(**{**scene.__dict__, "pitch_roll": np.array([pitch, 0.0])}), L)
        return np.nonzero(_mask(img[:L.side_height, col:col + 1], TRACK_RGB))[0].max()

    assert bottom_row(0.0) - bottom_row(0.1) == pytest.approx(2.0 * math.tan(0.1) * L.px_per_m, abs=1.5)


def test_video_files_roundtrip(tmp_path, live):
    import imageio.v2 as imageio

    stage, scene, _ = live
    frames = [render_frame(stage, Scene(**{**scene.__dict__, "rock_sphere_pos": scene.rock_sphere_pos
                                           + np.array([0.2 * k, 0, 1.0])}), Layout()) for k in range(4)]
    mp4 = write_video(frames, tmp_path / "v.mp4", fps=30)
    gif = write_video(frames, tmp_path / "v.gif", fps=30)
    back = [f for f in imageio.get_reader(mp4)]
    assert len(back) == 4 and back[0].shape == frames[0].shape
    assert np.abs(back[2].astype(float) - frames[2]).mean() < 6.0  # lossy H.264, same picture
    g = imageio.mimread(gif)
    assert len(g) == 4 and g[0].shape[:2] == frames[0].shape[:2]


def test_recorded_episode_replays(tmp_path, env):
    """An agent-style episode (zero-action policy) records, saves, loads and re-renders to video."""
    def still(td):
        td.set("action", torch.zeros(1, 3))
        return td

    ep = record_policy_episode(env, still, env_index=0, frame_stride=3, meta={"controller": "zero"})
    T = int(env.horizon)
    assert ep["info"]["length"] == T and ep["step"]["action"].shape == (T, 3)
    assert list(ep["frame"]["step"]) == [0, 3, 6, 9, 12, 14]  # every 3rd step and the last
    path = save_episode(ep, tmp_path / "ep.npz")
    back = load_episode(path)
    assert json.dumps(back["info"]) == json.dumps(ep["info"])  # (NaN time_to_goal compares by text)
    np.testing.assert_allclose(back["step"]["raw.rock_pos"], ep["step"]["raw.rock_pos"])
    a = render_frame(ep["stage"], list(scenes(ep))[-1])
    b = render_frame(back["stage"], list(scenes(back))[-1])
    assert (a == b).all(axis=-1).mean() > 0.995  # float16 soil positions: a few edge pixels may differ
    # rock drop: the last frame's rock is lower than the first (the reset places it 0.5 m above the soil)
    z = back["frame"]["rock_sphere_pos"][:, :, 2].mean(1)
    assert z[-1] < z[0] - 0.1
    assert replay_main([f"episode={path}", f"out={tmp_path / 'v'}", "formats=[mp4,gif]"]) == 0
    assert (tmp_path / "v" / "ep.mp4").stat().st_size > 1000 and (tmp_path / "v" / "ep.gif").stat().st_size > 1000
    (tmp_path / "v" / "ep.mp4").unlink()
    assert replay_main([str(path), "--out", str(tmp_path / "v"), "--formats", "mp4"]) == 0  # the 0.1 spelling
    assert (tmp_path / "v" / "ep.mp4").stat().st_size > 1000
    assert replay_main([str(tmp_path / "v" / "ep.gif")]) == 2  # not an episode: one-line error


def test_replay_cli_parsing(tmp_path, monkeypatch, capsys):
    """rockrl.replay is a Hydra app of conf/replay.yaml: episode=PATH or a list; the 0.1 argparse spelling (bare files,
    --out/--formats/--colour-by/--fps) maps to it; bad values are one-line errors; no run dir, no chdir."""
    import os

    from rockrl import replay as R

    assert R.legacy_argv(["a/b,c.npz"]) == ["episode='a/b,c.npz'"]
    assert R.legacy_argv(["x.npz", "y.npz", "--out", "o", "--formats", "mp4,gif", "--colour-by=depth", "--fps", "10",
                          "seed=1"]) == ["episode=['x.npz','y.npz']", "out='o'", "formats=['mp4','gif']",
                                         "colour_by=depth", "fps=10", "seed=1"]
    assert R.legacy_argv(["episode=e.npz", "-c", "job"]) == ["episode=e.npz", "-c", "job"]
    seen = []
    monkeypatch.setattr(R, "load_episode", lambda name: {"frame": {"step": [0]}, "info": {"success": 1.0}, "name": name})
    monkeypatch.setattr(R, "render_episode", lambda ep, paths, layout, fps: seen.append((ep["name"], paths,
                                                                                          layout.colour_by, fps)) or paths)
    monkeypatch.chdir(tmp_path)
    assert R.main(["d/a b,1.npz", "--formats", "gif"]) == 0
    assert seen[-1] == ("d/a b,1.npz", [Path("d/a b,1.gif")], "speed", None)
    assert R.main(["episode=[e1.npz,e2.npz]", "out=v", "colour_by=depth", "fps=12"]) == 0
    assert seen[-2:] == [("e1.npz", [Path("v/e1.mp4"), Path("v/e1.gif")], "depth", 12.0),
                         ("e2.npz", [Path("v/e2.mp4"), Path("v/e2.gif")], "depth", 12.0)]
    assert os.getcwd() == str(tmp_path) and list(tmp_path.iterdir()) == []
    capsys.readouterr()
    for bad, key in ((["out=v"], "episode"), (["e.npz", "formats=[avi]"], "formats"), (["e.npz", "colour_by=red"],
                     "colour_by"), (["e.npz", "fps=fast"], "fps"), (["e.npz", "--out"], "out"),
                     (["e.npz", "outdir=v"], "outdir")):
        assert R.main(bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: {key}:"), (bad, err)


def test_evaluate_video_true_writes_scenario_videos(tmp_path):
    """``python -m rockrl.evaluate ... video=true``: videos/<scenario>.mp4 and .gif plus the episode."""
    from rockrl import evaluate as E
    from rockrl import train as T

    run = tmp_path / "run"
    short = ["sim=ci", "device=cpu", "task.horizon=6", "ppo.steps_per_env=6", "logger.progress_bar=false"]
    T.main([*short, "ppo.total_steps=12", f"hydra.run.dir={run}"])
    out = tmp_path / "eval"
    E.main([f"checkpoint={run / 'checkpoints' / 'last.pt'}", "+scenario=sand", *short[:3], "episodes=2", "video=true",
            f"hydra.run.dir={out}"])
    s = json.loads((out / "eval.json").read_text())["scenarios"]["sand"]
    assert s["video"]["mp4"] == str(out / "videos" / "sand.mp4") and s["video"]["gif"] == str(out / "videos" / "sand.gif")
    import imageio.v2 as imageio

    frames = [f for f in imageio.get_reader(out / "videos" / "sand.mp4")]
    assert len(frames) == 4  # reset frame, steps 2, 4, 6 (stride 2, horizon 6)
    gif = imageio.mimread(out / "videos" / "sand.gif")
    assert len(gif) == 4 and _mask(gif[-1][..., :3], ROCK_RGB).sum() > 50  # the rock is in the picture
    ep = load_episode(out / "episodes" / "sand.npz")
    assert ep["meta"]["controller"] == "ppo" and ep["meta"]["scenario"] == "sand" and ep["info"]["length"] == 6


def test_label_frame_writes_title_time_and_legend():
    """Frames of a video carry the scenario, the time and a colour legend (drawn with matplotlib's bundled font)."""
    from rockrl.viz.render import label_frame

    L = Layout()
    blank = np.full((L.height, L.width, 3), 236, np.uint8)
    class _T:  # label_frame reads only scene.t
        t = 2.5

    img = label_frame(blank.copy(), _T(), L, "sand / ppo")
    changed = np.any(img != blank, axis=-1)
    assert changed[:20, :200].sum() > 100  # title and time, top left
    assert changed[:80, L.width - 190:].sum() > 500  # legend, top right
    assert not changed[100:].any()  # nothing below the label area
    legend_rock = img[9:19, L.width - 190:L.width - 180]
    assert np.all(legend_rock == np.array(ROCK_RGB, np.uint8))
