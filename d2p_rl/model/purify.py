"""Planning-oriented channel-wise purification of road features (paper Sec. 3.2.2).

Roadside features are mostly background (the paper: 75-90 %). Per sample, the channel activation
a_c = mean_{h,w} F_c(h, w) is computed (here also averaged over the T history frames, so one channel set
is kept for the whole history and the MotionNetwork sees consistent channels through time); the top
alpha of channels are kept and the rest zeroed, before the road MotionNetwork. Ego features are not
purified.

Rounding rule: k = max(1, ceil(alpha * C)), with alpha * C rounded to 6 decimals first so that e.g.
alpha = 0.1, C = 30 keeps 3 channels, not 4 (0.1 * 30 = 3.0000000000000004 in floating point).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from d2p_rl.model.config import PurifyConfig


def n_kept_channels(alpha: float, n_channels: int) -> int:
    """k = max(1, ceil(alpha * C)) (alpha * C rounded to 6 decimals against float noise)."""
    return max(1, math.ceil(round(alpha * n_channels, 6)))


def purify_topk(x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep the k channels of highest mean activation per sample, zero the others.

    x: (B, T, C, H, W). Returns the purified x and the kept-channel mask (B, C) (for the purification
    heatmaps of the evaluation).
    """
    B, T, C, H, W = x.shape
    activation = x.mean(dim=(1, 3, 4))  # (B, C): a_c, averaged over the T frames too
    top = activation.topk(k, dim=1).indices  # (B, k)
    keep = torch.zeros(B, C, dtype=torch.bool, device=x.device).scatter_(1, top, True)  # (B, C)
    return x * keep[:, None, :, None, None].to(x.dtype), keep


class ChannelPurification(nn.Module):
    """Top-alpha channel selection (no parameters); see the module docstring for the rounding rule."""

    def __init__(self, cfg: PurifyConfig, n_channels: int) -> None:
        super().__init__()
        self.k = n_kept_channels(cfg.alpha, n_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return purify_topk(x, self.k)[0]


class NoPurification(nn.Module):
    """The ``no_purify`` ablation: every road channel is kept."""

    def __init__(self, cfg: PurifyConfig, n_channels: int) -> None:
        super().__init__()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


PURIFIERS: dict[str, type[nn.Module]] = {"topk": ChannelPurification, "none": NoPurification}
"""``PurifyConfig.kind`` -> purification module."""
