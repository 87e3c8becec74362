"""Temporal ensembling of a trained planner's plans at deployment.

The policy fuses each vehicle's newest plan with its recent ones (temporal ensembling, as ACT:
Zhao et al., "Learning Fine-Grained Bimanual Manipulation with Low-Cost Hardware", RSS 2023): a plan made
``a`` policy steps ago predicted, in its waypoint ``k + a``, where the vehicle should be at the time of the
newest plan's waypoint ``k``; the fused waypoint is their weighted mean in the world frame. An imitation
planner's plans jitter from step to step between the modes of the expert's data (go or yield at a conflict),
and the follower would chase each one; fused, a decision is kept until several plans in a row revise it.

How plans are fused is chosen by name (``EnsembleConfig.fusion``, :data:`FUSIONS`): ``mean``, ACT's weighted
mean of the waypoints, or ``medoid``, the one recent plan closest to all the others (weighted), which drives
the majority's decision and never the average of "go" and "yield", a creep into the conflict zone. On the
tuning benchmark the medoid drove worse than the mean (results, session 18), so ``mean`` is the default.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from d2p_rl import spaces as S
from d2p_rl.config import check_choice, check_range
from d2p_rl.geometry import frame_to_world, world_to_frame


@dataclass
class EnsembleConfig:
    """Temporal ensembling of a trained planner's plans (module docstring); ``window: 1`` turns it off.

    The defaults were picked on the tuning benchmark (``--benchmark tune``: 216 routes, seeds 30000-30011,
    disjoint from the held-out benchmarks; perfect V2X link) with the session-10 planner: window 1 (off) 70.90 DS,
    (3, 0.5) 73.72, (6, 0.5) 74.49, (6, 0.2) 76.83, (6, 0.0) 76.04, (10, 0.2) 75.94, (8, 0.3) 75.36,
    (8, 0.1) 71.70, (3, 1.0) 70.17. On the held-out ``full`` benchmark: 67.32 off, 72.50 on (results).
    Re-checked in session 18 for the keyframe-weighted default planner on the same routes with the shipped link:
    flat within the noise for seed 0 (off 80.16, (6, 0.2) 78.69), 8.3 DS for seed 1 (off 63.33, (6, 0.2) 71.64).
    """

    window: int = 6  # plans fused: the newest and the window - 1 before it (at most T_FUTURE)
    decay: float = 0.2  # [1/step] a plan ``a`` policy steps old weighs exp(-decay * a)
    fusion: str = "mean"  # how the plans are fused, a name in FUSIONS: "mean" (ACT) or "medoid"

    def __post_init__(self) -> None:
        check_range("ensemble.window", self.window, 1, S.T_FUTURE)
        check_range("ensemble.decay", self.decay, 0.0)
        check_choice("ensemble.fusion", self.fusion, list(FUSIONS))

    @property
    def enabled(self) -> bool:
        return self.window > 1


def _aligned(plans: list[tuple[int, np.ndarray]], decay: float) -> list[tuple[float, np.ndarray]]:
    """``(exp(-decay * age), plan[age:])`` for every plan ``[(age, (T_f, 2)), ...]`` that still reaches the future:
    row ``k`` of ``plan[age:]`` predicts the same instant as the newest plan's waypoint ``k``."""
    return [(math.exp(-decay * age), np.asarray(p, dtype=np.float64)[age:]) for age, p in plans if len(p) > age]


def ensemble_plans(plans: list[tuple[int, np.ndarray]], decay: float) -> np.ndarray:
    """Fuse world-frame plans ``[(age, (T_f, 2)), ...]`` (the newest first, age 0) into one (T_f, 2) plan.

    Waypoint k of the result is the mean of ``plan[k + age]`` over the plans that reach that far, weighted
    by ``exp(-decay * age)``: every term predicts the same instant, ``(k + 1) * POLICY_DT`` after now.
    """
    T = len(plans[0][1])
    acc, weight = np.zeros((T, 2)), np.zeros(T)  # (T_f, 2), (T_f,)
    for w, p in _aligned(plans, decay):
        acc[:len(p)] += w * p
        weight[:len(p)] += w
    return acc / weight[:, None]


def medoid_plans(plans: list[tuple[int, np.ndarray]], decay: float) -> np.ndarray:
    """The weighted medoid of world-frame plans ``[(age, (T_f, 2)), ...]`` (the newest first, age 0): the plan
    ``i`` that minimises ``sum_j exp(-decay * age_j) * d(i, j)``, with ``d`` the mean distance between the two
    plans' waypoints over the instants every plan still reaches (``plan[k + age]``, as :func:`ensemble_plans`
    aligns them; one common span, so that no plan looks closer for being compared on fewer, nearer instants).
    Ties go to the newest plan.

    Unlike the mean it returns a plan the planner made, so a vehicle whose recent plans disagree (go or yield)
    drives the majority's, not a crawl between them. An older plan reaches ``age`` instants less far; there it
    continues at its last step (its end velocity).
    """
    aligned = _aligned(plans, decay)
    weights = np.array([w for w, _ in aligned])  # (N,)
    span = min(len(p) for _, p in aligned)
    common = np.stack([p[:span] for _, p in aligned])  # (N, span, 2)
    dist = np.linalg.norm(common[:, None] - common[None, :], axis=-1).mean(-1)  # (N, N)
    cost = dist @ weights  # (N,) the diagonal is 0
    chosen = aligned[int(np.argmin(cost))][1]  # (n, 2), n <= T_f
    newest = aligned[0][1]  # (T_f, 2)
    n = len(chosen)
    step = chosen[-1] - chosen[-2] if n >= 2 else newest[-1] - newest[-2]  # (2,) its last step
    tail = chosen[-1] + np.arange(1, len(newest) - n + 1)[:, None] * step  # (T_f - n, 2)
    return np.concatenate([chosen, tail])


Fusion = Callable[[list[tuple[int, np.ndarray]], float], np.ndarray]
FUSIONS: dict[str, Fusion] = {"mean": ensemble_plans, "medoid": medoid_plans}
"""``EnsembleConfig.fusion`` -> the function that fuses ``[(age, plan), ...]`` with the config's ``decay``."""


class PlanEnsemble:
    """Per-vehicle history of world-frame plans, fused by ``FUSIONS[cfg.fusion]`` at every policy step."""

    def __init__(self, cfg: EnsembleConfig) -> None:
        self.cfg = cfg
        self._history: dict[str, list[tuple[int, np.ndarray]]] = {}

    def reset(self) -> None:
        self._history = {}

    def __call__(self, agent: str, step: int, waypoints: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
        """Fused (T_f, 2) plan in the ego frame at ``pose`` for the plan ``waypoints`` made at policy ``step``."""
        history = self._history.setdefault(agent, [])
        if history and history[0][0] >= step:  # the step went back: a new episode
            history.clear()
        history.insert(0, (step, frame_to_world(np.asarray(waypoints, dtype=np.float64), pose)))
        del history[self.cfg.window:]
        # _aligned drops the plans T_f or more steps old
        fused = FUSIONS[self.cfg.fusion]([(step - s, p) for s, p in history], self.cfg.decay)
        return world_to_frame(fused, pose).astype(np.float32)
