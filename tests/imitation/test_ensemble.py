"""Temporal ensembling of plans (d2p_rl.imitation.ensemble): the weighted mean per instant, in the world frame,
or the weighted medoid plan."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from d2p_rl import spaces as S
from d2p_rl.config import ConfigError, merge_config
from d2p_rl.evaluate import EvalConfig, evaluate_policy
from d2p_rl.geometry import frame_to_world, world_to_frame
from d2p_rl.imitation.ensemble import FUSIONS, EnsembleConfig, PlanEnsemble, ensemble_plans, medoid_plans

T = S.T_FUTURE


def _straight(speed: float, start: float = 0.0) -> np.ndarray:
    """(T, 2) waypoints at ``speed`` [m/s] along x from x = ``start``."""
    t = (np.arange(T) + 1) * S.POLICY_DT
    return np.stack([start + speed * t, np.zeros(T)], axis=1)


def test_window_one_is_the_newest_plan():
    plan = np.random.default_rng(0).normal(size=(T, 2))
    np.testing.assert_array_equal(ensemble_plans([(0, plan)], decay=0.3), plan)
    ens = PlanEnsemble(EnsembleConfig(window=1))
    pose = (3.0, -2.0, 0.7)
    for step in range(3):
        out = ens("vehicle_0", step, plan, pose)
        np.testing.assert_allclose(out, plan, atol=1e-5)


def test_weighted_mean_of_the_same_instant():
    rng = np.random.default_rng(1)
    p0, p1, p3 = rng.normal(size=(3, T, 2))
    d = 0.4
    out = ensemble_plans([(0, p0), (1, p1), (3, p3)], decay=d)
    w1, w3 = math.exp(-d), math.exp(-3 * d)
    for k in range(T):
        num, den = p0[k].copy(), 1.0
        if k + 1 < T:
            num, den = num + w1 * p1[k + 1], den + w1
        if k + 3 < T:
            num, den = num + w3 * p3[k + 3], den + w3
        np.testing.assert_allclose(out[k], num / den, rtol=1e-12)


@pytest.mark.parametrize("fusion", sorted(FUSIONS))
def test_consistent_plans_are_a_fixed_point(fusion):
    """A vehicle that drove exactly as its older plans said: fusing them changes nothing."""
    cfg = EnsembleConfig(window=6, decay=0.2, fusion=fusion)
    ens = PlanEnsemble(cfg)
    speed, heading = 7.0, 0.3
    for step in range(8):
        s = speed * S.POLICY_DT * step  # [m] driven along the heading so far
        pose = (10.0 + s * math.cos(heading), -4.0 + s * math.sin(heading), heading)
        out = ens("vehicle_0", step, _straight(speed), pose)
        np.testing.assert_allclose(out, _straight(speed), atol=1e-4)


def test_fusion_is_done_in_the_world_frame():
    """The same world-frame plans give the same world-frame result whatever the vehicle's current pose."""
    rng = np.random.default_rng(2)
    world_plans = [rng.normal(size=(T, 2)) * 3 for _ in range(3)]
    poses = [(0.0, 0.0, 0.0), (1.5, 0.3, 0.2), (2.9, 0.9, 0.45)]
    results = []
    for final_pose in [(2.9, 0.9, 0.45), (2.9, 0.9, 0.45 + math.pi / 2)]:
        ens = PlanEnsemble(EnsembleConfig(window=3, decay=0.1))
        for step, (wp, pose) in enumerate(zip(world_plans, [*poses[:2], final_pose])):
            out = ens("v", step, world_to_frame(wp, pose), pose)
        results.append(frame_to_world(out.astype(np.float64), final_pose))
    np.testing.assert_allclose(results[0], results[1], atol=1e-4)
    expected = ensemble_plans([(0, world_plans[2]), (1, world_plans[1]), (2, world_plans[0])], decay=0.1)
    np.testing.assert_allclose(results[0], expected, atol=1e-4)


def test_history_is_per_vehicle_bounded_and_reset():
    ens = PlanEnsemble(EnsembleConfig(window=3, decay=0.0))
    pose = (0.0, 0.0, 0.0)
    ens("a", 0, _straight(5.0), pose)
    out_b = ens("b", 0, _straight(1.0), pose)
    np.testing.assert_allclose(out_b, _straight(1.0), atol=1e-5)  # vehicle a's plan does not leak into b
    # a plan T or more steps old predicts nothing in the future: a vehicle's gap in planning drops it
    out_a = ens("a", T, _straight(2.0), pose)
    np.testing.assert_allclose(out_a, _straight(2.0), atol=1e-5)
    for step in range(T + 1, T + 6):
        ens("a", step, _straight(2.0), pose)
    assert len(ens._history["a"]) == 3  # window
    ens.reset()
    np.testing.assert_allclose(ens("a", 0, _straight(9.0), pose), _straight(9.0), atol=1e-5)


def test_a_lagging_plan_slows_the_fused_one():
    """The point of the fusion: one new plan that says go, after plans that said stop, starts slower (the
    near waypoints, which the follower tracks, average all the plans; the far ones only the newest)."""
    ens = PlanEnsemble(EnsembleConfig(window=6, decay=0.2))
    pose = (0.0, 0.0, 0.0)
    for step in range(5):
        ens("v", step, np.zeros((T, 2)), pose)
    go = _straight(6.0)
    out = ens("v", 5, go, pose)
    assert 0.0 < out[0, 0] < 0.5 * go[0, 0]
    assert out[-1, 0] == pytest.approx(go[-1, 0], abs=1e-4)


def test_medoid_drives_the_majority_plan_not_their_mean():
    """Recent plans that disagree (go / yield): the medoid is one of them, the majority's, where the mean
    creeps between the two."""
    go, stop = _straight(6.0), np.full((T, 2), [0.3, 0.0])
    stops = [(0, go), (1, stop), (2, stop), (3, go), (4, stop)]
    out = medoid_plans(stops, decay=0.2)
    np.testing.assert_allclose(out, stop)  # a standing plan continues standing
    assert ensemble_plans(stops, decay=0.2)[0, 0] > 0.3 + 0.5  # the mean moves on where the majority stands
    goes = [(0, go), (1, go), (2, stop), (3, go)]
    out = medoid_plans(goes, decay=0.2)
    np.testing.assert_allclose(out, go)  # the newest go plan is closest to the other two go plans and the stop


def test_medoid_is_the_weighted_argmin_over_a_common_span():
    rng = np.random.default_rng(3)
    plans = [(age, rng.normal(size=(T, 2)) * 2) for age in (0, 1, 2, 4)]
    d = 0.3
    span = T - 4
    aligned = [p[age:age + span] for age, p in plans]
    cost = [sum(math.exp(-d * plans[j][0]) * np.linalg.norm(a - b, axis=1).mean() for j, b in enumerate(aligned))
            for a in aligned]
    i = int(np.argmin(cost))
    age, plan = plans[i]
    out = medoid_plans(plans, decay=d)
    np.testing.assert_allclose(out[:T - age], plan[age:])
    step = plan[-1] - plan[-2]
    np.testing.assert_allclose(out[T - age:], plan[-1] + np.arange(1, age + 1)[:, None] * step)
    # rigid motions of the world move the result with it
    c, s_ = math.cos(0.8), math.sin(0.8)
    R, t = np.array([[c, -s_], [s_, c]]), np.array([4.0, -7.0])
    moved = medoid_plans([(a, p @ R.T + t) for a, p in plans], decay=d)
    np.testing.assert_allclose(moved, out @ R.T + t, atol=1e-9)


def test_medoid_of_two_plans_is_the_newest():
    rng = np.random.default_rng(4)
    p0, p1 = rng.normal(size=(2, T, 2))
    np.testing.assert_array_equal(medoid_plans([(0, p0)], decay=0.2), p0)
    np.testing.assert_allclose(medoid_plans([(0, p0), (1, p1)], decay=0.2), p0)


@pytest.mark.parametrize("key,value,allowed", [("window", 0, "[1, 10]"), ("window", 11, "[1, 10]"),
                                               ("decay", -0.1, "[0.0, inf]"), ("fusion", "median", "mean, medoid")])
def test_bad_ensemble_config_names_the_field(key, value, allowed):
    with pytest.raises((ConfigError, ValueError), match=rf"ensemble\.{key}.*{re.escape(allowed)}"):
        merge_config(EvalConfig, {"ensemble": {key: value}}, origin="test")


def test_evaluate_records_the_ensemble(tiny_checkpoint, tmp_path):
    """A checkpoint evaluation drives with the configured ensemble and writes it into the summary."""
    from d2p_rl.imitation.policy import CheckpointPolicyFactory

    cfg = merge_config(EvalConfig, {"benchmark": "smoke", "ensemble": {"window": 4, "decay": 0.5}}, origin="test")
    summary = evaluate_policy(cfg, CheckpointPolicyFactory(tiny_checkpoint, cfg.ensemble), tmp_path)
    assert summary["ensemble"] == {"window": 4, "decay": 0.5, "fusion": "mean"}
    assert summary["n_failed"] == 0
    off = merge_config(EvalConfig, {"benchmark": "smoke", "ensemble": {"window": 1}}, origin="test")
    assert evaluate_policy(off, CheckpointPolicyFactory(tiny_checkpoint, off.ensemble))["ensemble"] is None
