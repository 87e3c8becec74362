"""Planning heads: the paper's LLaMA-style parallel AR decoder and the ``no_ar`` MLP ablation.

:class:`ARDecoder` (paper Sec. 3.3) runs S = [target_embed; ego_tokens; road_tokens; plan_queries]
through LLaMA blocks (RMSNorm, SwiGLU, learned or rotary positions) under the hybrid mask
(:func:`~d2p_rl.model.layers.hybrid_mask`): context tokens attend to each other both ways, plan query i
attends to the context and to plan queries <= i. Invalid context tokens (road tokens when
``rsu_valid = 0``) are removed from every row's keys; the target token is always valid, so no row is
ever fully masked. A linear head maps each plan token to its (x, y) waypoint (with ``n_modes`` K > 1: to K
waypoints, one per candidate plan, and the last plan token to K scores; the best-scored plan drives). The
attention mass that plan queries put on ego vs road tokens is the paper's adaptive fusion weight, returned as
a diagnostic.

Both heads take (context (B, S_c, d), context_mask (B, S_c) bool, token_types (S_c,) long with
:data:`TARGET` / :data:`EGO` / :data:`ROAD`) and return :class:`HeadOut`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from d2p_rl.model.config import DecoderConfig, MLPHeadConfig
from d2p_rl.model.layers import MultiHeadAttention, NoRotation, RMSNorm, Rotary, SwiGLU, hybrid_mask

TARGET, EGO, ROAD = 0, 1, 2
"""Token types of the context sequence."""


class HeadOut(NamedTuple):
    """waypoints: (B, T_f, 2), the plan to drive; fusion_attention: (B, T_f, 2) attention mass on (ego, road)
    tokens; with several modes also modes (B, K, T_f, 2), every candidate plan, and mode_logits (B, K)."""

    waypoints: torch.Tensor
    fusion_attention: torch.Tensor
    modes: torch.Tensor | None = None
    mode_logits: torch.Tensor | None = None


def select_mode(modes: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """The best-scored plan of every sample: modes (B, K, T_f, 2), logits (B, K) -> (B, T_f, 2)."""
    best = logits.argmax(-1)  # (B,)
    return modes[torch.arange(modes.shape[0], device=modes.device), best]  # (B, T_f, 2)


def fusion_mass(weights: torch.Tensor, token_types: torch.Tensor) -> torch.Tensor:
    """Sum attention weights (B, Lq, S_c or more) over ego and over road key columns -> (B, Lq, 2)."""
    S_c = token_types.shape[0]
    w = weights[..., :S_c]  # (B, Lq, S_c)
    ego = (w * (token_types == EGO).to(w.dtype)).sum(-1)  # (B, Lq)
    road = (w * (token_types == ROAD).to(w.dtype)).sum(-1)  # (B, Lq)
    return torch.stack([ego, road], dim=-1)  # (B, Lq, 2)


class LearnedPositions(nn.Module):
    """Learned absolute position embeddings over S, added once at the input; no rotation in attention."""

    def __init__(self, cfg: DecoderConfig, d: int, length: int) -> None:
        super().__init__()
        self.emb = nn.Parameter(torch.randn(length, d) * 0.02)
        self.rotate = NoRotation()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.emb[: x.shape[1]]


class RotaryPositions(nn.Module):
    """RoPE (LLaMA): nothing added at the input; queries and keys rotated in every attention."""

    def __init__(self, cfg: DecoderConfig, d: int, length: int) -> None:
        super().__init__()
        self.rotate = Rotary(d // cfg.n_heads, length, cfg.rope_theta)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


POSITIONS: dict[str, type[nn.Module]] = {"learned": LearnedPositions, "rotary": RotaryPositions}
"""``DecoderConfig.positions`` -> position module."""


class Block(nn.Module):
    """LLaMA block: h = x + Attn(RMSNorm(x)); out = h + SwiGLU(RMSNorm(h))."""

    def __init__(self, cfg: DecoderConfig, d: int, rotate: nn.Module) -> None:
        super().__init__()
        self.attn_norm = RMSNorm(d, cfg.norm_eps)
        self.attn = MultiHeadAttention(d, cfg.n_heads, rotate)
        self.ffn_norm = RMSNorm(d, cfg.norm_eps)
        self.ffn = SwiGLU(d, cfg.ffn_hidden)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        xn = self.attn_norm(x)
        a, weights = self.attn(xn, xn, mask)  # (B, S, d), (B, H, S, S)
        h = x + a
        return h + self.ffn(self.ffn_norm(h)), weights


class Transformer(nn.Module):
    """Positions + LLaMA blocks + final RMSNorm over a sequence (B, S, d) with a bool mask."""

    def __init__(self, cfg: DecoderConfig, d: int, length: int) -> None:
        super().__init__()
        self.positions = POSITIONS[cfg.positions](cfg, d, length)
        self.layers = nn.ModuleList([Block(cfg, d, self.positions.rotate) for _ in range(cfg.n_layers)])
        self.norm = RMSNorm(d, cfg.norm_eps)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B, S, d); mask: bool broadcastable to (B, H, S, S). Returns hidden (B, S, d) and the
        attention weights averaged over heads and layers (B, S, S)."""
        B, S, d = x.shape
        h = self.positions(x)
        weights = torch.zeros(B, S, S, dtype=x.dtype, device=x.device)
        for layer in self.layers:
            h, w = layer(h, mask)  # (B, S, d), (B, H, S, S)
            weights = weights + w.mean(dim=1)
        return self.norm(h), weights / len(self.layers)


class ARDecoder(nn.Module):
    """The paper's parallel autoregressive decoder with the hybrid mask and a linear waypoint head."""

    def __init__(self, cfg: DecoderConfig, d: int, n_context: int, t_future: int) -> None:
        super().__init__()
        self.plan_queries = nn.Parameter(torch.randn(t_future, d) * 0.02)
        self.transformer = Transformer(cfg, d, n_context + t_future)
        self.n_modes = cfg.n_modes
        self.head = nn.Linear(d, 2 * cfg.n_modes)  # (x, y) of every mode at every plan token
        # the last plan token has seen the whole plan (hybrid mask): it scores the K candidates
        self.score = nn.Linear(d, cfg.n_modes) if cfg.n_modes > 1 else None
        self.register_buffer("mask", hybrid_mask(n_context, t_future), persistent=False)

    def forward(
        self, context: torch.Tensor, context_mask: torch.Tensor, token_types: torch.Tensor
    ) -> HeadOut:
        B, S_c, d = context.shape
        T_f = self.plan_queries.shape[0]
        x = torch.cat([context, self.plan_queries.expand(B, T_f, d)], dim=1)  # (B, S_c + T_f, d)
        keys = torch.cat([context_mask, context_mask.new_ones(B, T_f)], dim=1)  # (B, S)
        mask = self.mask[None, None] & keys[:, None, None, :]  # (B, 1, S, S)
        h, weights = self.transformer(x, mask)  # (B, S, d), (B, S, S)
        fusion = fusion_mass(weights[:, S_c:], token_types)  # (B, T_f, 2)
        plan = h[:, S_c:]  # (B, T_f, d)
        if self.score is None:
            return HeadOut(self.head(plan), fusion)  # (B, T_f, 2)
        K = self.n_modes
        modes = self.head(plan).reshape(B, T_f, K, 2).transpose(1, 2)  # (B, K, T_f, 2)
        logits = self.score(plan[:, -1])  # (B, K)
        return HeadOut(select_mode(modes, logits), fusion, modes, logits)


class MLPHead(nn.Module):
    """``no_ar`` ablation: masked mean of the context tokens -> MLP -> T_f x 2 waypoints at once.

    Its fusion weights are the pooling weights (uniform over valid tokens, i.e. fixed by token counts),
    reported in the same (ego, road) form as the decoder's attention mass.
    """

    def __init__(self, cfg: MLPHeadConfig, d: int, n_context: int, t_future: int) -> None:
        super().__init__()
        layers: list[nn.Module] = [RMSNorm(d)]
        c_in = d
        for _ in range(cfg.n_layers - 1):
            layers += [nn.Linear(c_in, cfg.hidden), nn.SiLU()]
            c_in = cfg.hidden
        layers.append(nn.Linear(c_in, t_future * 2))
        self.mlp = nn.Sequential(*layers)
        self.t_future = t_future

    def forward(
        self, context: torch.Tensor, context_mask: torch.Tensor, token_types: torch.Tensor
    ) -> HeadOut:
        B, S_c, d = context.shape
        w = context_mask.to(context.dtype)  # (B, S_c)
        w = w / w.sum(dim=1, keepdim=True)  # (B, S_c): the target token is always valid, so sum >= 1
        pooled = (w[:, :, None] * context).sum(dim=1)  # (B, d)
        waypoints = self.mlp(pooled).reshape(B, self.t_future, 2)  # (B, T_f, 2)
        fusion = fusion_mass(w[:, None, :], token_types).expand(B, self.t_future, 2)  # (B, T_f, 2)
        return HeadOut(waypoints, fusion)


def build_ar_head(
    cfg_decoder: DecoderConfig, cfg_mlp: MLPHeadConfig, d: int, n_context: int, t_future: int
) -> nn.Module:
    """Registry entry for ``head = "ar"``."""
    return ARDecoder(cfg_decoder, d, n_context, t_future)


def build_mlp_head(
    cfg_decoder: DecoderConfig, cfg_mlp: MLPHeadConfig, d: int, n_context: int, t_future: int
) -> nn.Module:
    """Registry entry for ``head = "mlp"``."""
    return MLPHead(cfg_mlp, d, n_context, t_future)


HEADS = {"ar": build_ar_head, "mlp": build_mlp_head}
"""``PlannerConfig.head`` -> head builder."""
