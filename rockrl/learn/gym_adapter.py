"""Gymnasium / Stable-Baselines3 views of the batched :class:`rockrl.task.env.RockCaptureEnv` (the paper's own stack).

- :class:`RockCaptureVecEnv`: an SB3 ``VecEnv`` over the N rows of one batched env (SB3's ``n_envs`` = N).
  SB3's auto-reset semantics: ``step`` returns, for an env whose episode ended, the first observation of
  its next episode; the last one is in ``infos[i]["terminal_observation"]``, ``infos[i]["TimeLimit.truncated"]``
  says the episode was cut rather than terminated (so PPO bootstraps its value: RockCaptureEnv only
  truncates), ``infos[i]["episode_info"]`` holds the env's per-episode info (success, return, length,
  energy, ...: rockrl.task.env.EPISODE_KEYS), ``infos[i]["episode"]`` = {r, l, t} (SB3's Monitor format, for its
  ep_rew_mean / ep_len_mean logs) and ``infos[i]["is_success"]`` (its rollout/success_rate). Rewards are float32; ``reward_scale`` multiplies what SB3 sees
  (the episode infos stay unscaled). The underlying env steps exactly as TorchRL's rollout
  (``step`` -> ``step_mdp`` -> ``maybe_reset``), so the same seed and actions give the same numbers.
- :class:`RockCaptureGymEnv`: a single-env ``gymnasium.Env`` (a RockCaptureEnv with batch size 1), no
  auto-reset (gymnasium's contract), ``reset(seed=...)`` seeds the env's episode randomisation.

Spaces come from the TorchRL specs (one row): observation Box(-1, 1, (17,), float32), action
Box(-1, 1, (3,), float32).
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv

from rockrl.util.errors import require


def box_from_spec(spec) -> gym.spaces.Box:
    """The Box of one env row of a batched TorchRL ``Bounded`` spec (shape [N, k] -> (k,)), float32."""
    low = spec.space.low.reshape(spec.shape)[0].detach().cpu().numpy().astype(np.float32)
    high = spec.space.high.reshape(spec.shape)[0].detach().cpu().numpy().astype(np.float32)
    return gym.spaces.Box(low=low, high=high, dtype=np.float32)


def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def episode_info_rows(episode_td, rows) -> list[dict[str, float]]:
    """Per-episode info dicts ({key: float}) of the given env rows of an ``("next", "episode")`` tensordict."""
    cols = {k: _numpy(episode_td.get(k).float().reshape(-1)) for k in episode_td.keys()}
    return [{k: float(v[i]) for k, v in cols.items()} for i in rows]


class RockCaptureVecEnv(VecEnv):
    """SB3 ``VecEnv`` over a batched RockCaptureEnv (one object, N rows). Build with ``RockCaptureVecEnv(env)``
    or :meth:`from_cfg`."""

    def __init__(self, env, reward_scale: float = 1.0):
        require(float(reward_scale) > 0, "ppo.reward_scale", "must be > 0", reward_scale)
        self.env = env
        self.reward_scale = float(reward_scale)
        self._td = None
        self._actions = None
        self._t0 = time.perf_counter()  # SB3 Monitor's "t": wall seconds since the wrapper was made
        super().__init__(int(env.batch_size[0]), box_from_spec(env.observation_spec["observation"]),
                         box_from_spec(env.action_spec))

    @classmethod
    def from_cfg(cls, cfg, num_envs: int | None = None, device: str | None = None) -> "RockCaptureVecEnv":
        """Build the env from a composed config (cfg.env_factory, rockrl.task.env:make_env by default)."""
        from rockrl.config import load_callable

        make = load_callable(cfg.env_factory, "env_factory")
        env = make(cfg) if num_envs is None and device is None else make(cfg, num_envs=num_envs, device=device)
        return cls(env, reward_scale=float(cfg.ppo.reward_scale))

    # --- the VecEnv contract ---------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        if self._seeds[0] is not None:  # VecEnv.seed(s): the batched env has one generator, seeded with s
            self.env.set_seed(int(self._seeds[0]))
        self._reset_seeds()
        self._reset_options()
        with torch.no_grad():
            self._td = self.env.reset()
        return _numpy(self._td.get("observation")).astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        require(self._td is not None, "gym_adapter", "call reset() before step()")
        n, env = self.num_envs, self.env
        action = torch.as_tensor(np.asarray(self._actions), dtype=torch.float32, device=env.device).reshape(n, -1)
        with torch.no_grad():
            td = env.step(self._td.set("action", action))
            nxt = td.get("next")
            terminal_obs = _numpy(nxt.get("observation")).astype(np.float32)
            reward = (_numpy(nxt.get("reward").reshape(n)) * self.reward_scale).astype(np.float32)
            done = _numpy(nxt.get("done").reshape(n)).astype(bool)
            truncated = _numpy(nxt.get("truncated").reshape(n)).astype(bool)
            terminated = _numpy(nxt.get("terminated").reshape(n)).astype(bool)
            infos: list[dict[str, Any]] = [{} for _ in range(n)]
            if done.any():
                rows = np.flatnonzero(done).tolist()
                now = time.perf_counter() - self._t0
                for i, ep in zip(rows, episode_info_rows(nxt.get("episode"), rows)):
                    infos[i] = {"terminal_observation": terminal_obs[i],
                                "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                                "episode_info": ep, "is_success": ep.get("success", 0.0) > 0.5,
                                "episode": {"r": ep["return"], "l": int(ep["length"]), "t": round(now, 6)}}
            self._td = env.maybe_reset(env.step_mdp(td))  # auto-reset of the finished rows (masked)
            obs = _numpy(self._td.get("observation")).astype(np.float32)
        return obs, reward, done, infos

    def close(self) -> None:
        self.env.close()

    def _rows(self, indices) -> list[int]:
        return list(self._get_indices(indices))

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of the one batched env, once per requested row (``render_mode`` is None)."""
        value = None if attr_name == "render_mode" else getattr(self.env, attr_name)
        return [value for _ in self._rows(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        require(len(self._rows(indices)) == self.num_envs, "gym_adapter",
                "the rows share one batched env: set_attr applies to all of them (indices=None)", indices)
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Calls the batched env's method ONCE (it acts on every row) and repeats the result per requested row."""
        result = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._rows(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._rows(indices)]

    def get_images(self):
        return [None for _ in range(self.num_envs)]


class RockCaptureGymEnv(gym.Env):
    """Single-env ``gymnasium.Env`` view of RockCaptureEnv (batch size 1): ``RockCaptureGymEnv(cfg)`` or
    ``RockCaptureGymEnv(env=batched_env_of_one)``. ``info`` is {} except on the last step of an episode,
    where it holds ``episode_info`` (rockrl.task.env.EPISODE_KEYS)."""

    metadata = {"render_modes": []}
    render_mode = None

    def __init__(self, cfg=None, env=None, device: str | None = None):
        require((cfg is None) != (env is None), "gym_adapter", "pass exactly one of cfg and env")
        if env is None:
            from rockrl.config import load_callable

            env = load_callable(cfg.env_factory, "env_factory")(cfg, num_envs=1, device=device)
        require(int(env.batch_size[0]) == 1, "sim.num_envs", "RockCaptureGymEnv needs a batched env of 1 row",
                int(env.batch_size[0]))
        self.env = env
        self.observation_space = box_from_spec(env.observation_spec["observation"])
        self.action_space = box_from_spec(env.action_spec)
        self._td = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed))
        with torch.no_grad():
            self._td = self.env.reset()
        return _numpy(self._td.get("observation")[0]).astype(np.float32), {}

    def step(self, action):
        require(self._td is not None, "gym_adapter", "call reset() before step()")
        a = torch.as_tensor(np.asarray(action), dtype=torch.float32, device=self.env.device).reshape(1, -1)
        with torch.no_grad():
            td = self.env.step(self._td.set("action", a))
            nxt = td.get("next")
        obs = _numpy(nxt.get("observation")[0]).astype(np.float32)
        reward = float(nxt.get("reward").reshape(-1)[0])
        terminated = bool(nxt.get("terminated").reshape(-1)[0])
        truncated = bool(nxt.get("truncated").reshape(-1)[0])
        info = {"episode_info": episode_info_rows(nxt.get("episode"), [0])[0]} if terminated or truncated else {}
        self._td = self.env.step_mdp(td)
        return obs, reward, terminated, truncated, info

    def close(self):
        self.env.close()
