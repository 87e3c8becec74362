"""The late merge (``fusion.ObjectMerge``) gathers the uint8 RSU layers at the pixels ``grid_sample``'s nearest
warp reads, merges on uint8 and rotates only the RSU-only velocities: it must equal the float merge it replaced
(warp the float layers with ``grid_sample``, merge densely) bit for bit."""

import math

import pytest
import torch
import torch.nn.functional as F

from d2p_rl import spaces
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.bench import random_observation
from d2p_rl.model.config import LateFusionConfig
from d2p_rl.model.encoder import raster_to_float
from d2p_rl.model.fusion import VELOCITY_ZERO, rsu_link
from d2p_rl.model.warp import PoseWarp, nearest_source_index


def _poses(B: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(B, 3, generator=g) * torch.tensor([12.0, 12.0, math.pi])
    pose[0] = 0.0  # identity: every ego cell on a pixel centre of the RSU grid's
    pose[1] = torch.tensor([0.5, -0.5, math.pi / 2])  # exact half-pixel offsets, a right angle
    return pose


def _grid_sample(x: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """The reference: ``PoseWarp``'s nearest warp of float maps (B, C, h, w) into the ego grid (the old merge's)."""
    return PoseWarp(spaces.RSU_GRID, spaces.EGO_GRID, "nearest")(x, pose, spaces.EGO_GRID.shape)


def _reference_merge(merge, bev, rsu_bev, valid, pose):
    """The float merge of sessions 11-42, written out: warp the float object + velocity layers, max the objects,
    rotate the RSU's velocities and take them where only the RSU sees an object."""
    road = raster_to_float(rsu_bev.index_select(2, merge.rsu_index), channels_last=False)  # (B_r, T, n, h, w)
    merged = raster_to_float(bev)
    B, T, C, H, W = merged.shape
    Br, _, n, Hr, Wr = road.shape
    warped = _grid_sample(road.reshape(Br, T * n, Hr, Wr).expand(B, T * n, Hr, Wr), pose).reshape(B, T, n, H, W)
    warped.masked_fill_(~valid.reshape(B, 1, 1, 1, 1), 0.0)
    if merge.self_mask is not None:
        warped[:, :, : merge.n_obj].masked_fill_(merge.self_mask, 0.0)
    obj_r, vel_r = warped[:, :, : merge.n_obj], warped[:, :, merge.n_obj :] - VELOCITY_ZERO
    c, s = torch.cos(pose[:, 2]).reshape(B, 1, 1, 1), torch.sin(pose[:, 2]).reshape(B, 1, 1, 1)
    vx, vy = c * vel_r[:, :, 0] - s * vel_r[:, :, 1], s * vel_r[:, :, 0] + c * vel_r[:, :, 1]
    vel_r = torch.stack([vx, vy], dim=2) + VELOCITY_ZERO
    obj_e = merged.index_select(2, merge.obj_index)
    rsu_only = (obj_r.amax(2, keepdim=True) > 0.5) & (obj_e.amax(2, keepdim=True) <= 0.5)
    vel = torch.where(rsu_only, vel_r, merged.index_select(2, merge.vel_index))
    merged.index_copy_(2, merge.obj_index, torch.maximum(obj_e, obj_r))
    return merged.index_copy_(2, merge.vel_index, vel)


def _sparse(obs: dict, seed: int) -> dict:
    """Rasters as the env draws them: mostly empty object layers, velocities at 128 (v = 0) elsewhere."""
    g = torch.Generator().manual_seed(seed)
    for key, names in (("bev", spaces.EGO_CHANNELS), ("rsu_bev", spaces.RSU_CHANNELS)):
        x = obs[key]
        for ch in ("vehicles", "vrus"):
            k = names.index(ch)
            x[:, :, k] = torch.where(torch.rand(x[:, :, k].shape, generator=g) < 0.03, 255, 0).to(torch.uint8)
        for ch in ("vx", "vy"):
            k = names.index(ch)
            x[:, :, k] = torch.where(x[:, :, names.index("vehicles")] > 0, x[:, :, k], 128)
    return obs


def test_nearest_source_index_reads_the_pixels_grid_sample_reads():
    """Gathering float maps at the index equals ``grid_sample(mode="nearest")`` everywhere, the zero padding
    outside the RSU window included; an invalid row reads nothing."""
    B, (h, w) = 48, spaces.RSU_GRID.shape
    pose = _poses(B, 0)
    x = torch.rand(B, 3, h, w, generator=torch.Generator().manual_seed(1)) + 0.5  # no zeros of its own
    valid = torch.ones(B, dtype=torch.bool)
    valid[5] = False
    index = nearest_source_index(pose, valid, spaces.RSU_GRID, spaces.EGO_GRID)  # (B, H*W)
    flat = F.pad(x.reshape(B, 3, h * w), (0, 1))
    gathered = flat.gather(2, index[:, None].expand(B, 3, index.shape[1])).reshape(B, 3, *spaces.EGO_GRID.shape)
    expected = _grid_sample(x, pose)
    expected[5] = 0.0
    assert torch.equal(gathered, expected)
    assert (expected[2:] == 0).any() and (expected[2:] > 0).any()  # some poses reach outside the window


@pytest.mark.parametrize("names", [("d2p_late",), ("late_fusion",), ("d2p_late", "late_self")])
@pytest.mark.parametrize("layout", ["plain", "channels_last", "shared"])
@pytest.mark.parametrize("draw", ["random", "sparse"])
def test_the_uint8_merge_equals_the_float_merge_bit_for_bit(names, layout, draw):
    torch.manual_seed(0)
    merge = build_planner(load_planner_config("tiny", *names)).fusion.merge
    B = 12
    obs = random_observation(B, generator=torch.Generator().manual_seed(2))
    if draw == "sparse":
        obs = _sparse(obs, 3)
    obs["rsu_pose"] = _poses(B, 4)
    obs["rsu_valid"][3] = 0.0
    obs["rsu_pose"][3] = float("nan")  # a missing message's garbage pose must not reach the merge
    if layout == "channels_last":  # the in-RAM training frames' memory layout (imitation.dataset)
        obs = {k: v.movedim(-3, -1).contiguous().movedim(-1, -3) if v.dim() == 5 else v for k, v in obs.items()}
    rsu_bev = obs["rsu_bev"][:1] if layout == "shared" else obs["rsu_bev"]  # one message for every vehicle
    valid, pose = rsu_link(obs)
    out = merge(obs["bev"], merge.encode(rsu_bev), valid, pose, obs["rsu_age"].reshape(-1))
    ref = _reference_merge(merge, obs["bev"], rsu_bev, valid, pose)
    assert out.dtype == torch.float32 and out.shape == obs["bev"].shape
    assert torch.equal(out, ref)
    assert not torch.equal(out, raster_to_float(obs["bev"]))  # the RSU did add something
    torch.testing.assert_close(out[3], raster_to_float(obs["bev"][3]), rtol=0, atol=0)  # no message: the ego's own


def test_under_autocast_the_merge_is_bf16_and_reads_the_same_pixels():
    """bf16 where native (imitate's ``precision=auto``): the objects are exact (k / 255 rounded once), the
    rotated velocities within bf16 rounding, and the pixels read are fp32's (the index is computed in fp32)."""
    merge = build_planner(load_planner_config("tiny", "d2p_late")).fusion.merge
    obs = random_observation(3, generator=torch.Generator().manual_seed(5))
    valid, pose = rsu_link(obs)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = merge(obs["bev"], merge.encode(obs["rsu_bev"]), valid, pose, obs["rsu_age"].reshape(-1))
    ref = _reference_merge(merge, obs["bev"], obs["rsu_bev"], valid, pose)
    assert out.dtype == torch.bfloat16
    vel = list(merge.vel_index.tolist())
    objects = [k for k in range(ref.shape[2]) if k not in vel]
    assert torch.equal(out[:, :, objects], ref[:, :, objects].to(torch.bfloat16))
    torch.testing.assert_close(out.float(), ref, rtol=0, atol=8e-3)


def test_a_blending_warp_for_the_late_merge_is_refused():
    with pytest.raises(ValueError, match="LateFusionConfig.warp_mode = 'bilinear'; allowed values: 'nearest'"):
        LateFusionConfig(warp_mode="bilinear")
