"""The expert's conflict forecasts, chosen by name (``ExpertConfig.forecast``): along each road user's route
(privileged) or along its current velocity (observable: ``expert_cv``)."""

import numpy as np
import pytest

from d2p_rl.envs import expert as E
from d2p_rl.envs import parallel_env
from d2p_rl.envs.policies import POLICIES
from d2p_rl.envs.world import VulnerableRoadUser

TIMES = np.arange(0.0, 4.0 + 1e-9, 0.2)


def _env(scenario: str = "dense_traffic", seed: int = 1):
    env = parallel_env(n_vehicles=3, scenario=scenario)
    obs, _ = env.reset(seed=seed)
    policy = POLICIES["route"]()
    for _ in range(10):  # let traffic and VRUs get moving
        obs, *_ = env.step(policy.act(env, obs))
    return env


def test_velocity_forecast_extrapolates_the_current_velocity():
    env = _env()
    others = env.world.road.vehicles
    assert any(np.linalg.norm(o.velocity) > 1.0 for o in others)
    for o in others:
        f = E.velocity_forecast(env, o, TIMES, None)
        assert f.shape == (len(TIMES), 2)
        np.testing.assert_allclose(f, o.position + TIMES[:, None] * o.velocity)


def test_route_forecast_follows_a_connected_vehicles_route_and_a_vrus_path():
    env = _env("vru_emerging", seed=3)
    name = "vehicle_1"
    w = env.vehicles[name]
    speed = max(float(w.ego.speed), 0.0)
    np.testing.assert_allclose(E.route_forecast(env, w.ego, TIMES, name),
                               w.route.points_at(w.score.position_s + speed * TIMES))
    vrus = [o for o in env.world.road.vehicles if isinstance(o, VulnerableRoadUser)]
    assert vrus
    for o in vrus:
        f = E.route_forecast(env, o, TIMES, None)
        np.testing.assert_allclose(f[0], o._pose_at(min(o.s, o.path_length))[0])
        steps = np.linalg.norm(np.diff(f, axis=0), axis=1)
        assert np.all(steps <= max(float(o.speed), 0.0) * 0.2 + 1e-6)  # never faster than it walks


def test_the_forecast_is_picked_by_name(monkeypatch):
    """``expert_cv`` plans with the velocity forecast only, ``expert`` with the route forecast only."""
    env = _env()
    calls = {"route": 0, "velocity": 0}

    def spy(kind):
        real = E.FORECASTS[kind]

        def f(*args):
            calls[kind] += 1
            return real(*args)
        return f

    monkeypatch.setitem(E.FORECASTS, "route", spy("route"))
    monkeypatch.setitem(E.FORECASTS, "velocity", spy("velocity"))
    cv = POLICIES["expert_cv"]()
    assert cv.cfg.forecast == "velocity"
    cv.act(env, {})
    assert calls["velocity"] > 0 and calls["route"] == 0
    calls["velocity"] = 0
    POLICIES["expert"]().act(env, {})
    assert calls["route"] > 0 and calls["velocity"] == 0


def test_an_unknown_forecast_is_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"expert\.forecast.*route, velocity"):
        E.ExpertConfig(forecast="constant")
