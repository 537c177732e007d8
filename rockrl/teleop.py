"""Human operator mode: drive boom, arm and bucket with the keyboard, as the paper's game-like interface.

    python -m rockrl.teleop [overrides]              # e.g. sim=ci episodes=3 seed=1 hydra.run.dir=outputs/eval1

Hold-to-move keys (bang-bang, as the paper's keyboard operators): a held key commands the cylinder's full
speed command (action +-1 = +-task.action_scale m/s), releasing it stops the cylinder; opposite keys
cancel. Upper row extends, lower row retracts:

| joint  | +1 (extend)          | -1 (retract)        |
|--------|----------------------|---------------------|
| boom   | W or Up   (raise)    | S or Down (lower)   |
| arm    | E         (arm in)   | D         (arm out) |
| bucket | R         (curl)     | F         (dump)    |

Esc or closing the window quits (an unfinished episode is discarded). The window shows the side and top
views of ``rockrl.viz.render`` (goal square in green, rock in red) at the control rate (60 Hz: real time when
the simulator keeps up; the status line shows the achieved rate).

The scenario defaults to ``+scenario=human`` (training conditions), one env. Each finished episode is
written to ``<run dir>/episodes/human/episode_NNN.npz`` (``rockrl.replay`` format: per-step raw
trajectories and the env's episode info, the same rows as agent evaluation); numbering continues after
the files already there, so several operators (one teleop run each) can share one run dir. At the end the
human row of the scenario table is printed; ``python -m rockrl.evaluate +scenario=human`` with the same
``hydra.run.dir`` prints it too. ``episodes`` defaults to 10 (the paper's evaluation trials per participant).

Headless (tests, CI): ``SDL_VIDEODRIVER=dummy`` and a ``KeyScript`` that posts the key events.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, open_dict

from rockrl.config import CONF_DIR, resolve_runtime, run_cli, user_errors_exit, validate
from rockrl.util.console import quiet_libraries, say
from rockrl.util.errors import ConfigError, require
from rockrl.viz.render import Layout, render_frame
from rockrl.replay import HUMAN_EPISODE_DIR, EpisodeRecorder, load_rows, save_episode

DEFAULT_EPISODES = 10
STATUS_HEIGHT = 24  # px, status line under the views
# key name (pygame.key.key_code) -> (joint index, action sign)
KEY_BINDINGS = {"w": (0, 1.0), "up": (0, 1.0), "s": (0, -1.0), "down": (0, -1.0),
                "e": (1, 1.0), "d": (1, -1.0), "r": (2, 1.0), "f": (2, -1.0)}


def action_from_keys(held: set[str]) -> np.ndarray:
    """Held key names -> env action (3,) in {-1, 0, 1}: each held key adds its sign, clipped."""
    a = np.zeros(3, np.float32)
    for name in held:
        if name in KEY_BINDINGS:
            j, sign = KEY_BINDINGS[name]
            a[j] += sign
    return np.clip(a, -1.0, 1.0)


class KeyScript:
    """Scripted key presses for headless runs: ``[(steps, {"w", "e"}), (steps, set()), ...]``.

    Before each control step it posts pygame KEYDOWN/KEYUP events for the keys that change (so the
    live event path is the one under test); after the last entry it releases everything and keeps
    posting nothing, or posts QUIT when ``quit_at_end``.
    """

    def __init__(self, segments, quit_at_end: bool = False):
        self.plan = [frozenset(keys) for n, keys in segments for _ in range(int(n))]
        self.quit_at_end = quit_at_end
        self.k = 0
        self.down: frozenset = frozenset()

    def post(self, pygame):
        want = self.plan[self.k] if self.k < len(self.plan) else frozenset()
        for name in sorted(self.down - want):
            pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.key.key_code(name)))
        for name in sorted(want - self.down):
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.key.key_code(name)))
        if self.k >= len(self.plan) and self.quit_at_end:
            pygame.event.post(pygame.event.Event(pygame.QUIT))
        self.down = want
        self.k += 1


def _next_index(folder: Path) -> int:
    nums = [int(p.stem.split("_")[-1]) for p in folder.glob("episode_*.npz") if p.stem.split("_")[-1].isdigit()]
    return max(nums) + 1 if nums else 0


def run_teleop(cfg: DictConfig, run_dir, episodes: int | None = None, key_script: KeyScript | None = None,
               realtime: bool = True, layout: Layout | None = None, env=None) -> list[Path]:
    """Run ``episodes`` human episodes in a pygame window; returns the saved episode files.

    ``env``: a prebuilt single-env RockCaptureEnv (tests); else ``cfg.env_factory``'s, with num_envs=1.
    ``realtime``: pace control steps to 1/control_hz (a human needs it; scripted runs may skip it).
    """
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ModuleNotFoundError:
        raise ConfigError("teleop: needs pygame, which the teleop extra installs: pip install -e \".[teleop]\"") from None

    from rockrl.config import load_callable

    if env is None:
        with open_dict(cfg):
            cfg.sim.num_envs = 1
        cfg = resolve_runtime(cfg)
        env = load_callable(cfg.env_factory, "env_factory")(cfg)
    require(int(env.batch_size[0]) == 1, "sim.num_envs", "teleop drives one env", int(env.batch_size[0]))
    if cfg.get("seed") is not None:
        env.set_seed(int(cfg.seed))
    n_episodes = int(episodes if episodes is not None else (cfg.episodes or DEFAULT_EPISODES))
    require(n_episodes >= 1, "episodes", "must be >= 1", n_episodes)
    out_dir = Path(run_dir) / HUMAN_EPISODE_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    layout = layout or Layout()
    control_hz = 1.0 / float(env.world.control_dt)
    meta = {"controller": "human", "scenario": str(cfg.scenario.name), "seed": int(cfg.get("seed") or 0)}
    rec = EpisodeRecorder(env, 0, frame_stride=2, meta=meta)

    pygame.display.init()  # display and font only: no audio device is needed (or present on CI)
    pygame.font.init()
    screen = pygame.display.set_mode((layout.width, layout.height + STATUS_HEIGHT))
    pygame.display.set_caption("rockrl teleop: W/S boom, E/D arm, R/F bucket, Esc quits")
    try:
        font = pygame.font.Font(None, 22)
    except Exception:  # noqa: BLE001  (a pygame build without SDL_ttf: run without the status line)
        font = None
    clock = pygame.time.Clock()
    saved: list[Path] = []
    held: set[str] = set()
    quit_requested = False
    try:
        for ep_k in range(n_episodes):
            td = env.reset()
            rec.begin(td)
            steps, t0 = 0, time.perf_counter()
            while True:
                if key_script is not None:
                    key_script.post(pygame)
                for event in pygame.event.get():
                    if event.type == pygame.QUIT or (event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE):
                        quit_requested = True
                    elif event.type == pygame.KEYDOWN:
                        held.add(pygame.key.name(event.key))
                    elif event.type == pygame.KEYUP:
                        held.discard(pygame.key.name(event.key))
                    elif event.type == getattr(pygame, "WINDOWFOCUSLOST", None):
                        held.clear()  # the key-ups go to another window: stop rather than run on
                if quit_requested:
                    break
                action = action_from_keys(held)
                td.set("action", torch.as_tensor(action, device=env.device).reshape(1, 3))
                td = env.step(td)
                episode = rec.step(td)
                steps += 1
                scene = rec.frame_at(steps)
                if scene is not None:  # every frame_stride steps (30 frames/s at 60 Hz control)
                    frame = render_frame(rec.stage, scene, layout)
                    screen.blit(pygame.surfarray.make_surface(np.ascontiguousarray(frame.transpose(1, 0, 2))), (0, 0))
                    if font is not None:
                        raw = td.get(("next", "raw"))
                        err = (raw["rock_pos"][0] - raw["goal"][0]).abs().max().item()
                        rate = steps / max(time.perf_counter() - t0, 1e-6)
                        text = (f"episode {ep_k + 1}/{n_episodes}  t={steps / control_hz:5.2f} s  "
                                f"rock-goal {err:4.2f} m  action {action.astype(int).tolist()}  "
                                f"{rate:4.0f}/{control_hz:.0f} Hz")
                        pygame.draw.rect(screen, (20, 20, 20), (0, layout.height, layout.width, STATUS_HEIGHT))
                        screen.blit(font.render(text, True, (240, 240, 240)), (6, layout.height + 4))
                    pygame.display.flip()
                if realtime:
                    clock.tick(control_hz)
                if episode is not None:
                    path = save_episode(episode, out_dir / f"episode_{_next_index(out_dir):03d}.npz")
                    saved.append(path)
                    say(f"{path}: success={episode['info']['success'] > 0.5} "
                        f"return={episode['info']['return']:.2f} length={int(episode['info']['length'])}", file=sys.stdout)
                    break
                td = env.step_mdp(td)
            if quit_requested:
                break
    finally:
        pygame.quit()
    return saved


def human_table(run_dir, scenario: str = "human") -> str:
    """The scenario table's human row from every episode recorded under ``run_dir``."""
    from rockrl.evaluate import format_table, summarise

    rows = load_rows(Path(run_dir) / HUMAN_EPISODE_DIR)
    require(len(rows) > 0, "episodes", f"no recorded human episodes under {Path(run_dir) / HUMAN_EPISODE_DIR}")
    return format_table({scenario: {"human": summarise(rows)}})


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    quiet_libraries()
    with user_errors_exit():
        validate(cfg)
        run_dir = Path(HydraConfig.get().runtime.output_dir)
        saved = run_teleop(cfg, run_dir)
        if saved or list((run_dir / HUMAN_EPISODE_DIR).glob("*.npz")):
            say(human_table(run_dir, str(cfg.scenario.name)), file=sys.stdout)


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if not any(a.lstrip("+~").startswith("scenario=") for a in args):
        args = ["+scenario=human"] + args  # the paper's human scenario: training conditions
    run_cli(_hydra_main, args)


if __name__ == "__main__":
    main()
