"""Building blocks shared by the tokenizers and the decoder (LLaMA / nanoGPT style).

Pure functions for the math (:func:`attention`, :func:`hybrid_mask`, :func:`apply_rotary_emb`,
:func:`rotary_freqs`, :func:`sincos_2d`), one ``nn.Module`` per concept for the layers.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scaled dot-product attention that also returns its weights (for the fusion diagnostics).

    q: (B, H, Lq, Dh); k, v: (B, H, Lk, Dh); mask: bool, broadcastable to (B, H, Lq, Lk), True where a
    query may attend to a key (the convention of ``F.scaled_dot_product_attention``). Every row must keep
    at least one key, otherwise its softmax is NaN. Returns out (B, H, Lq, Dh), weights (B, H, Lq, Lk).
    """
    scores = (q @ k.transpose(-2, -1)) * (q.shape[-1] ** -0.5)  # (B, H, Lq, Lk)
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf"))
    weights = torch.softmax(scores, dim=-1)
    return weights @ v, weights


def hybrid_mask(n_context: int, n_plan: int, device: torch.device | None = None) -> torch.Tensor:
    """The paper's hybrid causal mask over S = [context; plan queries] (Sec. "Hybrid Causal Mask").

    Context tokens attend to every context token (bidirectional) and to no plan query; plan query i
    attends to the whole context and to plan queries j <= i. Returns bool (S, S), True = may attend.
    """
    S = n_context + n_plan
    mask = torch.zeros(S, S, dtype=torch.bool, device=device)
    mask[:, :n_context] = True
    mask[n_context:, n_context:] = torch.ones(n_plan, n_plan, dtype=torch.bool, device=device).tril()
    return mask


def rotary_freqs(head_dim: int, length: int, theta: float = 10000.0) -> torch.Tensor:
    """LLaMA's ``precompute_freqs_cis``: complex rotations (length, head_dim / 2) for RoPE."""
    inv = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.float32) / head_dim))  # (Dh/2,)
    angles = torch.outer(torch.arange(length, dtype=torch.float32), inv)  # (L, Dh/2)
    return torch.polar(torch.ones_like(angles), angles)


def apply_rotary_emb(x: torch.Tensor, freqs: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs of x (B, H, L, Dh) by position: x_l -> x_l * e^{i l theta} (RoPE)."""
    B, H, L, Dh = x.shape
    xc = torch.view_as_complex(x.float().reshape(B, H, L, Dh // 2, 2))  # (B, H, L, Dh/2) complex
    out = torch.view_as_real(xc * freqs[:L]).reshape(B, H, L, Dh)  # (B, H, L, Dh)
    return out.type_as(x)


def sincos_2d(d: int, height: int, width: int) -> torch.Tensor:
    """Fixed 2D sin-cos positional encoding (MAE style): (height * width, d), row-major like ``flatten``.

    Half the channels encode the row, half the column, so attention pooling can find places from the
    first step. d must be a multiple of 4.
    """
    if d % 4 != 0:
        raise ValueError(f"sincos_2d needs d % 4 == 0, got d = {d}")
    quarter = d // 4
    omega = 1.0 / (10000.0 ** (torch.arange(quarter, dtype=torch.float32) / quarter))  # (d/4,)
    rows = torch.outer(torch.arange(height, dtype=torch.float32), omega)  # (H, d/4)
    cols = torch.outer(torch.arange(width, dtype=torch.float32), omega)  # (W, d/4)
    rows = torch.cat([rows.sin(), rows.cos()], dim=1)[:, None, :].expand(height, width, d // 2)  # (H, W, d/2)
    cols = torch.cat([cols.sin(), cols.cos()], dim=1)[None, :, :].expand(height, width, d // 2)  # (H, W, d/2)
    return torch.cat([rows, cols], dim=-1).reshape(height * width, d)  # (H*W, d)


class RMSNorm(nn.Module):
    """Root-mean-square layer norm (LLaMA): x / rms(x) * weight, computed in fp32 (also under bf16 autocast)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.rms_norm(x.float(), (x.shape[-1],), self.weight, self.eps).type_as(x)


class SwiGLU(nn.Module):
    """LLaMA feed-forward: w2(silu(w1 x) * w3 x). Also the expert of the MoE layer."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.w1 = nn.Linear(dim, hidden, bias=False)
        self.w2 = nn.Linear(hidden, dim, bias=False)
        self.w3 = nn.Linear(dim, hidden, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


class NoRotation(nn.Module):
    """Position module that changes nothing (used where RoPE is off)."""

    def forward(self, q: torch.Tensor, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return q, k


class Rotary(nn.Module):
    """RoPE applied to queries and keys of a self-attention over a sequence of at most ``length``."""

    def __init__(self, head_dim: int, length: int, theta: float) -> None:
        super().__init__()
        self.register_buffer("freqs", rotary_freqs(head_dim, length, theta), persistent=False)

    def forward(self, q: torch.Tensor, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return apply_rotary_emb(q, self.freqs), apply_rotary_emb(k, self.freqs)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with separate q / kv inputs; returns the output and the attention weights.

    ``rotate`` maps (q, k) -> (q, k) after the head split: :class:`Rotary` or :class:`NoRotation`.
    """

    def __init__(self, dim: int, n_heads: int, rotate: nn.Module | None = None) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.wq = nn.Linear(dim, dim, bias=False)
        self.wk = nn.Linear(dim, dim, bias=False)
        self.wv = nn.Linear(dim, dim, bias=False)
        self.wo = nn.Linear(dim, dim, bias=False)
        self.rotate = NoRotation() if rotate is None else rotate

    def forward(
        self, x_q: torch.Tensor, x_kv: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B, Lq, D = x_q.shape
        Lk = x_kv.shape[1]
        H = self.n_heads
        q = self.wq(x_q).view(B, Lq, H, D // H).transpose(1, 2)  # (B, H, Lq, Dh)
        k = self.wk(x_kv).view(B, Lk, H, D // H).transpose(1, 2)  # (B, H, Lk, Dh)
        v = self.wv(x_kv).view(B, Lk, H, D // H).transpose(1, 2)  # (B, H, Lk, Dh)
        q, k = self.rotate(q, k)
        out, weights = attention(q, k, v, mask)  # (B, H, Lq, Dh), (B, H, Lq, Lk)
        out = out.transpose(1, 2).reshape(B, Lq, D)  # (B, Lq, D)
        return self.wo(out), weights


def init_weights(module: nn.Module, std: float = 0.02) -> None:
    """GPT-2 style init for linear / embedding-like layers; convs keep PyTorch's Kaiming default."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=std)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def conv_stage(c_in: int, c_out: int, stride: int) -> nn.Conv2d:
    """A conv whose output grid tiles the input's metric window exactly: 3x3 / pad 1 for stride 1, a
    non-overlapping ``stride`` x ``stride`` patch conv otherwise (cell i covers inputs [s i, s i + s))."""
    if stride == 1:
        return nn.Conv2d(c_in, c_out, kernel_size=3, padding=1)
    return nn.Conv2d(c_in, c_out, kernel_size=stride, stride=stride)


def output_size(size: int, strides: list[int], owner: str) -> int:
    """Spatial size after a stack of :func:`conv_stage` strides; raises if a stride does not divide it."""
    for s in strides:
        if size % s != 0:
            raise ValueError(f"{owner}: stride {s} does not divide the map size {size}; pick strides that do")
        size //= s
    return size


__all__ = [
    "MultiHeadAttention",
    "RMSNorm",
    "Rotary",
    "NoRotation",
    "SwiGLU",
    "apply_rotary_emb",
    "attention",
    "conv_stage",
    "hybrid_mask",
    "init_weights",
    "output_size",
    "rotary_freqs",
    "sincos_2d",
]
