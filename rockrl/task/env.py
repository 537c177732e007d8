"""RockCaptureEnv: the paper's goal-conditioned POMDP as a batched TorchRL ``EnvBase``.

| key                              | shape | meaning                                                         |
|----------------------------------|-------|-----------------------------------------------------------------|
| ``observation``                  | 17    | the paper's o_t, each entry mapped to [-1, 1] (table below)     |
| ``action``                       | 3     | boom, arm, bucket cylinder speed in [-1, 1] x (0.3, 0.3, 0.2) m/s|
| ``reward``                       | 1     | paper reward r_guidance + r_goal (rockrl.task.reward)                |
| ``terminated``/``truncated``     | 1     | never terminates; truncates on |y_rock|>1, x_rock<-13, t=H, fault|
| ``("raw", k)``                   |       | the same quantities unnormalised (SI, kN), for logs and plots   |
| ``("reward_terms", k)``          | 1     | each reward term (distance_x, distance_z, energy, ...)          |
| ``("episode", k)``               | 1     | per-episode info, valid where ``done`` (success, return, ...)   |

Observation layout and normalisation (x_norm = 2 (x - lo) / (hi - lo) - 1, clipped to [-1, 1]):

| idx   | quantity                      | unit | lo .. hi                                   |
|-------|-------------------------------|------|--------------------------------------------|
| 0-2   | cylinder positions q          | m    | machine stroke_min .. stroke_max           |
| 3-5   | cylinder speeds (executed)    | m/s  | -speed limit .. +speed limit               |
| 6-8   | cylinder forces               | kN   | -pull limit .. +push limit (relief)        |
| 9-10  | bucket centre (x, z)          | m    | x -14 .. -2, z -2.5 .. 4.5 (workspace box) |
| 11-12 | rock CoM (x, z)               | m    | same box                                   |
| 13-14 | goal (x, z)                   | m    | same box                                   |
| 15-16 | cabin pitch, roll             | rad  | -0.25 .. 0.25                              |

All positions are in the (tilted) base frame: origin at the swing pin, x to the rear, z up. With
``realism=sim2real`` the commands reach the cylinders after a dead time and a lag, and the observation is noisy
with a noisy, intermittent rock estimate (rockrl.task.realism); the ``raw`` keys stay exact. With
``realism.hydraulics.enabled`` the valves' demand is then limited by the pump's flow and the engine's power
(rockrl.task.realism.PumpLimit). With ``randomization.contact.enabled`` each reset draws the env's soil and rock
contact multipliers (rockrl.task.randomization.sample_contact_scales; the world applies them in its kernels).
Success (``("episode","success")``) is C_goal at the episode's last step (the paper's "goal condition
satisfied" read at the end of the episode); ``ever_success`` is C_goal at any step.

Safety and effort in ``("episode", k)`` (rockrl.task.safety): ``energy`` (kJ, sum of abs(F v) dt over the cylinders),
``max_force_ratio`` (largest cylinder force / its relief capacity), ``max_bucket_speed_near_cabin`` (m/s, peak
bucket-centre speed while within task.cabin_radius of the swing pin; 0 if it never came that close),
``rock_thrown`` (the rock faster than task.rock_thrown_speed both absolutely and relative to the bucket's motion:
rockrl.task.safety.rock_thrown_speed; ``max_rock_speed`` is the absolute speed's peak).

Simulator faults in ``("episode", k)``: ``sim_fault`` (1 where the episode ended on a fatal fault, World.FATAL_FLAGS:
its last step's reward is zeroed), ``fault_flags`` (the health bits of every kind seen in the episode, OR-ed on the
device: rockrl.sim.world.FAULT_KINDS, decoded by fault_kind_counts; an integer below 2^15, exact in float32) and
``grains_put_back`` (soil grains that crossed a wall or the bottom and were put back in the box).

Beyond the paper (off by default): ``task.failure_penalty`` (reward term ``failure``, rockrl.task.reward),
``task.goal_centre_reward`` (reward term ``centre``, a peak at the goal inside C_goal's box), ``task.energy: power`` (the energy term with a in m/s), ``task.shaping`` (reward term ``shaping``, potential-based),
``set_goal_tolerance(delta_prox)``, which a training loop calls with rockrl.task.reward.CurriculumSchedule, and
``stagger_first_episodes()`` (training: desynchronised first episodes).

The reward term by term, per episode (in ``("episode", k)``): ``term_<name>`` is the episode's sum of each reward
term (distance_x, distance_z, energy, action_rate, tilt, goal, failure, shaping, centre: they add up to ``return``), plus
``term_energy_literal`` / ``term_energy_power``, the energy term's two readings (rockrl.task.reward) whichever one the
reward uses. ``return_paper`` is the paper's five terms plus goal with the energy read as power (no failure, no
shaping, no centre term), ``return_paper_literal`` the same with the literal reading (= ``return`` under task=paper).
``staggered`` = 1 for a first episode cut short by ``stagger_first_episodes`` (not a task outcome).
``rock_goal_dx`` / ``rock_goal_dz`` (m): the rock CoM's offset from the goal at the episode's last step (base frame; x
to the rear, z up), which C_proximity judges against delta_prox.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from rockrl.util.errors import require
from rockrl.task.randomization import (RandomizationParams, initial_q_from_table, sample_contact_scales, sample_goal,
                                  sample_rock)
from rockrl.task.realism import Actuation, PumpLimit, RealismParams, RockEstimate, observation_noise
from rockrl.task.reward import (PAPER_TERM_NAMES, TERM_NAMES, RewardParams, ShapingParams, centre_term, energy_readings, failure_term,
                           paper_reward)
from rockrl.task.safety import bucket_speed_near_cabin, cylinder_power_kW, relief_force_ratio, rock_thrown_speed
from rockrl.util.tensors import assign_rows_

WORKSPACE_X = (-14.0, -2.0)  # m, base frame
WORKSPACE_Z = (-2.5, 4.5)  # m
TILT_RANGE = 0.25  # rad
# per-episode sums of the reward terms (term_<name>), both readings of the energy term, and the paper's return
EPISODE_TERM_SUMS = TERM_NAMES + ("energy_literal", "energy_power")
EPISODE_KEYS = ("success", "ever_success", "return", "length", "time_to_goal", "max_tilt", "rock_thrown",
                "max_rock_speed", "energy", "sim_fault", "max_force_ratio", "max_bucket_speed_near_cabin",
                *(f"term_{k}" for k in EPISODE_TERM_SUMS), "return_paper", "return_paper_literal", "staggered",
                "fault_flags", "grains_put_back", "rock_goal_dx", "rock_goal_dz")
RAW_KEYS = {"q": 3, "q_speed": 3, "q_speed_cmd": 3, "cylinder_force": 3, "bucket_pos": 2, "rock_pos": 2,
            "rock_y": 1, "goal": 2, "pitch": 1, "roll": 1, "rock_speed": 1, "rock_thrown_speed": 1}


def split_columns(packed: torch.Tensor, widths: dict) -> dict:
    """{key: packed[:, a:a + width]} for the keys of ``widths`` in order, side by side along the last dim: views of
    ``packed``, no copies."""
    return dict(zip(widths, torch.split(packed, list(widths.values()), dim=-1)))


class RockCaptureEnv(EnvBase):
    """Batched rock capturing: ``batch_size=[N]`` envs stepped together by one :class:`rockrl.sim.World`."""

    def __init__(self, cfg=None, world=None, num_envs: int | None = None, device: str | None = None):
        """``cfg``: a composed config (None = the shipped one, rockrl.config.default_config)."""
        from rockrl.config import default_config
        from rockrl.sim.world import World

        cfg = default_config() if cfg is None else cfg

        if world is None:
            world = World(cfg, device=device, num_envs=num_envs)
        self.world = world
        torch_device = torch.device("cuda", torch.device(world.device).index or 0) if world.device.startswith("cuda") else torch.device("cpu")
        super().__init__(device=torch_device, batch_size=torch.Size([world.num_envs]))
        N = world.num_envs
        self.num_envs = N
        task = cfg.task
        self.reward_params = RewardParams.from_cfg(task)
        self.horizon = int(task.horizon)
        require(self.horizon >= 1, "task.horizon", "must be >= 1", self.horizon)
        self.x_truncate = float(task.x_truncate)
        self.y_truncate = float(task.y_truncate)
        self.rock_thrown_speed = float(task.rock_thrown_speed)
        self.cabin_radius = float(task.cabin_radius)
        require(self.cabin_radius > 0, "task.cabin_radius", "must be > 0 m", self.cabin_radius)
        scale = list(task.action_scale)
        require(len(scale) == 3 and all(float(s) > 0 for s in scale), "task.action_scale",
                "must be three positive speeds (m/s)", scale)
        self.shaping = ShapingParams.from_cfg(task, cfg.ppo)  # None = off (the paper)
        self.rand = RandomizationParams.from_cfg(cfg.randomization)
        world.drop_height = self.rand.drop_height

        dev = self.device
        m = world.machine
        self.action_scale = torch.tensor([float(s) for s in scale], device=dev)
        observation = str(task.observation)
        require(observation in OBSERVATIONS, "task.observation", f"must be one of {', '.join(OBSERVATIONS)}",
                observation)
        self.relative_obs = observation == "relative"
        lo, hi = observation_bounds(m)
        self.obs_lo = torch.tensor(lo, dtype=torch.float32, device=dev)
        self.obs_hi = torch.tensor(hi, dtype=torch.float32, device=dev)
        self.push_limit_kN = torch.tensor(m.force_limits_kN, dtype=torch.float32, device=dev)
        self.pull_limit_kN = torch.tensor(m.pull_force_limits_kN, dtype=torch.float32, device=dev)
        edges, rows = m.initial_q_table()
        self.table_edges = torch.tensor(np.asarray(edges), dtype=torch.float32, device=dev)
        self.table_q = torch.tensor(np.asarray(rows), dtype=torch.float32, device=dev)

        self.views = world.torch_views()
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(int(cfg.seed))
        self.bed_bank_size = world.bed_bank.size

        # per-env episode bookkeeping (torch, on device)
        z = lambda *s, dt=torch.float32: torch.zeros(N, *s, device=dev, dtype=dt)  # noqa: E731
        self.goal = z(2)
        self.prev_action = z(3)
        self.step_count = z(dt=torch.int64)
        self.ep_return = z()
        self.ep_ever = z(dt=torch.bool)
        self.ep_time_to_goal = torch.full((N,), float("nan"), device=dev)
        self.ep_max_tilt = z()
        self.ep_max_rock_speed = z()
        self.ep_max_thrown_speed = z()  # m/s, rockrl.task.safety.rock_thrown_speed's peak
        self.ep_energy = z()
        self.ep_max_force_ratio = z()
        self.ep_max_bucket_speed_near_cabin = z()
        self.ep_terms = z(len(EPISODE_TERM_SUMS))  # per-episode sums, columns in EPISODE_TERM_SUMS order
        self.potential = z()  # Phi(s_t) of the shaping term (task.shaping)
        # step at which the episode is cut: the horizon, or a shorter one for staggered first episodes
        self.step_limit = torch.full((N,), self.horizon, device=dev, dtype=torch.int64)
        self._stagger_gen = None  # set by stagger_first_episodes: applied at the next reset
        self.prev_bucket_pos = z(3)  # bucket centre at the previous control step (base frame, m)
        # sim-to-real features (config group realism; paper = exact, the default)
        self.realism = RealismParams.from_cfg(cfg.realism)
        self.actuation = Actuation(self.realism, N, world.control_dt, self.gen, dev)
        self.rock_estimate = RockEstimate(self.realism, N, self.gen, dev)
        h = self.realism.hydraulics
        self.pump = None if h is None else PumpLimit.for_machine(h, m, cfg.machine.relief_pressure, dev)
        self._make_specs()

    # ------------------------------------------------------------------------------------------
    def _make_specs(self):
        N, dev = self.num_envs, self.device
        shape = (N,)
        unb = lambda k=1: Unbounded(shape=(N, k), device=dev)  # noqa: E731
        self.observation_spec = Composite(
            observation=Bounded(-1.0, 1.0, shape=(N, observation_size(self.relative_obs)), device=dev),
            raw=Composite({k: unb(n) for k, n in RAW_KEYS.items()}, shape=shape, device=dev),
            reward_terms=Composite({k: unb() for k in TERM_NAMES}, shape=shape, device=dev),
            episode=Composite({k: unb() for k in EPISODE_KEYS}, shape=shape, device=dev),
            shape=shape, device=dev)
        self.action_spec = Bounded(-1.0, 1.0, shape=(N, 3), device=dev)
        self.reward_spec = Unbounded(shape=(N, 1), device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(N, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(N, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(N, 1), dtype=torch.bool, device=dev),
            shape=shape, device=dev)

    def _set_seed(self, seed: int | None):
        seed = 0 if seed is None else int(seed)
        self.gen.manual_seed(seed)
        return seed + 1

    # ------------------------------------------------------------------------------------------
    def raw_state(self) -> dict:
        """Unnormalised observation quantities (SI units, forces kN), shape [N, k]: RAW_KEYS, views of one copy."""
        return split_columns(self._raw_packed(), RAW_KEYS)

    def _raw_packed(self) -> torch.Tensor:
        """The RAW_KEYS quantities side by side, (N, sum of their widths): one copy of the world's views (which the
        next step overwrites) instead of one per key, the host's launches being a cost of every step."""
        v = self.views
        rock = v["rock_pos_base"]
        return torch.cat([
            v["q"], v["q_speed"], v["q_speed_cmd"], v["cylinder_force_kN"],
            v["bucket_centre_base"][:, 0::2],  # x, z
            rock[:, 0::2], rock[:, 1:2],  # rock x, z; y
            self.goal,
            v["pitch_roll"],  # pitch, roll
            v["rock_vel"].norm(dim=-1, keepdim=True),
            rock_thrown_speed(v["rock_pos"], v["rock_vel"], v["bucket_xform"][:, :3], v["bucket_lin_vel"],
                              v["bucket_ang_vel"])[:, None],
        ], dim=-1)

    def policy_observation(self, raw: dict, reset_mask: torch.Tensor | None = None) -> torch.Tensor:
        """The normalised observation the policy sees: exact (realism off) or with the rock estimate and
        sensor noise of the realism group. ``reset_mask`` re-initialises the estimate of those envs."""
        if not self.realism.active:
            return self.normalise(raw)
        if reset_mask is not None:
            self.rock_estimate.reset(reset_mask, raw["rock_pos"])
            seen = dict(raw, rock_pos=self.rock_estimate.estimate)
        else:
            seen = dict(raw, rock_pos=self.rock_estimate(raw["rock_pos"]))
        return observation_noise(self.normalise(seen), self.realism.noise_std, self.gen)

    def normalise(self, raw: dict) -> torch.Tensor:
        x = torch.cat([raw["q"], raw["q_speed"], raw["cylinder_force"], raw["bucket_pos"], raw["rock_pos"],
                       raw["goal"], raw["pitch"], raw["roll"]], dim=-1)
        return normalise_observation(x, self.obs_lo, self.obs_hi, self.relative_obs)

    def _episode_td(self, success=None, fault=None, rock_goal=None) -> TensorDict:
        N, dev = self.num_envs, self.device
        zeros = torch.zeros(N, device=dev)
        rock_goal = rock_goal if rock_goal is not None else torch.zeros(N, 2, device=dev)
        terms = self.ep_terms
        paper = sum(terms[:, EPISODE_TERM_SUMS.index(k)] for k in PAPER_TERM_NAMES if k != "energy")
        columns = {  # (N,) each; one stacked copy below (the counters reset later), views of it in the record
            **{f"term_{k}": terms[:, i] for i, k in enumerate(EPISODE_TERM_SUMS)},
            "return_paper": paper + terms[:, EPISODE_TERM_SUMS.index("energy_power")],
            "return_paper_literal": paper + terms[:, EPISODE_TERM_SUMS.index("energy_literal")],
            "staggered": self.step_limit != self.horizon,
            "success": success if success is not None else zeros,
            "ever_success": self.ep_ever,
            "return": self.ep_return,
            "length": self.step_count,
            "time_to_goal": self.ep_time_to_goal,
            "max_tilt": self.ep_max_tilt,
            "rock_thrown": self.ep_max_thrown_speed > self.rock_thrown_speed,
            "max_rock_speed": self.ep_max_rock_speed,
            "energy": self.ep_energy,
            "sim_fault": fault if fault is not None else zeros,
            "max_force_ratio": self.ep_max_force_ratio,
            "max_bucket_speed_near_cabin": self.ep_max_bucket_speed_near_cabin,
            "fault_flags": self.views["episode_flags"],
            "grains_put_back": self.views["grains_put_back"],
            "rock_goal_dx": rock_goal[:, 0],
            "rock_goal_dz": rock_goal[:, 1],
        }
        packed = torch.stack([c.reshape(N).to(torch.float32) for c in columns.values()], dim=-1)
        return TensorDict(split_columns(packed, dict.fromkeys(columns, 1)), batch_size=[N], device=dev)

    def set_goal_tolerance(self, delta_prox: float) -> None:
        """Set C_proximity's delta_prox (m) for the following steps (a curriculum); task.delta_prox is the paper's."""
        require(float(delta_prox) > 0, "task.delta_prox", "goal tolerance must be > 0 m", delta_prox)
        self.reward_params = dataclasses.replace(self.reward_params, delta_prox=float(delta_prox))

    @property
    def goal_tolerance(self) -> float:
        """The delta_prox (m) C_goal uses now."""
        return self.reward_params.delta_prox

    def stagger_first_episodes(self, generator: torch.Generator | None = None) -> None:
        """Desynchronise the envs (training only; ppo.stagger_episodes): at the next reset each env's episode is
        cut at a step drawn uniformly from [1, horizon] (its own generator: the paper's randomisation stream and its
        draws stay as they are); every episode after it is full length. Without it all N envs reset on the same
        step, so each rollout holds one phase of the task. Such a cut-short episode reports ``staggered`` = 1 in its
        episode info (training leaves it out of the success statistics) and pays no failure penalty at its cut."""
        if generator is None:
            generator = torch.Generator().manual_seed(0)
        self._stagger_gen = generator

    # ------------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        N, dev = self.num_envs, self.device
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(N).to(torch.bool)
        else:
            mask = torch.ones(N, dtype=torch.bool, device=dev)
        n = N  # sample for all rows, write only the masked ones: keeps shapes static (graph friendly)
        geometry, density, xy, quat = sample_rock(n, self.rand, self.world.num_rock_shapes, self.gen, dev)
        goal = sample_goal(n, self.rand, self.gen, dev)
        bed = torch.randint(0, self.bed_bank_size, (n,), generator=self.gen, device=dev, dtype=torch.int32)
        q0 = initial_q_from_table(xy[:, 0], self.table_edges, self.table_q)
        v = self.views
        v["reset_mask"].copy_(mask.to(torch.int32))
        v["reset_geometry"].copy_(geometry)
        v["reset_density"].copy_(density)
        v["reset_rock_xy"].copy_(xy)
        v["reset_rock_rot"].copy_(quat)
        v["reset_q0"].copy_(q0)
        v["reset_bed_index"].copy_(bed)
        if self.rand.contact.enabled:  # drawn last: the paper's draws above stay the same stream
            v["reset_contact_scale"].copy_(sample_contact_scales(n, self.rand.contact, self.gen, dev))
        assign_rows_(v["q_speed_cmd"], mask, 0.0)
        self.actuation.reset(mask)
        self.world.reset()

        m = mask
        assign_rows_(self.goal, m, goal)
        for t in (self.prev_action, self.step_count, self.ep_return, self.ep_ever, self.ep_max_tilt,
                  self.ep_max_rock_speed, self.ep_max_thrown_speed, self.ep_energy, self.ep_max_force_ratio,
                  self.ep_max_bucket_speed_near_cabin):
            assign_rows_(t, m, 0)
        assign_rows_(self.ep_time_to_goal, m, float("nan"))
        assign_rows_(self.prev_bucket_pos, m, v["bucket_centre_base"])
        assign_rows_(self.ep_terms, m, 0.0)
        limit = torch.full((N,), self.horizon, device=dev, dtype=torch.int64)
        if self._stagger_gen is not None:  # once: the first episodes end at uniform steps in [1, horizon]
            g = self._stagger_gen
            limit = torch.randint(1, self.horizon + 1, (N,), generator=g, device=g.device).to(dev)
            self._stagger_gen = None
        assign_rows_(self.step_limit, m, limit)
        raw = self.raw_state()
        if self.shaping is not None:
            assign_rows_(self.potential, m, self._potential(raw))
        out = TensorDict({
            "observation": self.policy_observation(raw, reset_mask=mask),
            "raw": TensorDict(raw, batch_size=[N], device=dev),
            "reward_terms": TensorDict({k: torch.zeros(N, 1, device=dev) for k in TERM_NAMES}, batch_size=[N], device=dev),
            "episode": self._episode_td(),
            "done": torch.zeros(N, 1, dtype=torch.bool, device=dev),
            "terminated": torch.zeros(N, 1, dtype=torch.bool, device=dev),
            "truncated": torch.zeros(N, 1, dtype=torch.bool, device=dev),
        }, batch_size=[N], device=dev)
        return out

    def _potential(self, raw: dict) -> torch.Tensor:
        """Phi(s) [N] of the shaping term from a raw state (rockrl.task.reward.ShapingParams)."""
        return self.shaping.potential(raw["bucket_pos"], raw["rock_pos"], self.goal)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        N, dev = self.num_envs, self.device
        action = tensordict.get("action").to(dev).reshape(N, 3).clamp(-1.0, 1.0)
        v = self.views
        command = action * self.action_scale  # m/s
        if self.realism.active:  # dead time and lag of the valves act on the operator's command
            command = self.actuation(command)
        if self.pump is not None:  # the pump limits what the valves demand now, under the last measured loads
            command = self.pump(command, v["cylinder_force_kN"])
        v["q_speed_cmd"].copy_(command)
        self.world.step()
        packed = self._raw_packed()
        raw = split_columns(packed, RAW_KEYS)
        pitch, roll = raw["pitch"][:, 0], raw["roll"][:, 0]
        reward, terms, c_goal = paper_reward(raw["rock_pos"], self.goal, action, self.prev_action,
                                             raw["cylinder_force"], pitch, roll, self.reward_params, self.action_scale)
        energy_literal, energy_power = energy_readings(action, raw["cylinder_force"], self.action_scale,
                                                       self.reward_params.w3)
        fault = (v["health"] & self.world.FATAL_FLAGS) != 0
        # rare: a non-finite or runaway state; zero its reward, end the episode. Done without asking the device
        # whether any env faulted (a host sync that would idle the GPU while this step's torch work is queued);
        # nan_to_num leaves the finite state of the other envs as it is
        reward = torch.where(fault, torch.zeros_like(reward), reward)
        zero_at_fault = lambda t: torch.where(fault, torch.zeros_like(t), t)  # noqa: E731  (terms add up to the reward)
        terms = {k: zero_at_fault(t) for k, t in terms.items()}
        energy_literal, energy_power = zero_at_fault(energy_literal), zero_at_fault(energy_power)
        raw = split_columns(torch.nan_to_num(packed, nan=0.0, posinf=0.0, neginf=0.0), RAW_KEYS)
        if self.shaping is not None:  # gamma Phi(s') - Phi(s), the standard form also where the episode is cut
            phi_next = self._potential(raw)
            terms["shaping"] = zero_at_fault(self.shaping.term(phi_next, self.potential))
            self.potential = phi_next
        else:
            terms["shaping"] = torch.zeros_like(reward)
        bucket_pos = torch.nan_to_num(v["bucket_centre_base"], nan=0.0, posinf=0.0, neginf=0.0)
        self.prev_action = action.clone()
        self.step_count += 1
        self.ep_return += reward
        first = c_goal & ~self.ep_ever
        self.ep_time_to_goal = torch.where(first, self.step_count.to(torch.float32) * self.world.control_dt,
                                           self.ep_time_to_goal)  # s
        self.ep_ever |= c_goal
        self.ep_max_tilt = torch.maximum(self.ep_max_tilt, torch.maximum(pitch.abs(), roll.abs()))
        self.ep_max_rock_speed = torch.maximum(self.ep_max_rock_speed, raw["rock_speed"][:, 0])
        self.ep_max_thrown_speed = torch.maximum(self.ep_max_thrown_speed, raw["rock_thrown_speed"][:, 0])
        dt = self.world.control_dt
        self.ep_energy += cylinder_power_kW(raw["cylinder_force"], raw["q_speed"]) * dt  # kJ
        self.ep_max_force_ratio = torch.maximum(self.ep_max_force_ratio, relief_force_ratio(
            raw["cylinder_force"], self.push_limit_kN, self.pull_limit_kN))
        self.ep_max_bucket_speed_near_cabin = torch.maximum(self.ep_max_bucket_speed_near_cabin, bucket_speed_near_cabin(
            bucket_pos, self.prev_bucket_pos, dt, self.cabin_radius))
        self.prev_bucket_pos = bucket_pos
        rock_x, rock_y = raw["rock_pos"][:, 0], raw["rock_y"][:, 0]
        out_of_reach = (rock_y.abs() > self.y_truncate) | (rock_x < self.x_truncate)
        time_up = self.step_count >= self.step_limit
        truncated = out_of_reach | time_up | fault
        # beyond the paper (0 by default): a one-off penalty where the episode ends without success (not where a
        # staggered first episode is cut: that is no outcome of the task)
        full = self.step_limit == self.horizon
        terms["failure"] = failure_term(out_of_reach | fault | (time_up & full & ~c_goal),
                                        self.reward_params.failure_penalty)
        terms["centre"] = zero_at_fault(centre_term(raw["rock_pos"], self.goal, c_goal, self.reward_params))
        extra = terms["failure"] + terms["shaping"] + terms["centre"]
        reward = reward + extra
        self.ep_return += extra
        self.ep_terms += torch.stack([terms[k] for k in TERM_NAMES] + [energy_literal, energy_power], dim=-1)
        terminated = torch.zeros_like(truncated)
        out = TensorDict({
            "observation": self.policy_observation(raw),
            "raw": TensorDict(raw, batch_size=[N], device=dev),
            "reward_terms": TensorDict({k: t.reshape(N, 1) for k, t in terms.items()}, batch_size=[N], device=dev),
            "episode": self._episode_td(success=c_goal & truncated, fault=fault, rock_goal=raw["rock_pos"] - self.goal),
            "reward": reward.reshape(N, 1),
            "done": (truncated | terminated).reshape(N, 1),
            "terminated": terminated.reshape(N, 1),
            "truncated": truncated.reshape(N, 1),
        }, batch_size=[N], device=dev)
        return out


OBSERVATIONS = ("paper", "relative")  # task.observation
RELATIVE_RANGE = 2.0  # m: task.observation=relative maps the relative positions' +-2 m to +-1 (clipped)


def observation_size(relative: bool) -> int:
    """Entries of the policy's observation: the paper's 17, plus 4 with task.observation=relative."""
    return 21 if relative else 17


def normalise_observation(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, relative: bool = False) -> torch.Tensor:
    """Raw o_t (SI units, the module table: 17 entries) -> the policy's input: 2 (x - lo) / (hi - lo) - 1, clipped to
    [-1, 1]. ``relative`` (task.observation=relative) appends rock CoM - goal and bucket centre - rock CoM (x, z; m)
    over +-RELATIVE_RANGE, clipped: the box of the paper's normalisation is 12 m wide, so the goal tolerance of 0.2 m
    is 0.03 of the input range there and 0.1 here. The env and the exported controller (rockrl.export) both use it."""
    out = (2.0 * (x - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0)
    if not relative:
        return out
    rel = torch.cat([x[..., 11:13] - x[..., 13:15], x[..., 9:11] - x[..., 11:13]], dim=-1) / RELATIVE_RANGE
    return torch.cat([out, rel.clamp(-1.0, 1.0)], dim=-1)


def observation_bounds(machine) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the 17 raw observation entries (SI units, forces kN; the module table) for an
    ExcavatorParams: x_norm = 2 (x - lo) / (hi - lo) - 1."""
    m = machine
    lo = np.concatenate([m.stroke_min, -m.speed_limits, -m.pull_force_limits_kN,
                         [WORKSPACE_X[0], WORKSPACE_Z[0]] * 3, [-TILT_RANGE, -TILT_RANGE]])
    hi = np.concatenate([m.stroke_max, m.speed_limits, m.force_limits_kN,
                         [WORKSPACE_X[1], WORKSPACE_Z[1]] * 3, [TILT_RANGE, TILT_RANGE]])
    return lo, hi


def make_env(cfg=None, world=None, num_envs: int | None = None, device: str | None = None) -> RockCaptureEnv:
    """Build the env from a composed config (``rockrl.config.compose([...])`` or a Hydra main's cfg; None = the
    shipped one)."""
    if device is None and cfg is not None and cfg.device not in (None, "auto"):
        device = cfg.device
    return RockCaptureEnv(cfg, world=world, num_envs=num_envs, device=device)


