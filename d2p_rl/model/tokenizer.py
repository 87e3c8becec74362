"""FlexibleTokenizer (paper Sec. 3.2.3): spatial feature map -> k compact tokens.

Features are projected and downsampled to F' (d x H'' x W''), flattened with a positional encoding
X = Flatten(F') + PE, pooled by multi-head attention with k learnable queries Q,
Tokens = MHA(Q, X, X), then passed through the token MLP, the paper's MoE (6 experts, top-3) or a dense
MLP for the ``no_moe`` ablation (pre-norm residual, LLaMA style). One tokenizer per stream, separate
weights.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from d2p_rl.model.config import TokenizerConfig
from d2p_rl.model.layers import MultiHeadAttention, RMSNorm, conv_stage, sincos_2d
from d2p_rl.model.moe import FFNS


class TokenizerOut(NamedTuple):
    """tokens: (B, k, d); router_logits: (B, k, E) or None; expert_indices: (B, k, top_k) or None."""

    tokens: torch.Tensor
    router_logits: torch.Tensor | None
    expert_indices: torch.Tensor | None


class FlexibleTokenizer(nn.Module):
    """(B, C, H, W) map -> :class:`TokenizerOut` with ``cfg.n_tokens`` tokens of width ``d``."""

    def __init__(self, cfg: TokenizerConfig, in_channels: int, d: int, height: int, width: int) -> None:
        super().__init__()
        if height % cfg.stride or width % cfg.stride:
            raise ValueError(
                f"TokenizerConfig.stride = {cfg.stride} must divide the {height} x {width} motion feature map"
            )
        self.project = nn.Conv2d(in_channels, d, kernel_size=1)
        self.down = conv_stage(d, d, cfg.stride)
        self.register_buffer("pos", sincos_2d(d, height // cfg.stride, width // cfg.stride), persistent=False)
        self.norm_x = RMSNorm(d)
        self.queries = nn.Parameter(torch.randn(cfg.n_tokens, d) * 0.02)
        self.pool = MultiHeadAttention(d, cfg.n_heads)
        self.norm_ffn = RMSNorm(d)
        self.ffn = FFNS[cfg.ffn.kind](d, cfg.ffn)

    def forward(self, x: torch.Tensor) -> TokenizerOut:
        B, C, H, W = x.shape
        f = self.down(self.project(x))  # (B, d, H'', W'')
        d = f.shape[1]
        f = f.flatten(2).transpose(1, 2) + self.pos  # (B, H''*W'', d)
        q = self.queries.expand(B, -1, -1)  # (B, k, d)
        tokens = self.pool(q, self.norm_x(f))[0]  # (B, k, d)
        k = tokens.shape[1]
        ffn = self.ffn(self.norm_ffn(tokens).reshape(B * k, d))  # y: (B*k, d)
        tokens = tokens + ffn.y.reshape(B, k, d)  # (B, k, d)
        logits = None if ffn.router_logits is None else ffn.router_logits.reshape(B, k, -1)  # (B, k, E)
        experts = None if ffn.expert_indices is None else ffn.expert_indices.reshape(B, k, -1)  # (B, k, K)
        return TokenizerOut(tokens, logits, experts)
