"""Intent sharing (env.intent): the connected vehicles' routes or plans relayed in the RSU frame's `intents` layer."""

import json

import numpy as np
import pytest

from d2p_rl import spaces as S
from d2p_rl.envs import POLICIES, parallel_env
from d2p_rl.envs.channel import V2XChannel
from d2p_rl.envs.config import ChannelConfig
from d2p_rl.envs.core import RSU_POSE
from d2p_rl.envs.raster import band_values
from d2p_rl.imitation.dataset import FORMAT, FORMAT_VERSION, load_manifest

INTENTS = S.RSU_CHANNELS.index("intents")


def test_band_fades_from_near_to_far_along_the_polyline():
    plan = np.stack([np.arange(11.0), np.zeros(11)], axis=1)  # 10 m straight ahead in 10 steps
    points = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0], [5.0, 0.3], [5.0, 0.5], [-0.3, 0.0], [12.0, 0.0]])
    v = band_values(points, plan, half_width=0.4)
    near, far = S.INTENT_NEAR, S.INTENT_FAR
    mid = round(near - 0.5 * (near - far))
    assert v.tolist() == [near, far, mid, mid, 0, near, 0]
    # a pixel the vehicle passes twice takes the earlier time: 1 m from (9, 0), 0.9 of the way along
    assert band_values(np.array([[10.0, 0.0]]), plan, 1.0)[0] == round(near - 0.9 * (near - far))
    standing = band_values(points, np.zeros((11, 2)), half_width=0.4)  # a stopped car: a disc
    assert standing.tolist() == [near, 0, 0, 0, 0, near, 0]


def _drive(intent: str, steps: int = 8):
    env = parallel_env(n_vehicles=3, scenario="unprotected_left", intent=intent,
                       channel=ChannelConfig(latency_ms=0, packet_loss=0.0))
    obs, _ = env.reset(seed=5)
    policy = POLICIES["expert"]()
    policy.reset(env)
    for _ in range(steps):
        obs, *_ = env.step(policy.act(env, obs))
    return env, obs


@pytest.mark.parametrize("intent", ["plan", "route"])
def test_each_vehicle_receives_the_others_intents_and_never_its_own(intent):
    env, obs = _drive(intent)
    live = [a for a in env.vehicle_agents if a in obs]
    assert len(live) == 3
    polylines = [env._intent(env.vehicles[a]) for a in live]
    for a, p in zip(live, polylines):
        v = env.vehicles[a]
        if intent == "plan":  # where it planned from (a step ago), then its waypoints
            np.testing.assert_array_equal(p, v.plan_world)
        else:  # from where it is, the next intent_horizon metres of its route
            np.testing.assert_allclose(p[0], v.ego.position)
            np.testing.assert_allclose(p[-1], v.route.point_at(v.score.progress + env.config.intent_horizon))
    drawn = env.rasterizer.intent_layers(RSU_POSE, polylines, 1.0)  # (3, H, W)
    assert all(layer.any() for layer in drawn)
    np.testing.assert_array_equal(obs["rsu_0"]["bev"][-1, INTENTS], drawn.max(axis=0))  # the RSU sees them all
    for i, a in enumerate(live):
        got = obs[a]["rsu_bev"][-1, INTENTS]
        others = np.delete(drawn, i, axis=0).max(axis=0)
        np.testing.assert_array_equal(got, others)
        only_own = (drawn[i] > 0) & (others == 0)
        assert only_own.any() and not got[only_own].any()
        rest = [c for c in range(len(S.RSU_CHANNELS)) if c != INTENTS]  # the rest of the frame is the RSU's
        np.testing.assert_array_equal(obs[a]["rsu_bev"][-1, rest], obs["rsu_0"]["bev"][-1, rest])


def test_intent_none_leaves_the_layer_empty():
    env, obs = _drive("none")
    assert not obs["rsu_0"]["bev"][:, INTENTS].any()
    assert not any(obs[a]["rsu_bev"][:, INTENTS].any() for a in env.vehicle_agents if a in obs)


def test_intent_settings_are_checked():
    with pytest.raises(ValueError, match=r"env.intent.*none.*plan.*route"):
        parallel_env(intent="wishes")
    with pytest.raises(ValueError, match="env.intent_width"):
        parallel_env(intent_width=0.0)
    with pytest.raises(ValueError, match="env.intent_horizon"):
        parallel_env(intent_horizon=0.0)


def test_a_receivers_copy_is_masked_and_delivered_like_the_frame():
    shape = (len(S.RSU_CHANNELS), *S.RSU_GRID.shape)
    chan = V2XChannel(ChannelConfig(), ["a", "b"], shape, 2, S.RSU_MASK_GRID, np.random.default_rng(0))
    frame, copy = np.full(shape, 7, np.uint8), np.full(shape, 9, np.uint8)
    mask = np.zeros((S.RSU_MASK_GRID,) * 2, np.float32)
    mask[0, 0] = 1.0
    nbytes = chan.broadcast(0, frame, mask, {"b": copy})
    assert nbytes == chan.cell_bytes  # one cell, counted once whatever the copies
    for r in ("a", "b"):
        chan.deliver(0, r, 0.0)
    cell = S.RSU_GRID.shape[0] // S.RSU_MASK_GRID
    got_a, got_b = chan.stacked("a")[-1], chan.stacked("b")[-1]
    assert (got_a[:, :cell, :cell] == 7).all() and (got_b[:, :cell, :cell] == 9).all()
    assert got_a.sum() == 7 * got_a[:, :cell, :cell].size and got_b.sum() == 9 * got_b[:, :cell, :cell].size


def test_a_dataset_drawn_with_other_channels_is_refused(tmp_path):
    old = [len(S.RSU_CHANNELS) - 1, *S.RSU_GRID.shape]
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION,
                "schema": {"frames": {"rsu_bev": ["uint8", old]}}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"rsu_bev frames are .*collect the dataset again"):
        load_manifest(tmp_path)


def test_with_route_priority_each_band_is_dimmed_like_its_route_band():
    env = parallel_env(n_vehicles=3, scenario="unprotected_left", route_priority=1.0, intent="route",
                       channel=ChannelConfig(latency_ms=0, packet_loss=0.0))
    obs, _ = env.reset(seed=5)
    values = [env.vehicles[a].route_raster.value for a in env.vehicle_agents]
    assert len(set(values)) > 1  # the three approaches do not share one right of way
    polylines = [env._intent(env.vehicles[a]) for a in env.vehicle_agents]
    full = env.rasterizer.intent_layers(RSU_POSE, polylines, 1.0)
    drawn = env.rasterizer.intent_layers(RSU_POSE, polylines, 1.0, [v / 255 for v in values])
    assert all(layer.any() for layer in drawn)
    np.testing.assert_array_equal(drawn, np.rint(full * np.array(values)[:, None, None] / 255).astype(np.uint8))
    np.testing.assert_array_equal(obs["rsu_0"]["bev"][-1, INTENTS], drawn.max(axis=0))
