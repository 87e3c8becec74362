"""Training-time augmentations of the vehicle observation that decide which stream the planner must read.

Two mirror images of the streams (and a third on the ego state, below), each drawn per sample and per
optimiser step from ``(seed, step, stream)`` so that a resumed or DDP run draws the same masks
(:func:`augment_mask`):

- RSU dropout (``ImitateConfig.rsu_dropout``): the sample loses its whole road stream (``rsu_valid := 0``),
  so the ego stream must drive on its own.
- Ego blackout (``ImitateConfig.ego_blackout``, :func:`black_out`): inside the RSU's window the vehicle's own
  raster loses every road user and its visibility, as if that region were occluded, while the road stream
  keeps them, so the planner must read those road users from the road stream. Without it the two streams
  agree almost everywhere in the data (the roadside view adds something in ~6 % of the samples,
  ``collect contrast=expert_ego``) and the planner learns to drive from the ego stream alone: an RSU cut
  changed nothing in sessions 7-14 (README). Occlusion in the env looks the same (``visibility`` 0, no
  objects drawn there), so the blacked-out samples teach what the test-time occluded cases need. Modality
  dropout of this kind is the standard cure for a multi-sensor model that leans on one input (e.g.
  Neverova et al., ModDrop, 2016).

A third, on the ego state rather than the streams:

- Speed dropout (``ImitateConfig.speed_dropout``): the sample's ``speed`` input reads 0. A planner conditioned
  on its own speed can copy it (keep standing, keep going: the inertia problem of Codevilla et al., ICCV 2019;
  ChauffeurNet drops the past motion for the same reason, Bansal et al., 2018); without it the planner must
  read its motion from the raster history, where the scene shifts frame to frame as the vehicle moves. 0 is
  also what a standing vehicle reads, so at a standstill the two cases look alike: measured at p = 0.5 and 0.2,
  the planner learns 0 as "speed unknown" and stands still at junctions far more often (README, session 19).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from d2p_rl import spaces as S
from d2p_rl.envs.raster import VELOCITY_ZERO
from d2p_rl.geometry import RasterGrid
from d2p_rl.model.warp import pose_to_theta

RSU_DROPOUT_STREAM = 0x52535544  # the random streams of augment_mask, one per augmentation
EGO_BLACKOUT_STREAM = 0x45474F42
SPEED_DROPOUT_STREAM = 0x53504544

OBJECT_CHANNELS = ("vehicles", "vrus")  # ego layers a blackout clears to 0
VELOCITY_CHANNELS = ("vx", "vy")  # ... and sets to the code of "no object" (envs.raster.VELOCITY_ZERO)
HIDDEN_CHANNELS = ("visibility",)  # ... and marks not visible (0), as occlusion does
# per EGO_CHANNELS entry: whether a blackout overwrites it, and with which code
_HIDDEN = torch.tensor([c in OBJECT_CHANNELS + VELOCITY_CHANNELS + HIDDEN_CHANNELS for c in S.EGO_CHANNELS])
_FILL = torch.tensor([VELOCITY_ZERO if c in VELOCITY_CHANNELS else 0 for c in S.EGO_CHANNELS], dtype=torch.uint8)


def augment_mask(n: int, p: float, seed: int, step: int, stream: int) -> np.ndarray:
    """(n,) bool: the samples of global step ``step`` that ``stream``'s augmentation hits with probability
    ``p``; seeded by (seed, step, stream) so a resumed run draws the same masks."""
    return np.random.default_rng([seed, step, stream]).random(n) < p


def zero_where(x: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
    """``x`` (B, ...) with the samples of ``hit`` (B,) bool set to 0 (RSU dropout on ``rsu_valid``, speed
    dropout on ``speed``). Returns a new tensor."""
    return x.masked_fill(hit.to(x.device).reshape(-1, *[1] * (x.dim() - 1)), 0)


def footprint(pose: torch.Tensor, src: RasterGrid = S.RSU_GRID, dst: RasterGrid = S.EGO_GRID) -> torch.Tensor:
    """(B, H, W) bool: the cells of the ``dst`` grid whose centres lie inside the ``src`` window, for ``pose``
    (B, 3) the src frame's (x, y, yaw) in the dst frame (``rsu_pose``; the convention of
    :mod:`d2p_rl.model.warp`)."""
    B = pose.shape[0]
    theta = pose_to_theta(pose.float(), src, dst)  # (B, 2, 3)
    grid = F.affine_grid(theta, [B, 1, dst.height, dst.width], align_corners=False)  # (B, H, W, 2) in src coords
    return (grid.abs() <= 1.0).all(-1)  # (B, H, W)


def black_out(bev: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """Ego rasters (B, T, C, H, W) uint8 with ``region`` (B, H, W) bool made occluded in every frame: object
    layers 0, velocity layers "no object", visibility 0; the static layers (drivable area, lanes, route) stay.
    Returns a new tensor."""
    hide = region[:, None, None] & _HIDDEN.to(bev.device)[:, None, None]  # (B, 1, C, H, W)
    return torch.where(hide, _FILL.to(bev.device)[:, None, None], bev)  # (B, T, C, H, W)
