"""Channel-wise purification of road features (paper: keep the top alpha = 10 % channels)."""

import torch

from d2p_rl.model.config import PurifyConfig
from d2p_rl.model.purify import ChannelPurification, n_kept_channels, purify_topk


def test_rounding_rule():
    assert n_kept_channels(0.1, 30) == 3  # not 4, despite 0.1 * 30 = 3.0000000000000004
    assert n_kept_channels(0.1, 32) == 4
    assert n_kept_channels(0.1, 5) == 1
    assert n_kept_channels(0.1, 1) == 1
    assert n_kept_channels(1.0, 7) == 7


def test_keeps_exactly_k_channels_with_highest_mean_activation():
    g = torch.Generator().manual_seed(0)
    B, T, C, H, W = 4, 3, 32, 6, 5
    x = torch.rand(B, T, C, H, W, generator=g)
    x = x * torch.rand(B, 1, C, 1, 1, generator=g) * 3  # distinct per-sample channel means
    module = ChannelPurification(PurifyConfig(alpha=0.1), C)
    assert module.k == 4
    y = module(x)
    y2, keep = purify_topk(x, module.k)
    assert torch.equal(y, y2)
    kept = y.abs().sum(dim=(1, 3, 4)) > 0  # (B, C)
    assert torch.equal(kept, keep)
    assert (kept.sum(1) == 4).all()
    means = x.mean(dim=(1, 3, 4))
    for b in range(B):
        top = set(means[b].topk(4).indices.tolist())
        assert set(kept[b].nonzero().flatten().tolist()) == top
        assert torch.equal(y[b][:, kept[b]], x[b][:, kept[b]])  # kept channels unchanged
