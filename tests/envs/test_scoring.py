"""CARLA-leaderboard scoring: DS = RC x IS, penalties, route-ending rules, aggregation."""

import numpy as np
import pytest

from d2p_rl.envs.scoring import PENALTIES, RouteScore, aggregate, driving_score, infraction_score


def _straight(length=50.0):
    poly = np.stack([np.linspace(0, length, 101), np.zeros(101)], axis=1)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    return RouteScore(poly, cum, blocked_time=2.0, blocked_speed=0.1, route_deviation=3.0)


def test_penalty_values():
    assert PENALTIES == {"collision_vru": 0.50, "collision_vehicle": 0.60, "collision_static": 0.65,
                         "offroad": 0.65}
    assert infraction_score([]) == 1.0
    assert infraction_score(["collision_vehicle", "offroad"]) == pytest.approx(0.60 * 0.65)


@pytest.mark.parametrize("kind,penalty", [("vru", 0.5), ("vehicle", 0.6), ("static", 0.65)])
def test_collision_penalty_and_ds_is_rc_times_is(kind, penalty):
    sc = _straight()
    for x in np.arange(0.5, 20.5, 0.5):
        sc.update(np.array([x, 0.2]), 5.0, 0.1, offroad=False)
    sc.collide(kind, speed=5.0)
    assert sc.status == "crashed" and sc.done
    assert sc.rc == pytest.approx(40.0, abs=0.5)
    assert sc.infraction_score == pytest.approx(penalty)
    assert sc.ds == pytest.approx(driving_score(sc.rc, sc.infraction_score))
    assert sc.ds == pytest.approx(sc.rc * penalty)


def test_arrival_gives_full_rc():
    sc = _straight(10.0)
    for x in np.arange(0.5, 10.5, 0.5):
        sc.update(np.array([x, 0.0]), 5.0, 0.1, offroad=False)
    assert sc.status == "arrived" and sc.rc == 100.0 and sc.ds == 100.0


def test_offroad_counts_once_per_excursion():
    sc = _straight()
    flags = [False, True, True, False, True, False]
    for i, f in enumerate(flags):
        sc.update(np.array([1.0 + i, 0.0]), 5.0, 0.1, offroad=f)
    assert sc.count("offroad") == 2
    assert sc.infraction_score == pytest.approx(0.65**2)


def test_blocked_ends_route():
    sc = _straight()
    sc.update(np.array([5.0, 0.0]), 5.0, 0.1, offroad=False)
    for _ in range(19):
        sc.update(np.array([5.0, 0.0]), 0.0, 0.1, offroad=False)
        assert not sc.done
    sc.update(np.array([5.0, 0.0]), 0.0, 0.1, offroad=False)
    assert sc.status == "blocked"


def test_route_deviation_ends_route():
    sc = _straight()
    sc.update(np.array([5.0, 2.0]), 5.0, 0.1, offroad=False)
    assert not sc.done
    sc.update(np.array([6.0, 3.5]), 5.0, 0.1, offroad=False)
    assert sc.status == "deviated"


def test_timeout_ends_route_and_keeps_partial_rc():
    sc = _straight()
    sc.update(np.array([10.0, 0.0]), 5.0, 0.1, offroad=False)
    sc.timeout()
    assert sc.status == "timeout" and sc.rc == pytest.approx(20.0, abs=0.5)


def test_aggregate_is_mean_of_each_not_product_of_means():
    routes = [{"ds": 100.0, "rc": 100.0, "is": 1.0}, {"ds": 10.0, "rc": 20.0, "is": 0.5}]
    agg = aggregate(routes)
    assert agg == {"ds": 55.0, "rc": 60.0, "is": 0.75}
    assert agg["ds"] != agg["rc"] * agg["is"]


def test_env_episode_return_is_ds_over_100():
    from d2p_rl.envs import POLICIES, parallel_env

    env = parallel_env(n_vehicles=2, scenario="any")
    obs, _ = env.reset(seed=2)
    ret = dict.fromkeys(env.vehicle_agents, 0.0)
    policy = POLICIES["route"]()
    while env.agents:
        obs, rew, _, _, infos = env.step(policy.act(env, obs))
        for a in ret:
            ret[a] += rew.get(a, 0.0)
    for a in ret:
        assert ret[a] == pytest.approx(env.vehicles[a].score.ds / 100.0, abs=1e-9)


def test_time_counts_only_while_the_route_runs():
    sc = _straight()
    for x in np.arange(0.5, 5.5, 0.5):  # 10 steps of 0.1 s at 5 m/s
        sc.update(np.array([x, 0.0]), 5.0, 0.1, offroad=False)
    sc.collide("vehicle", speed=5.0)
    sc.update(np.array([6.0, 0.0]), 5.0, 0.1, offroad=False)  # after the crash: no more time or distance
    assert sc.time_s == pytest.approx(1.0) and sc.distance_driven == pytest.approx(5.0)
