"""Training augmentations: seeded masks, the RSU window in the ego grid, the ego blackout, the ego shadow and their
use in training."""

import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from d2p_rl import spaces as S
from d2p_rl.config import ConfigError, merge_config
from d2p_rl.imitation.augment import (
    EGO_BLACKOUT_STREAM,
    EGO_SHADOW_STREAM,
    RSU_DROPOUT_STREAM,
    ShadowConfig,
    augment_mask,
    augment_pick,
    black_out,
    footprint,
    frame_footprints,
    shadow_regions,
)
from d2p_rl.imitation.dataset import ExpertDataset, collate
from d2p_rl.imitation.train import ImitateConfig, Objective, imitate
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.warp import PoseWarp, pose_in_frame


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


def _forward_motion(B: int, step: float) -> torch.Tensor:
    """(B, T, 3) ``past_poses`` of a vehicle driving straight ahead ``step`` metres per history frame: frame k's
    pose lies (T - 1 - k) steps behind the current one."""
    back = torch.arange(S.T_HIST - 1, -1, -1, dtype=torch.float32) * step  # (T,) [m]
    return torch.stack([-back, torch.zeros_like(back), torch.zeros_like(back)], -1).expand(B, -1, -1)


def test_frame_footprints_follow_the_vehicle_back_through_its_history():
    """The RSU at the ego origin: its window covers rows r >= 5 of the current frame (x <= 32 m). In a frame drawn
    6 m further back along the road the RSU lies at x = 6 m there, so its window (x in [-26, 38] m) covers the whole
    ego raster (rows to x = 36 m); the current frame's is ``footprint(rsu_pose)``."""
    past = _forward_motion(2, 1.5)  # frame 0 drawn 6 m back, frame 3 1.5 m back
    fp = frame_footprints(torch.zeros(2, 3), past)  # (B, T, H, W)
    assert fp.shape == (2, S.T_HIST, *S.EGO_GRID.shape)
    assert torch.equal(fp[:, -1], footprint(torch.zeros(2, 3)))
    x = S.EGO_GRID.x_max - (torch.arange(S.EGO_GRID.height) + 0.5) * S.EGO_GRID.res  # (H,) row centres [m]
    for k in range(S.T_HIST):
        reach = 32.0 + 1.5 * (S.T_HIST - 1 - k)  # [m] the window's far edge in frame k
        assert torch.equal(fp[0, k], (x <= reach)[:, None].expand_as(fp[0, k])), k
    # a turned vehicle: each cell centre of frame k, carried into the current frame with frame k's pose and from
    # there into the RSU frame, lies inside the RSU window (|x|, |y| <= 32 m) exactly where the footprint says
    g = torch.Generator().manual_seed(3)
    rsu = torch.cat([torch.rand(4, 2, generator=g) * 40 - 20, torch.rand(4, 1, generator=g) * 6], 1)  # (B, 3)
    past = torch.cat([torch.rand(4, S.T_HIST, 2, generator=g) * 8 - 8, torch.rand(4, S.T_HIST, 1, generator=g)], 2)
    past[:, -1] = 0
    fp = frame_footprints(rsu, past)  # (B, T, H, W)
    xy = torch.from_numpy(S.EGO_GRID.cell_centres())  # (H, W, 2) [m] in frame k
    rot = lambda a: torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)  # noqa: E731
    mismatch = 0.0
    for b in range(4):
        for k in range(S.T_HIST):
            x_k, y_k, yaw_k = past[b, k].double().tolist()
            now = xy @ rot(yaw_k).T + torch.tensor([x_k, y_k], dtype=torch.float64)  # (H, W, 2) current frame
            x_r, y_r, yaw_r = rsu[b].double().tolist()
            in_rsu = (now - torch.tensor([x_r, y_r], dtype=torch.float64)) @ rot(yaw_r)  # (H, W, 2) RSU frame
            inside = (in_rsu.abs() <= S.RSU_GRID.x_max).all(-1)  # (H, W)
            assert inside.any() and (~inside).any(), (b, k)
            mismatch = max(mismatch, (inside != fp[b, k]).double().mean().item())
    assert mismatch < 1e-3  # cells exactly on the window edge may round either way
    assert torch.equal(fp[:, 2], footprint(pose_in_frame(rsu, past[:, 2])))  # any leading shape, as per pose


def test_black_out_per_frame_regions_equal_each_frame_on_its_own():
    g = torch.Generator().manual_seed(2)
    B, T, C, (H, W) = 2, S.T_HIST, len(S.EGO_CHANNELS), S.EGO_GRID.shape
    bev = torch.randint(0, 256, (B, T, C, H, W), generator=g, dtype=torch.uint8)
    region = torch.rand(B, T, H, W, generator=g) < 0.4
    out = black_out(bev, region)
    for k in range(T):
        assert torch.equal(out[:, k:k + 1], black_out(bev[:, k:k + 1], region[:, k])), k
    assert torch.equal(black_out(bev, region[:, 0]), black_out(bev, region[:, :1].expand(B, T, H, W)))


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
    batch["past_poses"] = _forward_motion(6, 4.0).clone()  # the window moves back through the history frames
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
        ref_bev = obs["bev"].clone()
        for k in range(S.T_HIST):  # frame k is drawn 4 (T - 1 - k) m back: the RSU lies that much further ahead
            window = footprint(torch.tensor([[10.0 + 4.0 * (S.T_HIST - 1 - k), 2.0, 0.3]]).expand(6, 3))
            ref_bev[:, k:k + 1] = black_out(obs["bev"][:, k:k + 1], window)
        # not the current frame's window in every frame: the vehicle's older rasters keep what lay behind it
        assert not torch.equal(ref_bev[hit], black_out(obs["bev"], footprint(obs["rsu_pose"]))[hit])
        obs["bev"] = torch.where(hit[:, None, None, None, None], ref_bev, obs["bev"])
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


# ego shadow -------------------------------------------------------------------------------------------------
G = S.EGO_GRID
VEH, VRU = S.EGO_CHANNELS.index("vehicles"), S.EGO_CHANNELS.index("vrus")


def _cell(x: float, y: float) -> tuple[int, int]:
    """Row, column of the ego-grid cell holding frame point (x, y) [m]."""
    r, c = np.round(G.to_pixel(np.array([x, y]))).astype(int)
    return int(r), int(c)


def _scene(B: int = 1) -> torch.Tensor:
    """(B, T, C, H, W) rasters: a pedestrian 15 m ahead walking left over the history frames, a car box 12 m
    ahead-right, and a cyclist 2 m to the left (too near to shadow)."""
    T, C, (H, W) = S.T_HIST, len(S.EGO_CHANNELS), G.shape
    bev = torch.zeros(B, T, C, H, W, dtype=torch.uint8)
    for t in range(T):
        bev[:, t, VRU][(slice(None), *_cell(15.0, -1.0 + 0.5 * t))] = 255
        bev[:, t, VRU][(slice(None), *_cell(0.0, 2.0))] = 255
    r, c = _cell(12.0, -10.0)
    bev[:, :, VEH, r - 3:r + 3, c - 2:c + 2] = 255
    return bev


def _polar():
    xy = torch.from_numpy(G.cell_centres())  # (H, W, 2)
    return xy.norm(dim=-1), torch.atan2(xy[..., 1], xy[..., 0])


def test_shadow_hides_one_road_user_in_every_frame_and_what_lies_behind_it():
    bev = _scene(2)
    window = torch.ones(2, *G.shape, dtype=torch.bool)
    cfg = ShadowConfig(p=1.0)
    region = shadow_regions(bev, window, torch.tensor([0.1, 0.9]), cfg)  # (2, H, W)
    rng, bearing = _polar()
    ped = (bev[0, :, VRU] > 0).any(0) & (rng > cfg.min_range)  # the pedestrian's trail
    car = (bev[0, :, VEH] > 0).any(0)
    # the two candidates (the near cyclist is not one), one per pick, each hidden in every frame, the other not
    shadows = {"ped": ped, "car": car}
    got = [name for b in range(2) for name, m in shadows.items() if region[b][m].all()]
    assert sorted(got) == ["car", "ped"], got
    for b in range(2):
        other = car if got[b] == "ped" else ped
        assert not region[b][other].any()
        out = black_out(bev[b:b + 1], region[b:b + 1])[0]
        assert out[:, VRU if got[b] == "ped" else VEH][:, shadows[got[b]]].eq(0).all()  # gone in every frame
        # a wedge from the sensor: every cell farther out on a hidden cell's bearing is hidden, nothing nearer
        # than the road user minus the margin is
        r_min = rng[shadows[got[b]]].min()
        assert not region[b][rng < r_min - cfg.margin - 1e-6].any()
        far = region[b] & (rng > 25.0)
        assert far.any()
        phis = bearing[region[b] & (rng > r_min + 2.0)]
        lo, hi = phis.min(), phis.max()
        assert region[b][(rng > r_min + 2.0) & (bearing > lo + 0.02) & (bearing < hi - 0.02)].all()
    # the near cyclist is never a candidate, whatever the pick
    r, c = _cell(0.0, 2.0)
    assert not shadow_regions(bev, window, torch.tensor([0.0, 0.999]), cfg)[:, r, c].any()


def test_shadow_only_where_the_rsu_sees_and_the_sample_is_picked():
    bev = _scene(3)
    window = torch.ones(3, *G.shape, dtype=torch.bool)
    window[1] = False  # the RSU sees nothing of sample 1's raster: nothing to shadow
    region = shadow_regions(bev, window, torch.tensor([0.5, 0.5, float("nan")]), ShadowConfig(p=1.0))
    assert region[0].any() and not region[1].any() and not region[2].any()
    # a road user wider than max_half_angle (seen from the sensor) is no candidate
    narrow = ShadowConfig(p=1.0, max_half_angle=0.12)
    wide = shadow_regions(bev[:1], window[:1], torch.tensor([0.0]), narrow)
    ped = (bev[0, :, VRU] > 0).any(0) & (_polar()[0] > 3.0)
    assert wide[0][ped].all()  # the pedestrian (narrow) is the only candidate left; the car box is too wide
    assert not shadow_regions(bev[:1], window[:1], torch.tensor([0.0]), ShadowConfig(p=1.0, max_half_angle=0.0)).any()


def test_shadow_per_frame_window_counts_a_road_user_only_in_the_frames_it_covers():
    """A window per history frame: an object pixel is a candidate's where its own frame's window covers it. The
    same as the frame-wise masked rasters under an open window; a (B, H, W) window is that window in every frame."""
    g = torch.Generator().manual_seed(4)
    bev = _scene(4)
    window = torch.rand(4, S.T_HIST, *G.shape, generator=g) < 0.7  # (B, T, H, W)
    window[1] = False
    window[1, 0] = True  # sample 1: only the oldest frame's road users
    pick = torch.tensor([0.1, 0.1, 0.6, 0.9])  # sample 1: the pedestrian (candidates in raster order: it, the car)
    cfg = ShadowConfig(p=1.0)
    got = shadow_regions(bev, window, pick, cfg)
    masked = bev.clone()
    masked[:, :, [VEH, VRU]] *= window[:, :, None].to(torch.uint8)
    ref = shadow_regions(masked, torch.ones(4, *G.shape, dtype=torch.bool), pick, cfg)
    assert torch.equal(got, ref) and got[1].any()
    # the pedestrian walks left over the frames: with only frame 0 in the window its shadow covers its frame-0
    # position alone, narrower than the shadow of its whole trail under any frame's window
    trail = shadow_regions(bev[1:2], window[1:2].any(1), pick[1:2], cfg)[0]
    assert got[1].sum() < trail.sum() and not (got[1] & ~trail).any()
    flat = window[:, 2]
    assert torch.equal(shadow_regions(bev, flat, pick, cfg),
                       shadow_regions(bev, flat[:, None].expand(-1, S.T_HIST, -1, -1), pick, cfg))


@pytest.mark.parametrize("w", [1.0, 3.0, 100.0])
def test_shadow_picks_a_vru_in_proportion_to_its_weight(w):
    N = 200
    bev = _scene(N)
    window = torch.ones(N, *G.shape, dtype=torch.bool)
    region = shadow_regions(bev, window, torch.arange(N, dtype=torch.float64) / N, ShadowConfig(p=1.0, vru_weight=w))
    ped = (bev[0, :, VRU] > 0).any(0) & (_polar()[0] > 3.0)
    car = (bev[0, :, VEH] > 0).any(0)
    on_ped, on_car = region[:, ped].all(1), region[:, car].all(1)
    assert (on_ped ^ on_car).all()  # every sample hides exactly one of the two candidates
    assert abs(on_ped.sum().item() - N * w / (w + 1)) <= 1  # the pedestrian's share of the weight (to one pick)


def test_augment_pick_hits_the_mask_and_picks_uniformly():
    pick = augment_pick(20000, 0.4, seed=3, step=7, stream=EGO_SHADOW_STREAM)
    hit = np.isfinite(pick)
    assert np.array_equal(hit, augment_mask(20000, 0.4, seed=3, step=7, stream=EGO_SHADOW_STREAM))
    assert ((pick[hit] >= 0) & (pick[hit] < 1)).all()
    assert abs(pick[hit].mean() - 0.5) < 0.01 and abs((pick[hit] < 0.25).mean() - 0.25) < 0.015


def test_objective_shadows_the_picked_samples_whose_rsu_is_valid(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    batch["rsu_valid"] = torch.ones_like(batch["rsu_valid"])
    batch["rsu_pose"] = torch.zeros(6, 3)  # the RSU window covers the ego raster, rows 0-4 aside (x > 32 m) ...
    batch["past_poses"] = _forward_motion(6, 4.0).clone()  # ... and the whole raster in the older frames
    r, c = _cell(34.0, 6.0)  # a pedestrian only in the oldest frame, beyond the current window's x = 32 m
    batch["bev"][:, 0, VRU, r, c] = 255
    batch["bev"] = torch.maximum(batch["bev"], _scene(6))  # road users to shadow in every sample
    torch.manual_seed(0)
    planner = build_planner(load_planner_config("tiny")).eval()
    seen = []
    planner.register_forward_pre_hook(lambda module, args: seen.append(args[0]["bev"].clone()))
    cfg = ShadowConfig(p=0.5)
    obj = Objective(planner, ImitateConfig().loss, torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3}, shadow=cfg)
    drop = torch.tensor([False, True, False, False, False, False])
    pick = torch.tensor([0.2, 0.2, float("nan"), 0.7, float("nan"), 0.99])  # sample 1: RSU dropped, left alone
    with torch.no_grad():
        _, parts, _ = obj(batch, 0.0, drop, shadow_pick=pick)
    hit = torch.tensor([True, False, False, True, False, True])
    window = torch.stack([footprint(torch.tensor([[4.0 * (S.T_HIST - 1 - k), 0.0, 0.0]]).expand(6, 3))
                          for k in range(S.T_HIST)], 1)  # (B, T, H, W): frame k drawn 4 (T - 1 - k) m back
    expect = black_out(batch["bev"], shadow_regions(batch["bev"], window, pick.masked_fill(drop, float("nan")), cfg))
    assert torch.equal(seen[0], expect)
    current = footprint(torch.zeros(6, 3))  # (B, H, W) the current frame's window in every frame: not what it saw
    assert not torch.equal(seen[0], black_out(batch["bev"], shadow_regions(
        batch["bev"], current, pick.masked_fill(drop, float("nan")), cfg)))
    assert torch.equal(seen[0][~hit], batch["bev"][~hit]) and all(not torch.equal(seen[0][i], batch["bev"][i])
                                                                  for i in np.flatnonzero(hit.numpy()))
    assert float(parts["augment/shadowed"]) == pytest.approx(3 / 6)


def test_shadow_needs_a_road_stream_and_a_valid_config(data, tmp_path):
    cfg = merge_config(ImitateConfig, {"model": ["tiny", "single"], "shadow": {"p": 0.3}, "epochs": 1,
                                       "eval_benchmark": ""})
    with pytest.raises(ConfigError, match=r"shadow.p.*fusion='none'"):
        imitate(cfg, out=tmp_path, data=data)
    for key, bad in (("p", 1.5), ("margin", -1.0), ("max_half_angle", 4.0), ("trail_dilation", -1),
                     ("vru_weight", 0.5)):
        with pytest.raises(ValueError, match=f"shadow.{key}="):
            merge_config(ImitateConfig, {"shadow": {key: bad}})


def _shadow_reference(bev, window, pick, cfg, grid=G):
    """shadow_regions written per sample and per road user (the first implementation): the batched one must
    equal it, so no road user joins one of another sample and the candidates are taken in the same order."""
    B, T, C, H, W = bev.shape
    xy = grid.cell_centres()
    rng_m, bearing = np.hypot(xy[..., 0], xy[..., 1]), np.arctan2(xy[..., 1], xy[..., 0])
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    occ = ((bev[:, :, [VEH, VRU]] > 0).any(2).any(1) & window).numpy()
    vru = ((bev[:, :, VRU] > 0).any(1) & window).numpy()
    out = np.zeros((B, H, W), dtype=bool)
    joint = ndimage.generate_binary_structure(2, 2)
    for b in np.flatnonzero(np.isfinite(pick.numpy())):
        if not occ[b].any():
            continue
        joined = ndimage.binary_dilation(occ[b], joint, cfg.trail_dilation) if cfg.trail_dilation else occ[b]
        labels, n = ndimage.label(joined, joint)
        stats = []
        for k in range(1, n + 1):
            cells = (labels == k) & occ[b]
            r_min, phi = rng_m[cells].min(), bearing[cells]
            centre = np.arctan2(np.sin(phi).sum(), np.cos(phi).sum())
            half = np.abs(wrap(phi - centre)).max() + grid.res / (2 * r_min)
            if r_min >= cfg.min_range and half <= cfg.max_half_angle:
                stats.append((r_min, centre, half, cfg.vru_weight if vru[b][cells].any() else 1.0))
        if stats:
            w = np.array([s[3] for s in stats])
            u, i = float(pick[b]) * w.sum(), 0  # the first candidate whose cumulative weight passes the pick
            while i < len(stats) - 1 and w[: i + 1].sum() <= u:
                i += 1
            r_min, centre, half, _ = stats[i]
            width = half + np.arctan2(cfg.margin, r_min)
            out[b] = (rng_m >= r_min - cfg.margin) & (np.abs(wrap(bearing - centre)) <= width)
    return torch.from_numpy(out)


@pytest.mark.parametrize("cfg", [ShadowConfig(p=1.0), ShadowConfig(p=1.0, trail_dilation=0, margin=0.5),
                                 ShadowConfig(p=1.0, max_half_angle=0.2, min_range=6.0),
                                 ShadowConfig(p=1.0, vru_weight=8.0)])
def test_shadow_regions_equal_the_per_sample_reference(data, cfg):
    ds = ExpertDataset(data, min_future=1)
    batch = collate([ds[i] for i in range(0, len(ds), max(1, len(ds) // 48))])
    g = torch.Generator().manual_seed(2)
    bev = torch.cat([batch["bev"], _scene(4)])  # recorded rasters and the constructed scene
    B = len(bev)
    window = torch.ones(B, *G.shape, dtype=torch.bool)
    window[: B // 2] = footprint(torch.tensor([[8.0, -3.0, 0.7]]).expand(B // 2, 3))  # part of the raster only
    pick = torch.rand(B, generator=g, dtype=torch.float64)
    pick[::5] = float("nan")
    got = shadow_regions(bev, window, pick, cfg)
    ref = _shadow_reference(bev, window, pick, cfg)
    assert ref.any() and torch.equal(got, ref)
