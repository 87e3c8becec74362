"""Scripted vehicle policies for smoke runs and baselines, chosen by name from ``POLICIES``.

A policy sees the env (privileged state) and the observations, and returns actions for the live
vehicles; the RSU keeps its scripted default (send everything) unless a policy says otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from d2p_rl import spaces as S
from d2p_rl.envs.world import pose_of
from d2p_rl.geometry import world_to_frame


class Policy(Protocol):
    def reset(self, env) -> None: ...

    def act(self, env, observations: dict) -> dict[str, np.ndarray]: ...


class IdlePolicy:
    """Stand still: every waypoint at the ego's position."""

    def reset(self, env) -> None:
        pass

    def act(self, env, observations: dict) -> dict[str, np.ndarray]:
        return {a: np.zeros((S.T_FUTURE, 2), np.float32) for a in env.agents if a in env.vehicles}


class RoutePolicy:
    """Waypoints along the own route at a constant speed, ignoring everyone else."""

    def __init__(self, speed: float = 7.0) -> None:
        self.speed = speed  # [m/s]

    def reset(self, env) -> None:
        pass

    def act(self, env, observations: dict) -> dict[str, np.ndarray]:
        out = {}
        steps = np.arange(1, S.T_FUTURE + 1) * S.POLICY_DT * self.speed
        for a in env.agents:
            if a not in env.vehicles:
                continue
            v = env.vehicles[a]
            pts = v.route.points_at(v.score.progress + steps)
            out[a] = world_to_frame(pts, pose_of(v.ego)).astype(np.float32)
        return out


class MixedPolicy:
    """``tested`` drives the vehicles in ``tested_agents``, ``traffic`` every other connected vehicle.

    Evaluating one learned planner among scripted drivers (``d2p-rl evaluate traffic=expert``, as CARLA's
    leaderboard puts one agent in scripted traffic) separates what the planner does with what it sees from how
    several copies of it coordinate with each other. Each policy sees only its own vehicles' observations, and only
    its actions for them are kept (the scripted policies plan for every live vehicle)."""

    def __init__(self, tested: Policy, traffic: Policy, tested_agents: frozenset[str] | set[str]) -> None:
        self.tested, self.traffic, self.tested_agents = tested, traffic, frozenset(tested_agents)

    def reset(self, env) -> None:
        self.tested.reset(env)
        self.traffic.reset(env)

    def act(self, env, observations: dict) -> dict[str, np.ndarray]:
        own = {a: o for a, o in observations.items() if a in self.tested_agents}
        rest = {a: o for a, o in observations.items() if a not in self.tested_agents}
        actions = {a: w for a, w in self.traffic.act(env, rest).items() if a not in self.tested_agents}
        actions.update({a: w for a, w in self.tested.act(env, own).items() if a in self.tested_agents})
        return actions


def _expert() -> Policy:
    from d2p_rl.envs.expert import ExpertPolicy

    return ExpertPolicy()


def _expert_cv() -> Policy:
    from d2p_rl.envs.expert import ExpertConfig, ExpertPolicy

    return ExpertPolicy(ExpertConfig(forecast="velocity"))


def _expert_ego() -> Policy:
    from d2p_rl.envs.expert import EgoViewExpert

    return EgoViewExpert()


POLICIES: dict[str, Callable[[], Policy]] = {
    "idle": IdlePolicy,
    "route": RoutePolicy,
    "expert": _expert,  # privileged: sees every road user (the data-collection teacher)
    "expert_cv": _expert_cv,  # privileged view, but forecasts others by their velocity, not their routes
    "expert_ego": _expert_ego,  # the expert limited to its own raster: what ego-only information allows
}
