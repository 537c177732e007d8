"""Recorded episodes (human or agent): one ``.npz`` per episode, re-rendered to video by ``rockrl.viz.render``.

    python -m rockrl.replay episode=outputs/run/episodes/human/episode_000.npz [out=DIR] ['formats=[mp4,gif]']
        [colour_by=speed|depth] [fps=N]          # several: 'episode=[a.npz,b.npz]'; a bare PATH is read as episode=PATH

Episode file (``np.savez_compressed``; FORMAT_VERSION 1), T control steps, F rendered frames:

| key                | shape        | meaning                                                               |
|--------------------|--------------|-----------------------------------------------------------------------|
| ``meta``           | json str     | controller, scenario, control_dt (s), frame_stride, seed, format      |
| ``info``           | json str     | episode row as rockrl.evaluate's run_episodes rows (success, return,  |
|                    |              | length, time_to_goal, max_tilt, ...; the env's ("episode", k) at done)|
| ``step.t``         | (T,)         | s, time at the end of each control step                              |
| ``step.action``    | (T, 3)       | the env action in [-1, 1] (boom, arm, bucket)                         |
| ``step.reward``    | (T,)         | paper reward                                                          |
| ``step.raw.<k>``   | (T, n)       | every ("raw", k) of the env (SI units, kN): q, rock_pos, goal, ...    |
| ``frame.step``     | (F,)         | control step of each frame (0 = the reset state)                      |
| ``frame.<k>``      | (F, ...)     | Scene fields (rockrl.viz.render.Scene): soil_pos float16 (P, 3) world m,  |
|                    |              | soil_speed float16 m/s, rock_sphere_pos, bucket_xform, pitch_roll,    |
|                    |              | goal, t, q; ``frame.links.<name>`` (F, n, 2) base-frame polylines        |
| ``const.<k>``      |              | soil_radius (P,), rock_sphere_radius (S,)                             |
| ``stage.<k>``      |              | rockrl.viz.render.Stage (bed box, bucket section/vertices, delta_prox)    |

A frame is kept every ``frame_stride`` control steps and at the last step (60 Hz control, stride 2:
30 frames/s of simulated time). Soil positions are float16 (about 4 mm resolution at |x| < 16 m).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from rockrl.util.errors import AssetError, ConfigError, require
from rockrl.viz.render import (Layout, Scene, Stage, label_frame, render_frame, scene_from_world, stage_from_world,
                                write_video)

FORMAT_VERSION = 1
HUMAN_EPISODE_DIR = Path("episodes") / "human"  # under a run dir: the episodes python -m rockrl.teleop recorded
SCENE_FRAME_KEYS = ("soil_pos", "soil_speed", "rock_sphere_pos", "bucket_xform", "pitch_roll", "goal", "t", "q")


def _row(td_episode, i: int) -> dict:
    return {k: float(td_episode.get(k)[i].float().reshape(-1)[0]) for k in td_episode.keys()}


class EpisodeRecorder:
    """Records one env (``env_index``) of a RockCaptureEnv (or a TransformedEnv around one).

    Call ``begin(td)`` with the reset output, then ``step(td)`` with each ``env.step`` output (before
    any reset of finished envs): it returns the finished episode (a dict, see ``save_episode``) at the
    step where that env is done, else None. Frames are World snapshots (host copies: slow path).
    """

    def __init__(self, env, env_index: int = 0, frame_stride: int = 2, meta: dict | None = None):
        from rockrl.sim.excavator import Excavator

        base = getattr(env, "base_env", env)
        require(hasattr(base, "world"), "env_factory", "recording needs rockrl.task.env.RockCaptureEnv (a World to snapshot)")
        require(int(frame_stride) >= 1, "frame_stride", "must be >= 1", frame_stride)
        self.base, self.world = base, base.world
        self.i, self.stride = int(env_index), int(frame_stride)
        self.kinematics = Excavator(self.world.machine)
        self.stage = stage_from_world(self.world, base.reward_params.delta_prox)
        self.meta = dict(meta or {})
        self.meta.update(control_dt=float(self.world.control_dt), frame_stride=self.stride, format=FORMAT_VERSION)
        self._steps: list[dict] = []
        self._frames: list[Scene] = []
        self._frame_steps: list[int] = []

    def _frame(self, goal, k: int):
        self._frames.append(scene_from_world(self.world, self.i, goal, self.kinematics, t=k * self.world.control_dt,
                                             after_reset=(k == 0)))
        self._frame_steps.append(k)

    def frame_at(self, step: int) -> Scene | None:
        """The frame recorded at control step ``step`` of the current episode, if it was the latest one."""
        return self._frames[-1] if self._frame_steps and self._frame_steps[-1] == step else None

    def begin(self, td):
        self._steps, self._frames, self._frame_steps = [], [], []
        self._frame(td.get(("raw", "goal"))[self.i].cpu().numpy(), 0)

    def step(self, td) -> dict | None:
        i = self.i
        nxt = td.get("next")
        raw = {k: v[i].detach().cpu().float().numpy().reshape(-1) for k, v in nxt.get("raw").items()}
        k = len(self._steps) + 1
        self._steps.append({"t": k * self.world.control_dt, "reward": float(nxt.get("reward")[i].reshape(-1)[0]),
                            "action": td.get("action")[i].detach().cpu().float().clamp(-1, 1).numpy().reshape(-1),
                            **{f"raw.{n}": v for n, v in raw.items()}})
        done = bool(nxt.get("done")[i].reshape(-1)[0])
        if done or k % self.stride == 0:
            self._frame(raw["goal"], k)
        if not done:
            return None
        info = _row(nxt.get("episode"), i)
        info.update(env=i)
        return self.episode(info)

    def episode(self, info: dict) -> dict:
        steps = {key: np.stack([np.asarray(s[key]) for s in self._steps]) for key in self._steps[0]}
        f = self._frames
        frames = {key: np.stack([np.asarray(getattr(s, key), np.float32) for s in f]) for key in SCENE_FRAME_KEYS}
        frames["soil_pos"] = frames["soil_pos"].astype(np.float16)
        frames["soil_speed"] = frames["soil_speed"].astype(np.float16)
        frames["step"] = np.asarray(self._frame_steps, np.int32)
        links = {n: np.stack([np.asarray(s.links[n], np.float32) for s in f]) for n in f[0].links}
        const = {"soil_radius": np.asarray(f[0].soil_radius, np.float32),
                 "rock_sphere_radius": np.asarray(f[0].rock_sphere_radius, np.float32)}
        return {"meta": dict(self.meta), "info": info, "step": steps, "frame": frames, "links": links,
                "const": const, "stage": self.stage}


def save_episode(episode: dict, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"meta": np.array(json.dumps(episode["meta"])), "info": np.array(json.dumps(episode["info"]))}
    for group in ("step", "frame", "const"):
        arrays.update({f"{group}.{k}": v for k, v in episode[group].items()})
    arrays.update({f"frame.links.{k}": v for k, v in episode["links"].items()})
    arrays.update({f"stage.{k}": v for k, v in episode["stage"].as_arrays().items()})
    np.savez_compressed(path, **arrays)
    return path


def load_episode(path) -> dict:
    """Inverse of ``save_episode``; raises AssetError naming the file when it is not an episode."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        meta, info = json.loads(str(d["meta"])), json.loads(str(d["info"]))
    except (OSError, ValueError, KeyError) as exc:
        raise AssetError(f"{path}: not a recorded episode ({str(exc).splitlines()[0][:100]})") from None
    if meta.get("format") != FORMAT_VERSION:
        raise AssetError(f"{path}: episode format {meta.get('format')!r}, this rockrl reads {FORMAT_VERSION}")
    ep = {"meta": meta, "info": info, "step": {}, "frame": {}, "links": {}, "const": {}}
    for k, v in d.items():
        if k.startswith("frame.links."):
            ep["links"][k[len("frame.links."):]] = v
        elif "." in k:
            group, name = k.split(".", 1)
            if group in ("step", "frame", "const"):
                ep[group][name] = v
    try:
        ep["stage"] = Stage.from_arrays({k[len("stage."):]: v for k, v in d.items() if k.startswith("stage.")})
    except KeyError as exc:
        raise AssetError(f"{path}: recorded episode lacks stage.{exc.args[0]}") from None
    return ep


def scenes(episode: dict):
    """The recorded frames as rockrl.viz.render.Scene objects."""
    fr, c = episode["frame"], episode["const"]
    for j in range(len(fr["step"])):
        yield Scene(soil_pos=fr["soil_pos"][j].astype(np.float32), soil_speed=fr["soil_speed"][j].astype(np.float32),
                    soil_radius=c["soil_radius"], rock_sphere_pos=fr["rock_sphere_pos"][j],
                    rock_sphere_radius=c["rock_sphere_radius"], bucket_xform=fr["bucket_xform"][j],
                    links={n: v[j] for n, v in episode["links"].items()}, pitch_roll=fr["pitch_roll"][j],
                    goal=fr["goal"][j], t=float(fr["t"][j]), q=fr["q"][j])


def episode_fps(episode: dict) -> float:
    """Frames per second that plays the episode at real time."""
    return 1.0 / (float(episode["meta"]["control_dt"]) * int(episode["meta"]["frame_stride"]))


def render_episode(episode: dict, paths, layout: Layout | None = None, fps: float | None = None) -> list[Path]:
    """Render every recorded frame and write each of ``paths`` (.mp4 / .gif). Real time by default."""
    title = " / ".join(str(episode["meta"][k]) for k in ("scenario", "controller") if episode["meta"].get(k))
    frames = [label_frame(render_frame(episode["stage"], s, layout), s, layout, title) for s in scenes(episode)]
    fps = fps or episode_fps(episode)
    return [write_video(frames, p, fps) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]


def load_rows(directory) -> list[dict]:
    """Episode info rows of every ``*.npz`` episode under ``directory`` (sorted by name)."""
    files = sorted(Path(directory).glob("*.npz"))
    return [load_episode(f)["info"] for f in files]


def record_policy_episode(env, policy, env_index: int = 0, frame_stride: int = 2, meta: dict | None = None,
                          max_steps: int | None = None) -> dict:
    """Roll ``policy`` (deterministic, no grad) from a fresh reset until env ``env_index`` is done; returns
    its recorded episode. Other envs of the batch step along (reset when they finish)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    rec = EpisodeRecorder(env, env_index, frame_stride, meta)
    if callable(getattr(policy, "reset", None)):
        policy.reset(np.ones(int(env.batch_size[0]), bool))
    td = env.reset()
    rec.begin(td)
    limit = max_steps or int(rec.base.horizon) + 10
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(limit):
            td = env.step(policy(td))
            ep = rec.step(td)
            if ep is not None:
                return ep
            done = td.get(("next", "done")).reshape(-1)
            td = env.maybe_reset(env.step_mdp(td))
            if bool(done.any()) and callable(getattr(policy, "reset", None)):
                policy.reset(done.cpu().numpy())
    raise RuntimeError(f"record_policy_episode: env {env_index} not done within {limit} steps")


def record_scenario_video(env, policy, run_dir, scenario: str, seed: int, controller: str = "ppo",
                          layout: Layout | None = None) -> dict:
    """``rockrl.evaluate video=true``: one deterministic episode of env 0 from ``env.set_seed(seed)``,
    saved to ``<run_dir>/episodes/<scenario>.npz`` and rendered to ``<run_dir>/videos/<scenario>.mp4``
    and ``.gif``. Returns {"episode": path, "mp4": path, "gif": path, "success": bool} (paths as str)."""
    run_dir = Path(run_dir)
    env.set_seed(int(seed))
    ep = record_policy_episode(env, policy, 0, meta={"controller": controller, "scenario": scenario, "seed": int(seed)})
    npz = save_episode(ep, run_dir / "episodes" / f"{scenario}.npz")
    mp4, gif = render_episode(ep, [run_dir / "videos" / f"{scenario}.mp4", run_dir / "videos" / f"{scenario}.gif"],
                              layout)
    return {"episode": str(npz), "mp4": str(mp4), "gif": str(gif), "success": bool(ep["info"].get("success", 0) > 0.5)}


LEGACY_FLAGS = {"--out": "out", "--formats": "formats", "--colour-by": "colour_by", "--fps": "fps"}
HYDRA_VALUE_FLAGS = {"-c", "--cfg", "-p", "--package", "-cp", "--config-path", "-cn", "--config-name", "-cd",
                     "--config-dir", "--experimental-rerun"}  # Hydra's flags that take the next argument


def _quoted(value: str) -> str:
    """``value`` as a quoted Hydra string (a path may hold ',', '=', spaces or brackets)."""
    return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


def legacy_argv(argv: list[str]) -> list[str]:
    """The argparse spelling of rockrl 0.1 as Hydra overrides: bare episode files become ``episode=...`` (a list when
    several), ``--out DIR`` ``--formats mp4,gif`` ``--colour-by depth`` ``--fps N`` become out=, formats=[...],
    colour_by=, fps=. Overrides (``key=value``, Hydra's own ``-``/``--`` flags) pass unchanged."""
    episodes, out, i = [], [], 0
    while i < len(argv):
        a = argv[i]
        flag, eq, val = a.partition("=")
        if flag in LEGACY_FLAGS:
            if not eq:
                if i + 1 >= len(argv):
                    raise ConfigError(f"{LEGACY_FLAGS[flag]}: {flag} needs a value")
                i, val = i + 1, argv[i + 1]
            key = LEGACY_FLAGS[flag]
            if key == "formats":
                out.append(f"formats=[{','.join(_quoted(f.strip()) for f in val.split(',') if f.strip())}]")
            else:
                out.append(f"{key}={_quoted(val) if key == 'out' else val}")
        elif a in HYDRA_VALUE_FLAGS and i + 1 < len(argv):
            out += [a, argv[i + 1]]
            i += 1
        elif not a.startswith("-") and "=" not in a:
            episodes.append(a)
        else:
            out.append(a)
        i += 1
    if episodes:
        value = _quoted(episodes[0]) if len(episodes) == 1 else "[" + ",".join(map(_quoted, episodes)) + "]"
        out.insert(0, f"episode={value}")
    return out


def run_replay(cfg) -> list[Path]:
    """Render the episodes of the composed conf/replay.yaml ``cfg``; returns the files written."""
    from omegaconf import ListConfig

    episodes = cfg.episode
    require(episodes is not None, "episode", "give an episode file: episode=PATH.npz (or a list, 'episode=[a,b]')")
    episodes = [str(e) for e in episodes] if isinstance(episodes, (list, ListConfig)) else [str(episodes)]
    require(len(episodes) >= 1, "episode", "must list at least one episode file", [])
    formats = cfg.formats
    formats = [str(f) for f in formats] if isinstance(formats, (list, ListConfig)) else str(formats).split(",")
    formats = [f.strip().lower() for f in formats if f.strip()]
    bad = [f for f in formats if f not in ("mp4", "gif")]
    require(formats and not bad, "formats", "must list mp4 and/or gif", formats)
    require(cfg.colour_by in ("speed", "depth"), "colour_by", "must be speed or depth", cfg.colour_by)
    fps = cfg.fps
    if fps is not None:
        try:
            fps = float(fps)
        except (TypeError, ValueError):
            raise ConfigError(f"fps: must be a number, got {fps!r}") from None
        require(fps > 0, "fps", "must be > 0 (or null = real time)", fps)
    written_all = []
    for name in episodes:
        ep = load_episode(name)
        out = Path(str(cfg.out)) if cfg.out is not None else Path(name).parent
        written = render_episode(ep, [out / f"{Path(name).stem}.{f}" for f in formats],
                                 Layout(colour_by=str(cfg.colour_by)), fps)
        ok = "success" if ep["info"].get("success", 0.0) > 0.5 else "no success"
        print(f"{name}: {len(ep['frame']['step'])} frames ({ok}) -> {', '.join(map(str, written))}")
        written_all += [Path(w) for w in written]
    return written_all


def _hydra_entry():
    from rockrl.config import tool_app

    return tool_app("replay", lambda cfg, hc: run_replay(cfg))


def main(argv: list[str] | None = None) -> int:
    """``python -m rockrl.replay episode=PATH.npz [overrides]`` (a Hydra app of conf/replay.yaml; ``python -m
    rockrl.replay PATH.npz ... [--out DIR]`` is read as that, :func:`legacy_argv`); returns the exit status (2 and one
    line ``error: ...`` for a bad key, value or file)."""
    from rockrl.config import cli_status
    from rockrl.util.console import say

    try:
        args = legacy_argv(list(sys.argv[1:] if argv is None else argv))
    except ConfigError as exc:
        say(f"error: {exc}")
        return 2
    return cli_status(_hydra_entry(), args)


if __name__ == "__main__":
    sys.exit(main())
