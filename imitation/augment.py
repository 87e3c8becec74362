"""Training-time augmentations of the vehicle observation that decide which stream the planner must read.

Augmentations of the two streams (and one on the ego state, below), each drawn per sample and per
optimiser step from ``(seed, step, stream)`` so that a resumed or DDP run draws the same masks
(:func:`augment_mask`, :func:`augment_pick`):

- RSU dropout (``ImitateConfig.rsu_dropout``): the sample loses its whole road stream (``rsu_valid := 0``),
  so the ego stream must drive on its own.
- Ego blackout (``ImitateConfig.ego_blackout``, :func:`black_out`): inside the RSU's window the vehicle's own
  raster loses every road user and its visibility, as if that region were occluded (in each history frame the
  window at that frame's pose, :func:`frame_footprints`: the vehicle has moved since), while the road stream
  keeps them, so the planner must read those road users from the road stream. Without it the two streams
  agree almost everywhere in the data (the roadside view adds something in ~6 % of the samples,
  ``collect contrast=expert_ego``) and the planner learns to drive from the ego stream alone: an RSU cut
  changed nothing in sessions 7-14 (results). Occlusion in the env looks the same (``visibility`` 0, no
  objects drawn there), so the blacked-out samples teach what the test-time occluded cases need. Modality
  dropout of this kind is the standard cure for a multi-sensor model that leans on one input (e.g.
  Neverova et al., ModDrop, 2016).
- Ego shadow (``ImitateConfig.shadow``, :func:`shadow_regions`): the region-sized version of the blackout.
  One road user the vehicle sees inside the RSU window (with its trail over the history frames; each frame's own
  window, :func:`frame_footprints`) is put in the shadow of an unseen occluder: every cell of the vehicle's
  raster behind it, within its bearing span from the sensor, loses its road users and visibility, as
  line-of-sight occlusion looks in the env (``envs.raster``: cells behind an occluder). The rest of the raster
  stays, so the planner keeps driving from its own stream and has to take that one road user, which the
  expert's label still reacts to, from the road stream. The whole-window blackout hides ~86 % of the object
  pixels of a sample and drove 14 DS worse (results, session 15); a real occlusion hides one object and what is
  behind it.

- Counterfactual erasure (``ImitateConfig.counterfactual_rate``, :func:`erase_kind`): every road user of one
  kind (``vrus`` or ``vehicles``, the data's ``collect counterfactual=...``) is erased from both rasters, in
  every frame, and the sample is trained on the expert's plan from the same state as if they were not there
  (``cf_waypoints``). The planner then sees the same speed, route and history with two different labels, one
  per scene, so the only way to fit both is to read the road users: the cure for a planner whose plans do
  not move when a pedestrian on its path is erased (results, session 30; the causal-confusion problem of
  imitation, de Haan et al., NeurIPS 2019). Unlike the blackouts this hides nothing the label reacts to.

A third, on the ego state rather than the streams:

- Speed dropout (``ImitateConfig.speed_dropout``): the sample's ``speed`` input reads 0. A planner conditioned
  on its own speed can copy it (keep standing, keep going: the inertia problem of Codevilla et al., ICCV 2019;
  ChauffeurNet drops the past motion for the same reason, Bansal et al., 2018); without it the planner must
  read its motion from the raster history, where the scene shifts frame to frame as the vehicle moves. 0 is
  also what a standing vehicle reads, so at a standstill the two cases look alike: measured at p = 0.5 and 0.2,
  the planner learns 0 as "speed unknown" and stands still at junctions far more often (results, session 19).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage

from d2p_rl import spaces as S
from d2p_rl.config import check_range
from d2p_rl.envs.raster import VELOCITY_ZERO
from d2p_rl.geometry import RasterGrid, wrap_angle
from d2p_rl.model.warp import pose_in_frame, sampling_grid

RSU_DROPOUT_STREAM = 0x52535544  # the random streams of augment_mask, one per augmentation
EGO_BLACKOUT_STREAM = 0x45474F42
SPEED_DROPOUT_STREAM = 0x53504544
EGO_SHADOW_STREAM = 0x53484457
COUNTERFACTUAL_STREAM = 0x43465841

OBJECT_CHANNELS = ("vehicles", "vrus")  # ego layers a blackout clears to 0
VELOCITY_CHANNELS = ("vx", "vy")  # ... and sets to the code of "no object" (envs.raster.VELOCITY_ZERO)
HIDDEN_CHANNELS = ("visibility",)  # ... and marks not visible (0), as occlusion does
# per EGO_CHANNELS entry: whether a blackout overwrites it, and with which code
_HIDDEN = torch.tensor([c in OBJECT_CHANNELS + VELOCITY_CHANNELS + HIDDEN_CHANNELS for c in S.EGO_CHANNELS])
_FILL = torch.tensor([VELOCITY_ZERO if c in VELOCITY_CHANNELS else 0 for c in S.EGO_CHANNELS], dtype=torch.uint8)


def augment_draw(n: int, seed: int, step: int, stream: int) -> np.ndarray:
    """(n,) uniform [0, 1) draws of global step ``step`` for ``stream``'s augmentation; seeded by
    (seed, step, stream) so a resumed (or DDP) run draws the same values."""
    return np.random.default_rng([seed, step, stream]).random(n)


def augment_mask(n: int, p: float, seed: int, step: int, stream: int) -> np.ndarray:
    """(n,) bool: the samples of global step ``step`` that ``stream``'s augmentation hits with probability
    ``p`` (:func:`augment_draw` < p)."""
    return augment_draw(n, seed, step, stream) < p


def augment_pick(n: int, p: float, seed: int, step: int, stream: int) -> np.ndarray:
    """(n,) float: for the samples :func:`augment_mask` hits, a uniform [0, 1) value independent of being hit
    (the draw / p), which picks among a sample's candidates (:func:`shadow_regions`); NaN for the others."""
    u = augment_draw(n, seed, step, stream)
    return np.where(u < p, u / max(p, 1e-12), np.nan)


def zero_where(x: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
    """``x`` (B, ...) with the samples of ``hit`` (B,) bool set to 0 (RSU dropout on ``rsu_valid``, speed
    dropout on ``speed``). Returns a new tensor."""
    return x.masked_fill(hit.to(x.device).reshape(-1, *[1] * (x.dim() - 1)), 0)


def footprint(pose: torch.Tensor, src: RasterGrid = S.RSU_GRID, dst: RasterGrid = S.EGO_GRID) -> torch.Tensor:
    """(..., H, W) bool: the cells of the ``dst`` grid whose centres lie inside the ``src`` window, for ``pose``
    (..., 3) the src frame's (x, y, yaw) in the dst frame (``rsu_pose``; the convention of
    :mod:`d2p_rl.model.warp`)."""
    lead = pose.shape[:-1]
    flat = pose.reshape(-1, 3).float()  # (N, 3)
    grid = sampling_grid(flat, src, dst, dst.shape)  # (N, H, W, 2) in src coords, as the planner's warp reads them
    return (grid.abs() <= 1.0).all(-1).reshape(*lead, dst.height, dst.width)  # (..., H, W)


def frame_footprints(rsu_pose: torch.Tensor, past_poses: torch.Tensor) -> torch.Tensor:
    """(B, T, H, W) bool: the RSU window in each ego history frame. Frame k of the ego raster is drawn at the
    vehicle's pose of its step, T - 1 - k steps back (``past_poses[:, k]``, (B, T, 3) in the current frame; the
    observation of :mod:`d2p_rl.spaces`), so the window it shares with the static RSU is ``footprint`` of the
    RSU's pose in that frame, composed as the aligned merge does (``late.align_history``). The current frame's
    is ``footprint(rsu_pose)`` (its row of ``past_poses`` is 0)."""
    return footprint(pose_in_frame(rsu_pose[:, None], past_poses))  # (B, T, H, W)


def per_frame(mask: torch.Tensor) -> torch.Tensor:
    """(B, T or 1, H, W): a mask given for every frame at once (B, H, W), or per frame (B, T, H, W), in the
    shape that broadcasts over the history frames."""
    return mask[:, None] if mask.dim() == 3 else mask


def black_out(bev: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """Ego rasters (B, T, C, H, W) uint8 with ``region`` made occluded: (B, H, W) bool in every frame, or
    (B, T, H, W) per frame. Object layers 0, velocity layers "no object", visibility 0; the static layers
    (drivable area, lanes, route) stay. Returns a new tensor."""
    hide = per_frame(region)[:, :, None] & _HIDDEN.to(bev.device)[:, None, None]  # (B, T or 1, C, H, W)
    return torch.where(hide, _FILL.to(bev.device)[:, None, None], bev)  # (B, T, C, H, W)


def erase_kind(bev: torch.Tensor, channels: tuple[str, ...], kind: str, hit: torch.Tensor) -> torch.Tensor:
    """Rasters (B, T, C, H, W) uint8 whose ``channels`` name their C layers, with every road user of ``kind``
    (the name of its layer: ``vrus`` or ``vehicles``) erased from the samples of ``hit`` (B,) bool, in every
    frame: the layer 0 and the velocity layers "no object" at its pixels; everything else stays (a pixel the
    two kinds share keeps the other's occupancy, not its velocity). Returns a new tensor."""
    k, vx, vy = (channels.index(c) for c in (kind, "vx", "vy"))
    drawn = (bev[:, :, k] > 0) & hit.to(bev.device)[:, None, None, None]  # (B, T, H, W)
    out = bev.clone()
    out[:, :, k] = out[:, :, k].masked_fill(drawn, 0)
    for c in (vx, vy):
        out[:, :, c] = out[:, :, c].masked_fill(drawn, VELOCITY_ZERO)
    return out


def shows_kind(bev: torch.Tensor, channels: tuple[str, ...], kind: str) -> torch.Tensor:
    """(B,) bool: the rasters (B, T, C, H, W) draw a road user of ``kind`` in some frame."""
    return (bev[:, :, channels.index(kind)] > 0).flatten(1).any(1)


@dataclass
class ShadowConfig:
    """The ego-shadow augmentation (:func:`shadow_regions`)."""

    p: float = 0.0  # probability that a training sample whose RSU message is valid gets a shadow; 0 = off
    margin: float = 1.0  # [m] the shadow starts this far in front of the road user and reaches this far beside it
    min_range: float = 3.0  # [m] road users nearer the sensor are never shadowed (no occluder fits in between)
    max_half_angle: float = 0.6  # [rad] road users (with trail) wider than this from the sensor are not shadowed
    trail_dilation: int = 2  # [cells] object pixels of the history frames this close join one road user
    # a road user with any ``vrus`` pixel counts this many times when the shadow picks one: 1 = uniform. The RSU
    # pays most where a pedestrian or cyclist steps out from behind a vehicle (results, session 22: ghost
    # routes), and a uniform pick hides a VRU in only ~12 % of the shadows
    vru_weight: float = 1.0

    def __post_init__(self) -> None:
        check_range("shadow.p", self.p, 0.0, 1.0)
        check_range("shadow.margin", self.margin, 0.0)
        check_range("shadow.min_range", self.min_range, 0.0)
        check_range("shadow.max_half_angle", self.max_half_angle, 0.0, float(np.pi))
        check_range("shadow.trail_dilation", self.trail_dilation, 0)
        check_range("shadow.vru_weight", self.vru_weight, 1.0)


@functools.cache
def _polar(grid: RasterGrid) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) range [m] and bearing [rad] of every cell centre of ``grid`` from its frame's origin (the sensor)."""
    xy = grid.cell_centres()  # (H, W, 2)
    rng_m, bearing = np.hypot(xy[..., 0], xy[..., 1]), np.arctan2(xy[..., 1], xy[..., 0])
    rng_m.flags.writeable = bearing.flags.writeable = False  # shared by every call
    return rng_m, bearing


def shadow_regions(bev: torch.Tensor, window: torch.Tensor, pick: torch.Tensor, cfg: ShadowConfig,
                   grid: RasterGrid = S.EGO_GRID) -> torch.Tensor:
    """(B, H, W) bool: for each sample with a finite ``pick`` (B,) in [0, 1), the shadow of one of the road users
    its rasters ``bev`` (B, T, C, H, W) show inside ``window``, the RSU footprint: (B, H, W) bool for every frame,
    or (B, T, H, W) per frame (:func:`frame_footprints`); False everywhere
    for the others and where no road user qualifies. The candidates, in raster order of their first cell, each
    weigh 1, or ``cfg.vru_weight`` if they hold a ``vrus`` pixel; ``pick`` chooses the one whose share of the
    cumulative weight it falls in (with equal weights: candidate ``floor(pick * n_candidates)``).

    A road user is an 8-connected blob of object pixels (``vehicles`` or ``vrus``) in any history frame, joined
    across frames by ``cfg.trail_dilation`` cells, so its shadow hides it in every frame. Its shadow: the cells
    at range >= (its nearest pixel's range - ``margin``) whose bearing lies within its bearing span widened by
    ``margin`` at that range: what an occluder just in front of it hides from the sensor at the frame's origin.
    Blobs nearer than ``min_range`` or wider than ``max_half_angle`` are not candidates. The whole batch in one
    pass of scipy's connected components (no connectivity across samples); float64 geometry on the CPU."""
    B, T, C, H, W = bev.shape
    picks = pick.detach().cpu().double().numpy()
    rows = np.flatnonzero(np.isfinite(picks))  # (b,) the picked samples
    out = np.zeros((B, H, W), dtype=bool)
    if len(rows) == 0:
        return torch.from_numpy(out).to(bev.device)
    sel = torch.from_numpy(rows).to(bev.device)
    layers = [bev.select(2, S.EGO_CHANNELS.index(c)).index_select(0, sel) for c in OBJECT_CHANNELS]  # (b, T, H, W)
    win = per_frame(window.to(bev.device).index_select(0, sel))[:, None]  # (b, 1, T or 1, H, W)
    # object pixels inside the window, of any frame, per object layer: (b, 2, H, W)
    trails = ((torch.stack(layers, 1) > 0) & win).any(2).cpu().numpy()
    occ, vru = trails.any(1), trails[:, OBJECT_CHANNELS.index("vrus")]  # (b, H, W) the trails; those of VRUs
    d = cfg.trail_dilation  # d 8-connected dilations = a (2d + 1)^2 square, within each sample
    joined = ndimage.maximum_filter(occ, size=(1, 2 * d + 1, 2 * d + 1), mode="constant", cval=0) if d else occ
    joint = np.zeros((3, 3, 3), dtype=bool)
    joint[1] = True  # 8-connected within a sample, never across samples
    labels, n = ndimage.label(joined, joint)  # (b, H, W) numbered in raster order, sample by sample; 0 = none
    sample, cells = np.nonzero(occ.reshape(len(rows), -1))  # object pixels (P,)
    lab = labels.reshape(len(rows), -1)[sample, cells] - 1  # (P,) their road user, 0..n-1
    rng_m, bearing = _polar(grid)
    r, phi = rng_m.reshape(-1)[cells], bearing.reshape(-1)[cells]  # (P,)
    r_min = np.full(n, np.inf)
    np.minimum.at(r_min, lab, r)  # (n,) nearest pixel of each road user
    centre = np.arctan2(np.bincount(lab, np.sin(phi), n), np.bincount(lab, np.cos(phi), n))  # circular mean
    half = np.zeros(n)
    np.maximum.at(half, lab, np.abs(wrap_angle(phi - centre[lab])))
    half += grid.res / (2 * r_min)  # + half a cell
    owner = np.zeros(n, dtype=np.int64)
    owner[lab] = sample  # (n,) the sample of each road user
    ok = np.flatnonzero((r_min >= cfg.min_range) & (half <= cfg.max_half_angle))  # candidates, in label order
    count = np.bincount(owner[ok], minlength=len(rows))  # (b,)
    offset = np.concatenate([[0], np.cumsum(count)[:-1]])  # (b,) index in ok of each sample's first candidate
    has = count > 0
    weight = np.where(np.bincount(lab, vru.reshape(len(rows), -1)[sample, cells], n)[ok] > 0, cfg.vru_weight, 1.0)
    cum = np.cumsum(weight)  # (len(ok),) over the batch, so each sample's candidates are one contiguous run
    first, last = offset[has], offset[has] + count[has] - 1
    before = np.where(first > 0, cum[np.maximum(first - 1, 0)], 0.0)  # (b',) weight of the earlier samples'
    target = before + picks[rows[has]] * (cum[last] - before)  # (b',) the pick's point in the run
    k = ok[np.clip(np.searchsorted(cum, target, side="right"), first, last)]  # chosen
    width = half[k] + np.arctan2(cfg.margin, r_min[k])  # (b',)
    out[rows[has]] = ((rng_m[None] >= (r_min[k] - cfg.margin)[:, None, None])
                      & (np.abs(wrap_angle(bearing[None] - centre[k][:, None, None])) <= width[:, None, None]))
    return torch.from_numpy(out).to(bev.device)
