"""MotionNetwork: spatio-temporal encoding of T frames of [features; occupancy] (paper Sec. 3.2.1).

Input (B, T, C + n_occ, H, W) -> motion-aware features (B, out_channels, H', W') (paper: 256 x H' x W').
Two block types, picked by ``MotionConfig.variant`` from :data:`MOTION_BLOCKS`:

- ``3d``: the paper's 3D convolution, a 3 x k x k Conv3d per stage.
- ``2plus1d``: the factorised (2+1)D convolution of Tran et al. (R(2+1)D, CVPR 2018): a 1 x k x k
  spatial conv, then a 3 x 1 x 1 temporal conv per stage.

Both end with a T x 1 x 1 conv that folds the history into one map.

Default: ``2plus1d``, chosen by measurement (fp32, this project's 2-core CPU, best and median steps of
interleaved repeats because the machine is shared; FLOPs from ``torch.utils.flop_counter``; measured on the
contiguous layout, before the streams fed the Conv3d stacks ``channels_last_3d`` in session 39):

- ``paper`` width (d = 256, 256-channel output): the 3D stack is 72 % of the planner's forward FLOPs
  (8.17 GFLOP per sample); (2+1)D cuts the planner to 5.70 GFLOP (-30 %) and was about 20 % faster
  both in training (6.4 vs 5.3 samples/s at batch 8) and at batch 1 (72 vs 88 ms).
- ``default`` width: about a tie in wall time (median training step 259-264 vs 242-247 samples/s at
  batch 64 in two interleaved runs, best steps 279-283 vs 280-298; 4.3-4.5 ms at batch 1 for both),
  since per-op overhead and memory traffic dominate at these sizes; (2+1)D still has 14 % fewer planner
  FLOPs (54.1 vs 62.6 MFLOP per sample) and 26 % fewer MotionNetwork parameters.

``configs/model/paper.yaml`` keeps the paper's ``3d``; the ``motion_3d`` / ``motion_2plus1d`` overlays
swap either way (``default+motion_3d``, ``paper+motion_2plus1d``).
"""

from __future__ import annotations

import torch
from torch import nn

from d2p_rl.model.config import MotionConfig


def _spatial(stride: int) -> tuple[int, int]:
    """(kernel, padding) of a spatial stage: 3 / 1 at stride 1, a non-overlapping patch otherwise."""
    return (3, 1) if stride == 1 else (stride, 0)


class Block3D(nn.Module):
    """One 3 x k x k Conv3d stage (spatial stride s, temporal stride 1) + SiLU."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        k, p = _spatial(stride)
        self.conv = nn.Conv3d(c_in, c_out, (3, k, k), stride=(1, stride, stride), padding=(1, p, p))
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(x))


class Block2Plus1D(nn.Module):
    """One (2+1)D stage: 1 x k x k spatial Conv3d + SiLU, then 3 x 1 x 1 temporal Conv3d + SiLU."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        k, p = _spatial(stride)
        self.spatial = nn.Conv3d(c_in, c_out, (1, k, k), stride=(1, stride, stride), padding=(0, p, p))
        self.temporal = nn.Conv3d(c_out, c_out, (3, 1, 1), padding=(1, 0, 0))
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.temporal(self.act(self.spatial(x))))


MOTION_BLOCKS: dict[str, type[nn.Module]] = {"3d": Block3D, "2plus1d": Block2Plus1D}
"""``MotionConfig.variant`` -> stage type."""


class MotionNetwork(nn.Module):
    """Stages of :data:`MOTION_BLOCKS` then a T x 1 x 1 temporal fold to ``out_channels``."""

    def __init__(self, cfg: MotionConfig, in_channels: int, t_hist: int) -> None:
        super().__init__()
        block = MOTION_BLOCKS[cfg.variant]
        stages: list[nn.Module] = []
        c_in = in_channels
        for c_out, stride in zip(cfg.channels, cfg.strides):
            stages.append(block(c_in, c_out, stride))
            c_in = c_out
        self.stages = nn.Sequential(*stages)
        self.fold = nn.Conv3d(c_in, cfg.out_channels, (t_hist, 1, 1))
        self.act = nn.SiLU()
        self.out_channels = cfg.out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C, H, W = x.shape
        x = x.transpose(1, 2)  # (B, C, T, H, W): Conv3d layout
        y = self.act(self.fold(self.stages(x)))  # (B, out, 1, H', W')
        return y.squeeze(2)  # (B, out, H', W')
