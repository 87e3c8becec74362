"""Training augmentations: seeded masks, the RSU window in the ego grid, the ego blackout and its use in training."""

import math

import numpy as np
import pytest
import torch

from d2p_rl import spaces as S
from d2p_rl.config import ConfigError, merge_config
from d2p_rl.imitation.augment import (
    EGO_BLACKOUT_STREAM,
    RSU_DROPOUT_STREAM,
    augment_mask,
    black_out,
    footprint,
)
from d2p_rl.imitation.dataset import ExpertDataset, collate
from d2p_rl.imitation.train import ImitateConfig, Objective, imitate
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.warp import PoseWarp


def test_augment_mask_is_seeded_per_step_and_stream():
    m = augment_mask(20000, 0.2, seed=0, step=5, stream=RSU_DROPOUT_STREAM)
    assert m.dtype == bool and abs(m.mean() - 0.2) < 0.01
    assert np.array_equal(m, augment_mask(20000, 0.2, seed=0, step=5, stream=RSU_DROPOUT_STREAM))
    assert not np.array_equal(m, augment_mask(20000, 0.2, seed=0, step=6, stream=RSU_DROPOUT_STREAM))
    # the two augmentations draw independently: about p^2 of the samples get both
    both = m & augment_mask(20000, 0.2, seed=0, step=5, stream=EGO_BLACKOUT_STREAM)
    assert abs(both.mean() - 0.04) < 0.006
    assert not augment_mask(100, 0.0, seed=0, step=0, stream=EGO_BLACKOUT_STREAM).any()


def test_footprint_of_the_rsu_at_the_ego_origin():
    """RSU window x, y in [-32, 32] m; ego grid x in [-12, 36] m (row r at 36 - (r + 0.5) 0.75), y in [-24, 24]:
    the rows whose centre lies beyond x = 32 m (r <= 4) are outside, everything else inside."""
    fp = footprint(torch.zeros(1, 3))[0]  # (H, W)
    assert fp.shape == S.EGO_GRID.shape
    assert not fp[:5].any() and fp[5:].all()
    # the RSU 40 m ahead, turned by 90 degrees: its window covers x in [8, 72] m, y in [-32, 32]
    fp = footprint(torch.tensor([[40.0, 0.0, math.pi / 2]]))[0]
    x = S.EGO_GRID.x_max - (torch.arange(S.EGO_GRID.height) + 0.5) * S.EGO_GRID.res  # (H,) row centres [m]
    assert torch.equal(fp, (x >= 8.0)[:, None].expand_as(fp))


def test_footprint_equals_where_the_rsu_warp_reads_inside_its_window():
    """Parity with the planner's own warp: nearest-neighbour warping of a map of ones is 1 exactly on the cells
    whose centre falls inside the RSU window."""
    g = torch.Generator().manual_seed(0)
    pose = torch.cat([torch.rand(16, 2, generator=g) * 80 - 40, torch.rand(16, 1, generator=g) * 2 * math.pi], 1)
    warp = PoseWarp(S.RSU_GRID, S.EGO_GRID, "nearest")
    ones = torch.ones(1, 1, *S.RSU_GRID.shape)
    expected = warp(ones, pose, S.EGO_GRID.shape)[:, 0] > 0.5  # (B, H, W)
    fp = footprint(pose)
    assert fp.any() and (~fp).any()
    assert (fp != expected).float().mean() < 1e-3  # cells exactly on the window edge may round either way


def test_black_out_hides_road_users_inside_the_region_only():
    g = torch.Generator().manual_seed(1)
    B, T, C, (H, W) = 3, S.T_HIST, len(S.EGO_CHANNELS), S.EGO_GRID.shape
    bev = torch.randint(0, 256, (B, T, C, H, W), generator=g, dtype=torch.uint8)
    region = torch.rand(B, H, W, generator=g) < 0.4
    out = black_out(bev, region)
    inside = region[:, None].expand(B, T, H, W)
    for name in S.EGO_CHANNELS:
        c = S.EGO_CHANNELS.index(name)
        assert torch.equal(out[:, :, c][~inside], bev[:, :, c][~inside]), name  # outside: untouched
        value = {"vehicles": 0, "vrus": 0, "visibility": 0, "vx": 128, "vy": 128}.get(name)
        if value is None:  # static layers: untouched inside as well
            assert torch.equal(out[:, :, c], bev[:, :, c]), name
        else:
            assert (out[:, :, c][inside] == value).all(), name
    assert not torch.equal(out, bev) and bev.dtype == out.dtype == torch.uint8


def test_objective_blacks_out_the_hit_samples_whose_rsu_is_valid(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    batch["rsu_valid"] = torch.ones_like(batch["rsu_valid"])
    batch["rsu_pose"] = torch.tensor([[10.0, 2.0, 0.3]] * 6)
    torch.manual_seed(0)
    planner = build_planner(load_planner_config("tiny")).eval()
    seen = []
    planner.register_forward_pre_hook(lambda module, args: seen.append(args[0]["bev"].clone()))
    obj = Objective(planner, ImitateConfig().loss, torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3})
    drop = torch.tensor([False, False, True, False, False, True])
    blind = torch.tensor([True, False, True, True, False, False])  # sample 2: dropped, so left alone
    hit = blind & ~drop
    with torch.no_grad():
        _, _, out = obj(batch, 0.0, drop, blind)
        obs = {k: batch[k] for k in S.VEHICLE_OBS_KEYS}
        obs["rsu_valid"] = obs["rsu_valid"].masked_fill(drop[:, None], 0)
        obs["bev"] = torch.where(hit[:, None, None, None, None], black_out(obs["bev"], footprint(obs["rsu_pose"])),
                                 obs["bev"])
        ref = planner(obs)
    assert torch.equal(seen[0], obs["bev"])  # the planner saw exactly the blacked-out rasters of the hit samples
    assert torch.equal(seen[0][~hit], batch["bev"][~hit]) and not torch.equal(seen[0][hit], batch["bev"][hit])
    torch.testing.assert_close(out.waypoints, ref.waypoints, rtol=1e-5, atol=1e-5)
    assert torch.equal(batch["bev"], collate([ds[i] for i in range(6)])["bev"])  # the batch itself is not changed


def test_ego_blackout_needs_a_road_stream(data, tmp_path):
    cfg = merge_config(ImitateConfig, {"model": ["tiny", "single"], "ego_blackout": 0.2, "epochs": 1,
                                       "eval_benchmark": ""})
    with pytest.raises(ConfigError, match="ego_blackout.*fusion='none'"):
        imitate(cfg, out=tmp_path, data=data)
