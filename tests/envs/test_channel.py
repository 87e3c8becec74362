"""The V2X link: latency, loss, pose noise, transmit mask and byte counting."""

import math

import numpy as np
import pytest

from d2p_rl import spaces as S
from d2p_rl.envs import POLICIES, parallel_env
from d2p_rl.envs.channel import V2XChannel, apply_transmit_mask
from d2p_rl.envs.config import ChannelConfig


def _run(channel, steps=12, mask=None, seed=0):
    # no intents: each vehicle's copy of the frame would lack its own (tests/envs/test_intents.py)
    env = parallel_env(n_vehicles=2, scenario="dense_traffic", channel=channel, intent="none")
    obs, _ = env.reset(seed=seed)
    policy = POLICIES["route"]()
    own, got, infos_seq = [env.rsu_history[-1].copy()], [obs], []
    for _ in range(steps):
        actions = policy.act(env, obs)
        if mask is not None:
            actions["rsu_0"] = mask
        obs, _, _, _, infos = env.step(actions)
        own.append(apply_transmit_mask(env.rsu_history[-1], mask if mask is not None else
                                       np.ones((S.RSU_MASK_GRID,) * 2))[0])
        got.append(obs)
        infos_seq.append(infos)
        if "vehicle_0" not in env.agents:
            break
    return own, got, infos_seq


@pytest.mark.parametrize("k", [0, 1, 3])
def test_latency_delivers_frame_from_k_steps_earlier(k):
    own, got, _ = _run({"latency_ms": 200 * k})
    checked = 0
    for t in range(len(got)):
        o = got[t].get("vehicle_0")
        if o is None:
            continue
        if t < k:
            assert o["rsu_valid"][0] == 0.0  # nothing captured that long ago yet
            continue
        assert o["rsu_valid"][0] == 1.0
        np.testing.assert_array_equal(o["rsu_bev"][-1], own[t - k])
        assert o["rsu_age"][0] == pytest.approx(0.2 * k)
        checked += 1
    assert checked >= 5
    if k:  # the frames do change over time, so the check can fail
        assert any(not np.array_equal(own[t], own[t - k]) for t in range(k, len(own)))


def test_full_loss_never_delivers():
    _, got, infos = _run({"packet_loss": 1.0})
    for o in got:
        if "vehicle_0" in o:
            assert o["vehicle_0"]["rsu_valid"][0] == 0.0
            assert not o["vehicle_0"]["rsu_bev"].any()
    assert all(i["vehicle_0"]["comm_bytes"] == 0.0 for i in infos if "vehicle_0" in i)


def test_zero_mask_sends_nothing_and_counts_zero_bytes():
    zeros = np.zeros((S.RSU_MASK_GRID, S.RSU_MASK_GRID), np.float32)
    _, got, infos = _run({}, mask=zeros)
    for i in infos:
        assert i["rsu_0"]["comm_bytes"] == 0.0 and i["rsu_0"]["comm_rate"] == 0.0
    # half the cells: half the bytes of a full frame
    half = zeros.copy()
    half[:, : S.RSU_MASK_GRID // 2] = 1.0
    _, _, infos = _run({}, mask=half, steps=2)
    full_bytes = len(S.RSU_CHANNELS) * S.RSU_GRID.height * S.RSU_GRID.width
    assert infos[0]["rsu_0"]["comm_bytes"] == full_bytes / 2
    assert infos[0]["rsu_0"]["comm_rate"] == 0.5


def test_out_of_range_is_not_received():
    _, got, _ = _run({"comm_range": 1.0}, steps=3)
    assert all(o["vehicle_0"]["rsu_valid"][0] == 0.0 for o in got if "vehicle_0" in o)


def test_pose_noise_statistics():
    cfg = ChannelConfig(pose_noise=0.4)
    ch = V2XChannel(cfg, ["vehicle_0"], (7, 64, 64), 5, 8, np.random.default_rng(0))
    true = np.array([10.0, -3.0, 0.5])
    samples = np.array([ch.noisy_pose(true) for _ in range(20000)]) - true
    assert np.abs(samples.mean(axis=0)).max() < 0.02
    np.testing.assert_allclose(samples[:, :2].std(axis=0), 0.4, rtol=0.03)
    assert samples[:, 2].std() == pytest.approx(math.radians(0.4), rel=0.03)
    assert np.all(V2XChannel(ChannelConfig(), ["v"], (7, 64, 64), 5, 8,
                             np.random.default_rng(0)).noisy_pose(true) == true.astype(np.float32))


def test_transmit_mask_zeroes_exactly_the_unsent_cells():
    frame = np.full((2, 16, 16), 9, np.uint8)
    mask = np.zeros((4, 4))
    mask[1, 2] = 0.5  # threshold is inclusive
    mask[3, 0] = 0.49
    sent, n = apply_transmit_mask(frame, mask)
    assert n == 1
    assert sent[:, 4:8, 8:12].min() == 9 and sent.sum() == 9 * 2 * 16
