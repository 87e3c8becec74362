"""BEV encoder per agent type and the occupancy maps that go with it.

The paper's BEV encoder is a frozen pretrained LiDAR encoder (LSS / BEVFormer style) producing C
feature channels per frame; ours reads the env's rasters (``d2p_rl.spaces``) with a small CNN trained
end to end. The occupancy maps O of the MotionNetwork input (paper: T x 6 x H x W) are the raster's
object layers area-pooled to the feature grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from d2p_rl.model.config import EncoderConfig
from d2p_rl.model.layers import conv_stage


def raster_to_float(x: torch.Tensor, channels_last: bool = True) -> torch.Tensor:
    """uint8 raster in [0, 255] -> float in [0, 1] (the contract of ``d2p_rl.spaces``): ``x / 255`` in the
    autocast dtype when autocast is on (bf16 in training), else fp32.

    Under bf16 autocast the encoder's conv would cast an fp32 raster to bf16 anyway; converting once here
    gives the same values (0..255 are exact in bf16 and both paths round x / 255 once) and saves an fp32
    copy and a cast of the planner's largest tensors. The occupancy maps are then pooled in bf16 too.

    With ``channels_last`` (for a raster a conv reads) the result is laid out channels-last in memory
    (``(..., H, W, C)``; the shape stays ``(..., C, H, W)``): oneDNN runs the BEV encoders' 4 x 4 patch convs
    about 2x faster on it, forward and backward, than on NCHW (results, session 39). From an NCHW raster (the
    env's observations) that is a transposing copy, about 4x the plain one; a batch gathered from the
    in-RAM training frames already is channels-last in memory (``imitation.dataset._frame_store``) and
    converts with a plain copy (results, session 40). Layers that are only resampled (the RSU objects the late
    fusions warp) take the plain layout, which ``grid_sample`` reads without a copy.
    """
    device = x.device.type
    dtype = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else torch.float32
    if not channels_last:
        return x.to(dtype).div_(255.0)
    # (..., H, W, C) materialised contiguous, then viewed back as (..., C, H, W): channels-last strides
    return x.movedim(-3, -1).to(dtype, memory_format=torch.contiguous_format).div_(255.0).movedim(-1, -3)


class BEVEncoder(nn.Module):
    """Per-frame CNN: (B, T, C_raw, H, W) float -> (B, T, C, H / s, W / s), s = prod(strides)."""

    def __init__(self, cfg: EncoderConfig, in_channels: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = in_channels
        for c_out, stride in zip(cfg.channels, cfg.strides):
            layers += [conv_stage(c_in, c_out, stride), nn.ReLU()]
            c_in = c_out
        self.net = nn.Sequential(*layers)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C, H, W = x.shape
        y = self.net(x.reshape(B * T, C, H, W))  # (B*T, C', h, w)
        return y.reshape(B, T, *y.shape[1:])  # (B, T, C', h, w)


class Occupancy(nn.Module):
    """Selects the named raster layers and pools them to the feature grid:
    (B, T, C_raw, H, W) -> (B, T, n_occ, H / factor, W / factor).

    Area pooling by default (the share of each cell a layer covers); the layers named in ``max_pool`` are
    max-pooled instead, so a road user smaller than a cell keeps its full value there (a pedestrian, one 1 m
    pixel of the RSU raster, is 1/16 of a 4 m cell when area-pooled).
    """

    def __init__(self, channel_names: Sequence[str], selected: Sequence[str], factor: int,
                 max_pool: Sequence[str] = ()) -> None:
        super().__init__()
        selected = list(selected)
        self.register_buffer(
            "index",
            torch.tensor([list(channel_names).index(c) for c in selected], dtype=torch.long),
            persistent=False,
        )
        # raster index of each max-pooled layer, and its position among the selected ones
        self.register_buffer("max_index", torch.tensor([list(channel_names).index(c) for c in max_pool],
                                                       dtype=torch.long), persistent=False)
        self.register_buffer("max_pos", torch.tensor([selected.index(c) for c in max_pool], dtype=torch.long),
                             persistent=False)
        self.factor = factor
        self.out_channels = len(selected)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C, H, W = x.shape
        flat = x.reshape(B * T, C, H, W)  # (B*T, C, H, W)
        pooled = F.avg_pool2d(flat, self.factor)  # (B*T, C, h, w)
        occ = pooled.index_select(1, self.index)  # (B*T, n_occ, h, w): select after pooling, 16x less copying
        if self.max_index.numel():
            peak = F.max_pool2d(flat.index_select(1, self.max_index), self.factor)  # (B*T, n_max, h, w)
            occ = occ.index_copy(1, self.max_pos, peak)  # (B*T, n_occ, h, w)
        return occ.reshape(B, T, *occ.shape[1:])  # (B, T, n_occ, h, w)
