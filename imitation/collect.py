"""``d2p-rl collect``: roll out the expert with randomised V2X links and write a dataset (DESIGN section 5).

Episode ``i`` is a deterministic function of ``(cfg.seed, i)``: ``SeedSequence([cfg.seed, i])`` spawns the
env seed and the generator that samples the episode's channel (latency from ``latency_ms``, packet loss
and pose noise uniform in their ``[lo, hi]``), and the scenario is ``scenarios[i % len(scenarios)]``.
Each episode gets a fresh env and policy, so nothing carries over between episodes and a resumed
collection equals an uninterrupted one.

Every completed episode is written to a temporary directory and renamed into place, then the manifest
is rewritten atomically; a killed run therefore leaves only complete episodes (plus a temporary
directory the loader ignores) and ``--resume`` redoes exactly the missing ones. The format and the
labels are described in :mod:`d2p_rl.imitation.dataset`.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import platform
import shutil
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import astuple, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import tensordict
import torch
from tensordict import TensorDict
from tqdm import tqdm

from d2p_rl import spaces as S
from d2p_rl.config import (
    ConfigError,
    check_choice,
    check_out_dir,
    check_range,
    config_changes,
    to_dict,
    to_yaml,
    write_text_atomic,
)
from d2p_rl.envs.config import LATENCY_STEP_MS, ChannelConfig, EnvConfig
from d2p_rl.envs.controller import FOLLOWER_VERSION
from d2p_rl.envs.core import WAYPOINT_LIMIT, V2XParallelEnv
from d2p_rl.envs.expert import ROAD_USER_KINDS, ExpertConfig
from d2p_rl.envs.policies import POLICIES
from d2p_rl.envs.scenarios import SCENARIOS
from d2p_rl.envs.scoring import STATUS
from d2p_rl.envs.world import pose_of
from d2p_rl.geometry import world_to_frame, wrap_angle
from d2p_rl.imitation.dataset import (
    CURVATURE_FEATURES,
    EPISODE_DATA,
    EPISODE_META,
    EPISODES_DIR,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    MIN_ARC,
    discover_episodes,
    episode_dir,
    follower_version,
    load_manifest,
)
from d2p_rl.imitation.ensemble import EnsembleConfig
from d2p_rl.runtime import WorkerDied, run_pooled
from d2p_rl.signals import Interrupted, StopRequest

MAX_LATENCY_MS = ChannelConfig().max_latency_ms
LABELS = ("plan", "future")


@dataclass
class PerturbConfig:
    """DART-style noise on what the vehicles execute (Laskey et al., 2017), never on the labels.

    Behaviour cloning from clean demonstrations sees only the states the expert visits; in closed loop a
    planner's small errors take it elsewhere (too fast, off the lane centre) and it never learnt to come
    back. While a perturbation is active a vehicle drives the expert's plan re-timed by ``speed_scale``
    and shifted sideways by ``lateral`` (or, a fraction ``stop_prob`` of the time, brakes to a standstill and
    stands); the recorded label stays the expert's clean plan from the state actually reached, so the dataset
    holds the recoveries. Each vehicle redraws every ``segment`` seconds.
    Needs ``labels: plan`` (actual futures would record the noise as the demonstration).
    """

    prob: float = 0.5  # probability that a segment is perturbed
    segment: float = 2.0  # [s] duration of one draw
    speed_scale: list[float] = field(default_factory=lambda: [0.6, 1.35])  # [lo, hi] progress factor, uniform
    lateral: float = 0.8  # [m] sideways shift of the executed plan, uniform in [-lateral, lateral]
    ramp: int = 5  # waypoints over which the shift grows from 0 to its full value
    # probability that a perturbed segment brakes to a standstill instead (the vehicle executes a plan that
    # stays at its origin; no shift): the dataset then holds the expert's restarts from standstill where the
    # way is clear, which clean driving almost never shows (it stands only where something blocks it), the
    # inertia problem of behaviour cloning (Codevilla et al., 2019; results, sessions 31-32)
    stop_prob: float = 0.0

    def __post_init__(self) -> None:
        check_range("perturb.prob", self.prob, 0.0, 1.0)
        check_range("perturb.segment", self.segment, S.POLICY_DT)
        _check_interval("perturb.speed_scale", self.speed_scale, 0.0, None)
        check_range("perturb.lateral", self.lateral, 0.0, 3.0)
        check_range("perturb.ramp", self.ramp, 1, S.T_FUTURE)
        check_range("perturb.stop_prob", self.stop_prob, 0.0, 1.0)


@dataclass
class CollectConfig:
    """``d2p-rl collect``: which episodes to roll out and the ranges their V2X links are drawn from."""

    episodes: int = 160  # episodes 0 .. episodes-1 (resume with a larger value to extend a dataset)
    seed: int = 0  # collection seed: episode i is a function of (seed, i)
    scenarios: list[str] = field(default_factory=lambda: list(SCENARIOS))  # cycled over episodes
    env: EnvConfig = field(default_factory=EnvConfig)  # env.scenario is ignored: `scenarios` picks it
    latency_ms: list[int] = field(default_factory=lambda: [0, 200, 400, 600])  # choices, multiples of 200
    packet_loss: list[float] = field(default_factory=lambda: [0.0, 0.2])  # [lo, hi] probability, uniform
    pose_noise: list[float] = field(default_factory=lambda: [0.0, 0.6])  # [lo, hi] std [m] and [deg], uniform
    comm_range: float = 150.0  # [m]
    policy: str = "expert"  # a name in d2p_rl.envs.POLICIES
    labels: str = "plan"  # "plan": the policy's plan at t; "future": the positions actually reached at t+1..t+10
    perturb: PerturbConfig = field(default_factory=PerturbConfig)
    contrast: str = ""  # a second policy (a name in POLICIES, e.g. expert_ego) that plans from every recorded
    # state beside `policy`; each frame stores contrast_gap, the mean distance between the two plans [m] (0 when
    # ""). With expert_ego it marks the states where what only the RSU shows changes the expert's plan.
    # a kind of road user (a name in envs.expert.ROAD_USER_KINDS: vrus, vehicles) that a second copy of `policy`
    # (an expert) plans from every recorded state as if it were not there: cf_waypoints, the label of the same
    # state with that kind erased from both rasters (training: counterfactual_rate). "" = none
    counterfactual: str = ""
    driver: str = ""  # DAgger: a planner checkpoint that drives while `policy` labels ("" = `policy` drives)
    driver_mix: float = 0.3  # DAgger: probability that a vehicle's segment (perturb.segment) is driven by `policy`
    driver_ensemble: EnsembleConfig = field(default_factory=lambda: EnsembleConfig(window=1))  # DAgger: the
    # driver's temporal ensembling (window 1: its plans as predicted); it plans only the segments it drives
    # DAgger: probability per vehicle and episode that the driver reads that vehicle's observations without the RSU
    # message (rsu_valid = 0) while the recorded frames keep it: the rounds then also visit the states the planner's
    # ego-only mode drives into (results, session 45: D2P's rounds, driven with the RSU, lift its ego-only driving
    # half as much as single's). 0 = the driver sees what is recorded
    driver_rsu_dropout: float = 0.0
    workers: int = 1  # episodes rolled out in parallel by this many spawned processes (1 thread each); the data
    # does not depend on it: episode i is a function of (seed, i)

    def __post_init__(self) -> None:
        check_range("episodes", self.episodes, 1)
        check_range("seed", self.seed, 0)
        if not self.scenarios:
            raise ValueError(f"scenarios is empty; list one or more of: {', '.join(SCENARIOS)}")
        for i, name in enumerate(self.scenarios):
            check_choice(f"scenarios[{i}]", name, list(SCENARIOS))
        if not self.latency_ms:
            raise ValueError("latency_ms is empty; list one or more latencies in ms (multiples of 200)")
        for i, v in enumerate(self.latency_ms):
            check_choice(f"latency_ms[{i}]", v, list(range(0, MAX_LATENCY_MS + 1, LATENCY_STEP_MS)))
        _check_interval("packet_loss", self.packet_loss, 0.0, 1.0)
        _check_interval("pose_noise", self.pose_noise, 0.0, None)
        check_range("comm_range", self.comm_range, 0.0)
        check_choice("policy", self.policy, list(POLICIES))
        check_choice("labels", self.labels, list(LABELS))
        if self.contrast:
            check_choice("contrast", self.contrast, list(POLICIES))
            if self.labels != "plan":
                raise ConfigError(f"contrast={self.contrast!r} needs labels=plan: the gap is between two plans "
                                  "from the same state")
        if self.counterfactual:
            check_choice("counterfactual", self.counterfactual, list(ROAD_USER_KINDS))
            if self.labels != "plan":
                raise ConfigError(f"counterfactual={self.counterfactual!r} needs labels=plan: its label is the "
                                  "policy's plan from the same state without those road users")
            counterfactual_policy(self.policy, self.counterfactual)  # fails here on a policy that cannot ignore
        check_range("driver_mix", self.driver_mix, 0.0, 1.0)
        check_range("driver_rsu_dropout", self.driver_rsu_dropout, 0.0, 1.0)
        check_range("workers", self.workers, 1, 64)
        if self.driver:
            if self.labels != "plan":
                raise ConfigError(f"driver={self.driver!r} needs labels=plan: the labels are the policy's plans "
                                  "from the states the driver reaches")
            if not Path(self.driver).is_file():
                raise ConfigError(f"driver={self.driver!r}: checkpoint file not found")
        if self.labels == "future" and self.perturb.prob > 0:
            raise ConfigError("perturb.prob > 0 needs labels=plan: with labels=future the perturbed motion "
                              "would be recorded as the demonstration (set perturb.prob=0 or labels=plan)")


def counterfactual_policy(policy: str, kind: str):
    """A copy of the expert ``policy`` (a name in POLICIES) that plans as if no road user of ``kind`` existed."""
    base = POLICIES[policy]()
    if not isinstance(getattr(base, "cfg", None), ExpertConfig):
        experts = [n for n in POLICIES if isinstance(getattr(POLICIES[n](), "cfg", None), ExpertConfig)]
        raise ConfigError(f"counterfactual={kind!r} needs an expert policy that can ignore road users; policy="
                          f"{policy!r} is not one (use one of: {', '.join(experts)})")
    return type(base)(dataclasses.replace(base.cfg, ignore=[*base.cfg.ignore, kind]))


def plan_gap(wps: np.ndarray, valid: np.ndarray, other: np.ndarray, other_valid: np.ndarray) -> np.ndarray:
    """(L,) float32 [m]: the mean distance between two plans (L, T_f, 2) of the same frames, 0 where either
    is missing (``valid`` / ``other_valid`` (L, T_f))."""
    both = valid[:, 0] & other_valid[:, 0]  # (L,) frames with both plans
    dist = np.linalg.norm(wps.astype(np.float64) - other.astype(np.float64), axis=-1).mean(-1)  # (L,)
    return np.where(both, dist, 0.0).astype(np.float32)


def _check_interval(name: str, value: list[float], lo: float, hi: float | None) -> None:
    if len(value) != 2:
        raise ValueError(f"{name}={list(value)!r} must be an interval [lo, hi] of 2 values")
    check_range(f"{name}[0]", value[0], lo, hi)
    check_range(f"{name}[1]", value[1], value[0], hi)


@dataclass
class EpisodeSpec:
    """Everything that determines episode ``index`` of a collection."""

    index: int
    scenario: str
    env_seed: int
    env: EnvConfig
    channel: ChannelConfig
    perturb_seed: int = 0


def episode_spec(cfg: CollectConfig, index: int) -> EpisodeSpec:
    """The scenario, env seed and channel of episode ``index``: a pure function of ``(cfg, index)``."""
    env_ss, channel_ss, perturb_ss = np.random.SeedSequence([cfg.seed, index]).spawn(3)
    env_seed = int(np.random.default_rng(env_ss).integers(2**31 - 1))
    rng = np.random.default_rng(channel_ss)
    channel = ChannelConfig(
        latency_ms=int(rng.choice(cfg.latency_ms)),
        packet_loss=float(rng.uniform(*cfg.packet_loss)),
        pose_noise=float(rng.uniform(*cfg.pose_noise)),
        comm_range=float(cfg.comm_range),
    )
    scenario = cfg.scenarios[index % len(cfg.scenarios)]
    env = dataclasses.replace(cfg.env, scenario=scenario, render_mode=None)
    perturb_seed = int(np.random.default_rng(perturb_ss).integers(2**31 - 1))
    return EpisodeSpec(index, scenario, env_seed, env, channel, perturb_seed)


def retime_plan(waypoints: np.ndarray, scale: float) -> np.ndarray:
    """The same path driven ``scale`` times as fast: waypoint k moves to arc length ``scale * s_k``.

    ``waypoints`` (T_f, 2) in the ego frame; the path starts at the origin. Beyond the plan's end the path
    is extended along its last segment that moves (a plan that stops stays stopped: its arc lengths are ~0)."""
    pts = np.concatenate([np.zeros((1, 2)), np.asarray(waypoints, np.float64)])  # (T_f + 1, 2)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)  # (T_f,)
    moving = np.nonzero(seg > 1e-6)[0]
    if not len(moving):
        return pts[1:].astype(np.float32)
    arc = np.concatenate([[0.0], np.cumsum(seg)])  # (T_f + 1,), non-decreasing; equal values = equal points
    target = scale * arc[1:]  # (T_f,)
    out = np.stack([np.interp(target, arc, pts[:, 0]), np.interp(target, arc, pts[:, 1])], axis=1)  # (T_f, 2)
    beyond = target > arc[-1]
    if beyond.any():
        j = int(moving[-1])
        direction = (pts[j + 1] - pts[j]) / seg[j]
        out[beyond] = pts[-1] + (target[beyond] - arc[-1])[:, None] * direction
    return out.astype(np.float32)


_DRIVERS: dict[tuple, object] = {}


def _driver(path: str, ensemble: EnsembleConfig):
    """The DAgger driver of ``path`` with ``ensemble``, loaded once per process."""
    key = (path, *astuple(ensemble))
    if key not in _DRIVERS:
        from d2p_rl.imitation.policy import PlannerPolicy

        _DRIVERS[key] = PlannerPolicy.from_checkpoint(path, ensemble=ensemble)
    return _DRIVERS[key]


class SegmentDraws:
    """A value drawn per vehicle at the start of every ``segment`` seconds and held in between: the schedule
    shared by DART perturbations and DAgger's choice of driver."""

    def __init__(self, segment: float, seed: int, draw: Callable[[np.random.Generator], Any]) -> None:
        self.rng = np.random.default_rng(seed)
        self.steps_per_segment = max(1, round(segment / S.POLICY_DT))
        self.draw = draw
        self.current: dict[str, Any] = {}

    def __call__(self, step: int, agent: str) -> Any:
        if step % self.steps_per_segment == 0 or agent not in self.current:
            self.current[agent] = self.draw(self.rng)
        return self.current[agent]


def without_rsu(observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A vehicle's observation as if no RSU message had arrived (``rsu_valid = 0``; the planner then removes the
    road stream exactly, ``model.fusion``); the arrays are shared, not copied."""
    return {**observation, "rsu_valid": np.zeros_like(observation["rsu_valid"])}


class DriverMix:
    """DAgger's mixture (Ross et al., 2011): per vehicle and segment, the labelling policy drives with
    probability ``mix``, else the learner does; the label is always the labelling policy's plan."""

    def __init__(self, mix: float, segment: float, seed: int) -> None:
        self.draws = SegmentDraws(segment, seed, lambda rng: bool(rng.random() < mix))
        self.expert_steps = 0
        self.steps = 0

    def learner_agents(self, step: int, agents) -> list[str]:
        """The vehicles among ``agents`` the learner drives at policy step ``step`` (only these need its plan)."""
        out = []
        for a in sorted(agents):
            expert = self.draws(step, a)
            self.steps += 1
            self.expert_steps += expert
            if not expert:
                out.append(a)
        return out

    def __call__(self, step: int, expert: dict[str, np.ndarray], learner: dict[str, np.ndarray]) -> dict:
        """The plans to execute: the learner's for the vehicles it drives now, the expert's for the others."""
        chosen = set(self.learner_agents(step, expert))
        return {a: learner[a] if a in chosen and a in learner else expert[a] for a in sorted(expert)}


class Perturber:
    """Per-vehicle DART perturbations of executed plans (see :class:`PerturbConfig`)."""

    def __init__(self, cfg: PerturbConfig, seed: int) -> None:
        self.cfg = cfg
        self.draws = SegmentDraws(cfg.segment, seed, self._draw)
        self.ramp = np.minimum(1.0, np.arange(1, S.T_FUTURE + 1) / cfg.ramp)  # (T_f,)
        self.active_steps = 0
        self.steps = 0

    def _draw(self, rng: np.random.Generator) -> tuple[bool, float, float]:
        active = bool(rng.random() < self.cfg.prob)
        scale = float(rng.uniform(*self.cfg.speed_scale))
        lateral = float(rng.uniform(-self.cfg.lateral, self.cfg.lateral))
        if self.cfg.stop_prob > 0 and rng.random() < self.cfg.stop_prob:  # drawn only when on: without stops
            scale, lateral = 0.0, 0.0  # the stream, and so the data, of a config is as it was before
        return active, scale, lateral

    def __call__(self, step: int, plans: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The plans to execute at policy step ``step`` (the inputs are left untouched)."""
        out = {}
        for a in sorted(plans):
            active, scale, lateral = self.draws(step, a)
            self.steps += 1
            if not active:
                out[a] = plans[a]
                continue
            self.active_steps += 1
            wp = retime_plan(plans[a], scale)
            wp[:, 1] += lateral * self.ramp
            out[a] = np.clip(wp, -WAYPOINT_LIMIT, WAYPOINT_LIMIT).astype(np.float32)
        return out


def future_labels(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels of every step of one vehicle from its world poses ``(L, 3)`` at steps ``0 .. L-1``.

    Returns ``waypoints (L, T_f, 2)``: its positions at t+1..t+T_f in its frame at t (past its last step
    the last position is repeated), ``valid (L, T_f)`` and ``curvature (L, 4)`` (``CURVATURE_FEATURES``,
    from the true headings, so that a standing vehicle has a defined feature).
    """
    L, F = len(poses), S.T_FUTURE
    waypoints = np.zeros((L, F, 2), np.float64)
    valid = np.zeros((L, F), bool)
    curvature = np.zeros((L, len(CURVATURE_FEATURES)), np.float64)
    k = np.arange(1, F + 1)
    half = F // 2
    for t in range(L):
        idx = np.minimum(t + k, L - 1)
        valid[t] = t + k <= L - 1
        waypoints[t] = world_to_frame(poses[idx, :2], poses[t])
        heading = poses[np.concatenate([[t], idx]), 2]
        yaw = np.concatenate([[0.0], np.cumsum(wrap_angle(-np.diff(heading)))])  # ego frame: left positive
        pts = np.concatenate([np.zeros((1, 2)), waypoints[t]])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        curvature[t] = (yaw[half] / max(arc[half], MIN_ARC),
                        (yaw[F] - yaw[half]) / max(arc[F] - arc[half], MIN_ARC),
                        yaw[F], arc[F])
    return waypoints.astype(np.float32), valid, curvature.astype(np.float32)


def plan_labels(plans: dict[int, np.ndarray], length: int) -> tuple[np.ndarray, np.ndarray]:
    """Labels from the policy's plans: ``waypoints (L, T_f, 2)`` = the plan made from the frame at step t;
    a frame without a plan (the terminal one) is all zeros with ``valid`` False."""
    waypoints = np.zeros((length, S.T_FUTURE, 2), np.float32)
    valid = np.zeros((length, S.T_FUTURE), bool)
    for t, wp in plans.items():
        if t < length:
            waypoints[t], valid[t] = wp, True
    return waypoints, valid


@dataclass
class EpisodeRecord:
    """One rolled-out episode, ready to write: ``frames`` rows sorted by (vehicle, step)."""

    spec: EpisodeSpec
    frames: dict[str, np.ndarray]
    routes: dict[str, np.ndarray]
    meta: dict


def rollout_episode(cfg: CollectConfig, index: int) -> EpisodeRecord:
    """Run episode ``index`` with ``cfg.policy`` and gather one frame per live vehicle per step."""
    spec = episode_spec(cfg, index)
    t0 = time.perf_counter()
    env = V2XParallelEnv(spec.env, spec.channel)
    policy = POLICIES[cfg.policy]()
    obs, _ = env.reset(seed=spec.env_seed)
    policy.reset(env)
    buffers: dict[str, dict[str, list]] = {a: defaultdict(list) for a in env.vehicle_agents}

    def record(obs: dict) -> None:
        for a in env.vehicle_agents:
            if a not in obs:
                continue
            o, b = obs[a], buffers[a]
            b["bev"].append(o["bev"][-1])
            b["rsu_bev"].append(o["rsu_bev"][-1])
            for key in ("rsu_pose", "rsu_valid", "rsu_age", "target", "command", "speed"):
                b[key].append(o[key])
            b["pose"].append(pose_of(env.vehicles[a].ego))
            b["step"].append(env.step_count)

    perturber = Perturber(cfg.perturb, spec.perturb_seed)
    learner = _driver(cfg.driver, cfg.driver_ensemble) if cfg.driver else None
    if learner is not None:
        learner.reset(env)
    mixer = DriverMix(cfg.driver_mix, cfg.perturb.segment, spec.perturb_seed + 1) if learner is not None else None
    # drawn for every vehicle whatever the probability, so changing it does not reshuffle other draws
    draws = np.random.default_rng(spec.perturb_seed + 2).random(len(env.vehicle_agents))
    blind = ({a for a, u in zip(env.vehicle_agents, draws) if u < cfg.driver_rsu_dropout}
             if learner is not None else set())
    plans: dict[str, dict[int, np.ndarray]] = {a: {} for a in env.vehicle_agents}
    # second plans from every recorded state, by field prefix: they never drive (contrast: another policy;
    # cf: the labelling expert without one kind of road user)
    configured = {"contrast": POLICIES[cfg.contrast]() if cfg.contrast else None,
                  "cf": counterfactual_policy(cfg.policy, cfg.counterfactual) if cfg.counterfactual else None}
    second_plans = {k: {a: {} for a in env.vehicle_agents} for k in configured}  # all invalid without one
    seconds = {k: p for k, p in configured.items() if p is not None}
    for p in seconds.values():
        p.reset(env)
    record(obs)
    while env.agents:
        actions = policy.act(env, obs)
        for a, wp in actions.items():
            if a in env.vehicles:
                plans[a][env.step_count] = np.asarray(wp, np.float32).copy()  # the label of the frame just recorded
        for k, p in seconds.items():  # the same state, before anything moves
            for a, wp in p.act(env, obs).items():
                if a in env.vehicles:
                    second_plans[k][a][env.step_count] = np.asarray(wp, np.float32).copy()
        driven = perturber(env.step_count, {a: w for a, w in actions.items() if a in env.vehicles})
        if mixer is not None:  # the learner plans only for the vehicles it drives this step
            learning = mixer.learner_agents(env.step_count, driven)
            if learning:
                driven.update(learner.act(env, {a: without_rsu(obs[a]) if a in blind else obs[a] for a in learning}))
        obs, _, _, _, _ = env.step({**actions, **driven})
        record(obs)
    dtypes = {"bev": np.uint8, "rsu_bev": np.uint8, "rsu_pose": np.float32, "rsu_valid": np.uint8,
              "rsu_age": np.float32, "target": np.float32, "command": np.uint8, "speed": np.float32,
              "pose": np.float64, "step": np.int16}
    parts: dict[str, list[np.ndarray]] = defaultdict(list)
    routes: dict[str, list] = defaultdict(list)
    offset = 0
    for j, a in enumerate(env.vehicle_agents):
        b = buffers[a]
        n = len(b["step"])
        if b["step"] != list(range(n)):
            raise RuntimeError(f"{a}: observed at steps {b['step'][:3]}..., expected 0..{n - 1} contiguous")
        for key, dtype in dtypes.items():
            parts[key].append(np.asarray(b[key]).astype(dtype))
        parts["vehicle"].append(np.full(n, j, np.int8))
        wps, valid, curv = future_labels(np.asarray(b["pose"], np.float64))
        if cfg.labels == "plan":
            wps, valid = plan_labels(plans[a], n)
        parts["waypoints"].append(wps)
        parts["waypoints_valid"].append(valid)
        parts["curvature"].append(curv)
        for prefix, second in second_plans.items():
            other, other_valid = plan_labels(second[a], n)  # all invalid without that second policy
            parts[f"{prefix}_gap"].append(plan_gap(wps, valid, other, other_valid))
            parts[f"{prefix}_waypoints"].append(other)
            parts[f"{prefix}_valid"].append(other_valid)
        sc = env.vehicles[a].score
        for key, value in (("status", STATUS[sc.status]), ("ds", sc.ds), ("rc", sc.rc),
                           ("is", sc.infraction_score), ("offset", offset), ("length", n)):
            routes[key].append(value)
        offset += n
    frames = {k: np.concatenate(v) for k, v in parts.items()}
    route_arrays = {"status": np.asarray(routes["status"], np.uint8),
                    **{k: np.asarray(routes[k], np.float32) for k in ("ds", "rc", "is")},
                    **{k: np.asarray(routes[k], np.int64) for k in ("offset", "length")}}
    statuses = [env.vehicles[a].score.status for a in env.vehicle_agents]
    meta = {
        "index": index, "scenario": spec.scenario, "scenario_index": list(SCENARIOS).index(spec.scenario),
        "env_seed": spec.env_seed, "episode_seed": int(env.episode_seed),
        "channel": dataclasses.asdict(spec.channel), "steps": int(env.step_count), "frames": int(offset),
        "crashed": "crashed" in statuses,
        "routes": [{"vehicle": j, "status": statuses[j], "ds": float(route_arrays["ds"][j]),
                    "rc": float(route_arrays["rc"][j]), "is": float(route_arrays["is"][j]),
                    "frames": int(route_arrays["length"][j])} for j in range(len(statuses))],
        "rollout_s": time.perf_counter() - t0,
        "labels": cfg.labels,
        "perturbed_fraction": perturber.active_steps / max(perturber.steps, 1),
        "learner_fraction": 1.0 - mixer.expert_steps / max(mixer.steps, 1) if mixer is not None else 0.0,
        "learner_without_rsu": sorted(blind),
    }
    return EpisodeRecord(spec, frames, route_arrays, meta)


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def write_episode(root: Path, record: EpisodeRecord) -> dict:
    """Write ``record`` as a memory-mapped TensorDict in a temporary directory, then rename it into place.

    Returns the episode's metadata (also written as ``episode.json``) with its size in bytes.
    """
    index = record.spec.index
    final = episode_dir(root, index)
    if final.exists():
        raise FileExistsError(f"{final} already exists: episode {index} was collected before")
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    t0 = time.perf_counter()
    n = len(record.frames["step"])
    td = TensorDict({
        "frames": TensorDict({k: torch.from_numpy(v) for k, v in record.frames.items()}, batch_size=[n]),
        "routes": TensorDict({k: torch.from_numpy(v) for k, v in record.routes.items()},
                             batch_size=[len(record.routes["status"])]),
    }, batch_size=[])
    td.memmap_(prefix=tmp / EPISODE_DATA)
    meta = dict(record.meta)
    meta["write_s"] = time.perf_counter() - t0
    meta["seconds"] = meta["rollout_s"] + meta["write_s"]
    meta["bytes"] = _dir_bytes(tmp)
    (tmp / EPISODE_META).write_text(json.dumps(meta, indent=1))
    os.rename(tmp, final)
    return meta


def versions() -> dict[str, str]:
    """Versions of everything that shapes the data (recorded in the manifest)."""
    def dist(name: str) -> str:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return "unknown"

    return {"d2p_rl": dist("d2p-rl"), "torch": torch.__version__, "tensordict": tensordict.__version__,
            "highway-env": dist("highway-env"), "numpy": np.__version__, "python": platform.python_version(),
            "follower": FOLLOWER_VERSION}


def _schema(labels: str) -> dict:
    T, F = S.T_HIST, S.T_FUTURE
    labels_doc = {
        "future": "waypoints[k] = world position at t+k+1 in the vehicle's frame at t (x forward, y left); "
                  "missing steps repeat the last position and are False in waypoints_valid",
        "plan": "waypoints = the expert's plan from the state at t (10 points 0.2 s apart, ego frame, x forward, "
                "y left), also while a DART perturbation drove something else; frames without a plan "
                "(terminal) are zeros, False in waypoints_valid",
    }[labels]
    ego, rsu = [len(S.EGO_CHANNELS), *S.EGO_GRID.shape], [len(S.RSU_CHANNELS), *S.RSU_GRID.shape]
    return {
        "frames": {"bev": ["uint8", ego], "rsu_bev": ["uint8", rsu], "rsu_pose": ["float32", [3]],
                   "rsu_valid": ["uint8", [1]], "rsu_age": ["float32", [1]], "target": ["float32", [2]],
                   "command": ["uint8", [len(S.COMMANDS)]], "speed": ["float32", [1]], "pose": ["float64", [3]],
                   "vehicle": ["int8", []], "step": ["int16", []], "waypoints": ["float32", [F, 2]],
                   "waypoints_valid": ["bool", [F]], "curvature": ["float32", [len(CURVATURE_FEATURES)]],
                   "contrast_gap": ["float32", []], "contrast_waypoints": ["float32", [F, 2]],
                   "contrast_valid": ["bool", [F]], "cf_gap": ["float32", []], "cf_waypoints": ["float32", [F, 2]],
                   "cf_valid": ["bool", [F]]},
        "routes": {"status": ["uint8", []], "ds": ["float32", []], "rc": ["float32", []], "is": ["float32", []],
                   "offset": ["int64", []], "length": ["int64", []]},
        "history": T, "future": F, "policy_dt": S.POLICY_DT,
        "curvature_features": list(CURVATURE_FEATURES), "min_arc": MIN_ARC,
        "labels": labels_doc,
        "contrast_gap": "mean L2 [m] between the label plan and the contrast policy's plan from the same state "
                        "(0: no contrast policy, or a frame without a plan)",
        "contrast_waypoints": "the contrast policy's plan from the same state, as waypoints (zeros and False in "
                              "contrast_valid without a contrast policy or a plan)",
        "cf_waypoints": "the counterfactual plan: the policy's plan from the same state as if the road users of "
                        "the config's counterfactual kind were not there (zeros and False in cf_valid without "
                        "one); cf_gap: its mean L2 [m] from the label plan",
    }


def _stats(episodes: list[dict]) -> dict:
    samples = sum(e["frames"] for e in episodes)
    nbytes = sum(e["bytes"] for e in episodes)
    seconds = sum(e["seconds"] for e in episodes)
    routes = [r for e in episodes for r in e["routes"]]
    return {
        "episodes": len(episodes), "samples": samples, "bytes": nbytes,
        "bytes_per_sample": nbytes / samples if samples else 0.0,
        "samples_per_s": samples / seconds if seconds else 0.0,
        "routes": len(routes), "crashed_routes": sum(r["status"] == "crashed" for r in routes),
        "crashed_episodes": sum(e["crashed"] for e in episodes),
        "mean_ds": float(np.mean([r["ds"] for r in routes])) if routes else 0.0,
    }


def _write_json_atomic(path: Path, data: dict) -> None:
    write_text_atomic(path, json.dumps(data, indent=1))


def _write_metrics(path: Path, episodes: list[dict]) -> None:
    """``metrics.csv``: one row per completed episode (channel drawn, frames, route outcomes, timing)."""
    header = ["episode", "scenario", "latency_ms", "packet_loss", "pose_noise", "steps", "frames", "mean_ds",
              "crashed_routes", "seconds", "bytes"]
    rows = [",".join(header)]
    for e in episodes:
        ch = e["channel"]
        rows.append(",".join(str(x) for x in (
            e["index"], e["scenario"], ch["latency_ms"], f"{ch['packet_loss']:.4f}", f"{ch['pose_noise']:.4f}",
            e["steps"], e["frames"], f"{np.mean([r['ds'] for r in e['routes']]):.2f}",
            sum(r["status"] == "crashed" for r in e["routes"]), f"{e['seconds']:.3f}", e["bytes"])))
    write_text_atomic(path, "\n".join(rows) + "\n")


def _check_resumable(manifest: dict, cfg: CollectConfig, root: Path) -> None:
    """Resuming must not mix episodes of two configurations: everything but ``episodes`` must match, and the
    follower that drove the plans must be this code's."""
    if follower_version(manifest) != FOLLOWER_VERSION:
        raise ConfigError(f"--resume: {root} was collected with follower version {follower_version(manifest)}, "
                          f"this code drives with version {FOLLOWER_VERSION}; the episodes would not match: "
                          "collect into a new --out")
    changes = config_changes(manifest["config"], cfg, free={"episodes", "workers"})  # neither shapes an episode
    if changes:
        raise ConfigError(f"--resume: the config differs from the one {root} was collected with "
                          f"({'; '.join(changes)}); only 'episodes' and 'workers' may change")


def _collect_episode(cfg: CollectConfig, root: Path, index: int) -> dict:
    return write_episode(root, rollout_episode(cfg, index))


def _collect_todo(cfg: CollectConfig, root: Path, todo: list[int], record: Callable[[int, dict], None],
                  asked: Callable[[], bool]) -> None:
    """Collect episodes ``todo``, ``record(index, metadata)`` as each is written: here in order, or by
    ``cfg.workers`` spawned processes in completion order (:func:`~d2p_rl.runtime.run_pooled`). Once ``asked()``
    turns true no episode starts and those under way finish. Each written episode is complete (atomic rename); one
    whose worker was killed is a temporary directory that ``--resume`` redoes."""
    if cfg.workers == 1 or len(todo) <= 1:
        for i in todo:
            if asked():
                return
            record(i, _collect_episode(cfg, root, i))
        return
    run_pooled(partial(_collect_episode, cfg, root), {i: i for i in todo}, min(cfg.workers, len(todo)), record,
               asked, what="a collection worker")  # one env (and DAgger planner) per core


def _default_out() -> Path:
    return Path("runs/collect") / time.strftime("%Y%m%d-%H%M%S")


def collect(cfg: CollectConfig, out: Path | None = None, resume: bool = False, resume_hint: str | None = None) -> dict:
    """Collect episodes ``0 .. cfg.episodes-1`` into ``out`` (default ``runs/collect/<timestamp>``).

    With ``resume`` an existing dataset in ``out`` is continued: episodes already on disk are kept,
    leftover temporary directories are removed and the missing episodes are collected. Without it,
    ``out`` must not hold a dataset yet. Prints and returns throughput (samples/s) and bytes per sample.

    SIGINT / SIGTERM (a scheduler's pre-emption, to the process alone or to its group) stop the collection
    without losing a finished episode: none starts after the signal, those under way finish (or die with their
    workers), the manifest is written and :class:`~d2p_rl.signals.Interrupted` says how to continue (``resume_hint``,
    e.g. the ``imitate`` run that collects; by default ``d2p-rl collect --resume --out DIR``). A second signal
    stops at once.
    """
    if resume and out is None:  # an empty or missing --out starts fresh (scripts may always pass --resume)
        raise ConfigError("--resume continues the collection in --out: give --out (the default folder is a new one)")
    check_out_dir(out)
    root = Path(out) if out is not None else _default_out()
    if cfg.driver:  # DAgger: the env draws the rasters as the driving planner was trained to read them
        from d2p_rl.checkpoint import load_checkpoint
        from d2p_rl.imitation.policy import drawn_for, observation_settings

        observation = observation_settings(load_checkpoint(cfg.driver))
        cfg = dataclasses.replace(cfg, env=drawn_for(cfg.env, observation, f"collect: driver {cfg.driver}"))
    has_dataset = (root / MANIFEST).is_file() or bool(discover_episodes(root))
    if has_dataset and not resume:
        raise ConfigError(f"{root} already holds a dataset; pass --resume to continue it or choose another --out")
    created = time.strftime("%Y-%m-%dT%H:%M:%S")
    if has_dataset:
        previous = load_manifest(root)
        _check_resumable(previous, cfg, root)
        created = previous.get("created", created)
    (root / EPISODES_DIR).mkdir(parents=True, exist_ok=True)
    for leftover in (root / EPISODES_DIR).glob(".*.tmp-*"):
        shutil.rmtree(leftover)  # a killed run's unfinished episode: redone below
    episodes = {i: json.loads((p / EPISODE_META).read_text()) for i, p in discover_episodes(root)}
    (root / "config.yaml").write_text(to_yaml(cfg))
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "created": created,
        "config": to_dict(cfg), "versions": versions(), "schema": _schema(cfg.labels),
        "seeds": {"seed": cfg.seed, "derivation": "episode i: SeedSequence([seed, i]).spawn(2) -> "
                  "(env seed, channel sampling rng); scenario = scenarios[i % len(scenarios)]"},
        "scenario_names": list(SCENARIOS), "status_codes": dict(STATUS),
    }

    def save() -> dict:
        done = [episodes[i] for i in sorted(episodes)]
        keys = ("index", "scenario", "env_seed", "channel", "frames", "steps", "crashed", "routes", "bytes", "seconds")
        manifest["episodes"] = [{"dir": f"{EPISODES_DIR}/{e['index']:06d}", **{k: e[k] for k in keys}} for e in done]
        manifest["stats"] = _stats(done)
        _write_json_atomic(root / MANIFEST, manifest)
        _write_metrics(root / "metrics.csv", done)
        return manifest["stats"]

    save()
    todo = [i for i in range(cfg.episodes) if i not in episodes]
    t0 = time.perf_counter()
    new_samples = 0
    kept = f"{root} holds them: continue with {resume_hint or f'd2p-rl collect --resume --out {root}'}"
    with tqdm(total=len(todo), desc="collect", unit="ep") as bar, StopRequest() as stop:

        def record(_: int, meta: dict) -> None:
            nonlocal new_samples
            episodes[meta["index"]] = meta
            save()
            new_samples += meta["frames"]
            bar.set_postfix(samples=new_samples, samples_s=f"{new_samples / (time.perf_counter() - t0):.0f}")
            bar.update()

        try:
            _collect_todo(cfg, root, todo, record, lambda: stop.pending)
        except KeyboardInterrupt:  # a second signal: stopped at once, the written episodes kept all the same
            raise Interrupted(f"stopped at once after {len(episodes)} of {cfg.episodes} episodes; {kept}") from None
        except WorkerDied as err:
            raise WorkerDied(f"{err}; {len(episodes)} of {cfg.episodes} episodes are written and {kept}") from None
        if len(episodes) < cfg.episodes:
            raise Interrupted(f"stopped by {stop.name} after {len(episodes)} of {cfg.episodes} episodes; {kept}")
    elapsed = time.perf_counter() - t0
    stats = save()
    summary = {
        "out": str(root), "episodes": stats["episodes"], "new_episodes": len(todo), "samples": stats["samples"],
        "new_samples": new_samples, "seconds": elapsed,
        "samples_per_s": new_samples / elapsed if new_samples else stats["samples_per_s"],
        "dataset_samples_per_s": stats["samples_per_s"], "bytes_per_sample": stats["bytes_per_sample"],
        "bytes": stats["bytes"], "routes": stats["routes"], "crashed_routes": stats["crashed_routes"],
        "crashed_episodes": stats["crashed_episodes"], "mean_ds": stats["mean_ds"],
    }
    _write_json_atomic(root / "summary.json", summary)
    print(f"collected {len(todo)} new episodes ({new_samples} samples) in {elapsed:.1f} s: "
          f"{summary['samples_per_s']:.1f} samples/s; dataset {stats['episodes']} episodes, {stats['samples']} "
          f"samples, {stats['bytes'] / 2**20:.1f} MiB, {stats['bytes_per_sample']:.0f} bytes/sample, "
          f"{stats['crashed_routes']}/{stats['routes']} routes crashed -> {root}")
    if stop.pending:  # a signal in the last episodes: the dataset is complete, the stop stands (imitate would
        # otherwise train on with the scheduler's SIGTERM spent)
        raise Interrupted(f"stopped by {stop.name} after the last episode; {root} is complete"
                          + (f": continue with {resume_hint}" if resume_hint else ""))
    return summary
