"""History alignment of the late merge (``LateFusionConfig.align_history``, ``warp.pose_in_frame``, the
``past_poses`` observation): each RSU history frame is warped into the ego frame of its own step, as each ego
history frame is drawn."""

import numpy as np
import pytest
import torch

from d2p_rl import spaces
from d2p_rl.config import merge_config, to_dict
from d2p_rl.envs import POLICIES, parallel_env
from d2p_rl.envs.world import pose_of
from d2p_rl.geometry import poses_in_frame, relative_pose
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.bench import random_observation
from d2p_rl.model.config import PlannerConfig
from d2p_rl.model.fusion import ObjectMerge, rsu_link
from d2p_rl.model.warp import pose_in_frame

T = spaces.T_HIST


def _merge(*overlays: str) -> ObjectMerge:
    return ObjectMerge(load_planner_config("tiny", "d2p_late", *overlays))


def test_pose_in_frame_is_the_rsus_pose_in_an_older_ego_frame():
    """With world poses of the RSU, the ego now and the ego k steps ago: the RSU's pose in the ego frame now
    (``rsu_pose``) put into the old ego frame as seen from now (``past_poses[k]``) is the RSU's pose in the old ego
    frame, computed directly from the world poses (``geometry.relative_pose``)."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        rsu, now, old = (np.array([*rng.normal(0, 30, 2), rng.uniform(-np.pi, np.pi)]) for _ in range(3))
        rsu_pose = torch.tensor(relative_pose(rsu, now))
        motion = torch.tensor(relative_pose(old, now))
        got = pose_in_frame(rsu_pose, motion)
        want = relative_pose(rsu, old)
        np.testing.assert_allclose(got[:2].numpy(), want[:2], atol=1e-9)
        assert np.cos(got[2].item() - want[2]) == pytest.approx(1.0, abs=1e-12)  # the yaw is not wrapped
    p = torch.randn(4, 3)
    assert torch.equal(pose_in_frame(p, torch.zeros(4, 3)), p)  # no motion: the pose itself, bit for bit


def test_poses_in_frame_matches_relative_pose_and_is_alike_at_every_batch_size():
    """The env computes ``past_poses`` for one vehicle and the dataset loader for a whole batch: the same values,
    bit for bit, and each is ``relative_pose``."""
    rng = np.random.default_rng(1)
    poses, frames = rng.normal(0, 20, (33, T, 3)), rng.normal(0, 20, (33, 3))
    batched = poses_in_frame(poses, frames)
    single = np.stack([poses_in_frame(poses[b], frames[b]) for b in range(33)])
    assert np.array_equal(batched.astype(np.float32), single.astype(np.float32))
    ref = np.array([[relative_pose(poses[b, k], frames[b]) for k in range(T)] for b in range(33)])
    np.testing.assert_allclose(batched, ref, atol=1e-9)


def test_zero_motion_merges_as_the_plain_merge_and_a_shared_message_as_copies():
    """A vehicle standing still through its history: the aligned merge is the plain merge, bit for bit. Without the
    latency shift (which copies a shared message per receiver first), one message shared by every vehicle
    (B_r = 1) merges as per-vehicle copies of it, each frame at its own pose."""
    obs = random_observation(4, generator=torch.Generator().manual_seed(0), rsu_valid=1.0)
    valid, pose = rsu_link(obs)
    plain, aligned = _merge(), _merge("late_align")
    road = plain.encode(obs["rsu_bev"])
    age = obs["rsu_age"].reshape(4)
    still = torch.zeros(4, T, 3)
    assert torch.equal(aligned(obs["bev"], road, valid, pose, age, still), plain(obs["bev"], road, valid, pose, age))
    shared = road[:1]  # (1, T, n, H, W)
    out = aligned(obs["bev"], shared, valid, pose, age, obs["past_poses"])
    assert torch.equal(out, aligned(obs["bev"], shared.repeat(4, 1, 1, 1, 1), valid, pose, age, obs["past_poses"]))
    assert not torch.equal(out, plain(obs["bev"], shared, valid, pose, age))


def test_each_history_frame_is_the_plain_merge_with_its_own_pose():
    """Frame k of the aligned merge equals the plain merge of frame k alone warped with ``pose_in_frame(rsu_pose,
    past_poses[:, k])``, for every frame, a missing message and a message shared by every vehicle included;
    the moving frames differ from the plain merge's."""
    B = 4
    obs = random_observation(B, generator=torch.Generator().manual_seed(1), rsu_valid=1.0)
    obs["rsu_valid"][2] = 0.0
    valid, pose = rsu_link(obs)
    plain, aligned = _merge("late_sync"), _merge("late_sync", "late_align")
    age = obs["rsu_age"].reshape(B)
    for road in (plain.encode(obs["rsu_bev"]), plain.encode(obs["rsu_bev"][:1])):
        out = aligned(obs["bev"], road, valid, pose, age, obs["past_poses"])
        ref = plain(obs["bev"], road, valid, pose, age)
        full = road.expand(B, *road.shape[1:])
        for k in range(T):
            frame_pose = pose_in_frame(pose, obs["past_poses"][:, k])  # (B, 3)
            # the plain merge of the whole history at frame k's pose; its frame k is what alignment gives there
            at_k = plain(obs["bev"], full, valid, frame_pose, age)
            assert torch.equal(out[:, k], at_k[:, k]), k
        assert torch.equal(out[:, -1], ref[:, -1])  # the current frame: past_poses[:, -1] is zero
        assert not torch.equal(out[:, 0], ref[:, 0])  # the oldest frame moved with the ego
        assert torch.equal(out[2], ref[2])  # no message: nothing of the RSU in either


def test_align_history_needs_past_poses_and_the_merge():
    obs = random_observation(2, generator=torch.Generator().manual_seed(2), rsu_valid=1.0)
    valid, pose = rsu_link(obs)
    aligned = _merge("late_align")
    with pytest.raises(ValueError, match="past_poses"):
        aligned(obs["bev"], aligned.encode(obs["rsu_bev"]), valid, pose, obs["rsu_age"].reshape(2))
    planner = build_planner(load_planner_config("tiny", "d2p_late", "late_align"))
    with pytest.raises(ValueError, match="no 'past_poses'"):
        planner({k: v for k, v in obs.items() if k != "past_poses"})
    with pytest.raises(ValueError, match=r"late\.align_history.*fusion = '(none|planning)'"):
        load_planner_config("tiny", "late_align")
    assert PlannerConfig().late.align_history is False
    old = to_dict(load_planner_config("default", "d2p_late", "ego_aux", "late_sync"))
    del old["late"]["align_history"]  # a model_config saved before the switch existed
    assert merge_config(PlannerConfig, old).late.align_history is False


def test_the_aligned_planner_reads_past_poses_and_trains_under_autocast():
    """The recipe's model with alignment (tiny size): a bf16 forward and backward give finite gradients, and the
    plan follows ``past_poses`` (a planner without alignment ignores it; standing still, the two plan alike)."""
    torch.manual_seed(0)
    planner = build_planner(load_planner_config("tiny", "d2p_late", "ego_aux", "late_sync", "late_align"))
    torch.manual_seed(0)
    plain = build_planner(load_planner_config("tiny", "d2p_late", "ego_aux", "late_sync"))
    obs = random_observation(3, generator=torch.Generator().manual_seed(4), rsu_valid=1.0)
    still = {**obs, "past_poses": torch.zeros_like(obs["past_poses"])}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, ref, ref_still = planner(obs), plain(obs), plain(still)
        out_still = planner(still)
    out.waypoints.float().abs().mean().backward()
    grads = [p.grad for p in planner.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert not torch.equal(out.waypoints, ref.waypoints)  # the older frames moved (the current one did not)
    assert torch.equal(ref.waypoints, ref_still.waypoints) and torch.equal(out_still.waypoints, ref_still.waypoints)


def test_env_past_poses_is_the_vehicles_past_poses_and_aligns_the_rsu_pose():
    """In the env: ``past_poses[k]`` is the vehicle's pose k frames back in its current frame (all zero at the
    first step, whose history repeats the first frame), and, without pose noise, the RSU's pose put into that
    frame is the ``rsu_pose`` the vehicle observed then."""
    env = parallel_env(n_vehicles=2, scenario="dense_traffic", channel={"latency_ms": 200, "pose_noise": 0.0},
                       intent="none")
    obs, _ = env.reset(seed=3)
    policy = POLICIES["route"]()
    assert env.observation_space("vehicle_0")["past_poses"].shape == (T, 3)
    np.testing.assert_array_equal(obs["vehicle_0"]["past_poses"], np.zeros((T, 3), np.float32))
    poses, seen = [pose_of(env.vehicles["vehicle_0"].ego)], [obs["vehicle_0"]["rsu_pose"]]
    checked = 0
    for _ in range(12):
        obs, *_ = env.step(policy.act(env, obs))
        if "vehicle_0" not in obs:
            break
        o = obs["vehicle_0"]
        poses.append(pose_of(env.vehicles["vehicle_0"].ego))
        seen.append(o["rsu_pose"])
        assert o["past_poses"].dtype == np.float32 and env.observation_space("vehicle_0")["past_poses"].contains(
            o["past_poses"])
        np.testing.assert_array_equal(o["past_poses"][-1], np.zeros(3, np.float32))
        for k in range(T - 1):
            back = max(len(poses) - T + k, 0)  # the step of history frame k (the first step repeated before it)
            np.testing.assert_allclose(o["past_poses"][k], relative_pose(poses[back], poses[-1]), atol=1e-4)
            aligned = pose_in_frame(torch.from_numpy(o["rsu_pose"]).double(), torch.from_numpy(o["past_poses"][k]))
            np.testing.assert_allclose(aligned[:2].numpy(), seen[back][:2], atol=1e-3)
            assert np.cos(aligned[2].item() - seen[back][2]) == pytest.approx(1.0, abs=1e-6)
            checked += 1
    assert checked >= 20
    assert np.abs(poses[-1][0] - poses[0][0]) + np.abs(poses[-1][1] - poses[0][1]) > 2.0  # the vehicle did move
