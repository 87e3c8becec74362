"""Token MLPs of the FlexibleTokenizer: the paper's MoE (6 experts, top-3) and the dense ablation.

The MoE layer follows mistral-inference's ``moe.py``: a gate linear gives router logits, the top-k
logits are renormalised by a softmax over just those k (equal to renormalising the full softmax over the
chosen experts), and each expert processes only the tokens routed to it. The layer returns the router
logits and the chosen experts so that router supervision (the paper's trajectory-guided K-means labels),
load-balance losses and expert-activation logging live outside it.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from d2p_rl.model.config import FFNConfig
from d2p_rl.model.layers import SwiGLU


class FFNOut(NamedTuple):
    """y: (N, D); router_logits: (N, E) or None (dense); expert_indices: (N, top_k) or None."""

    y: torch.Tensor
    router_logits: torch.Tensor | None
    expert_indices: torch.Tensor | None


def route(logits: torch.Tensor, top_k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k routing: (N, E) logits -> gates (N, top_k) summing to 1 per token, experts (N, top_k)."""
    top_logits, experts = torch.topk(logits, top_k, dim=-1)  # (N, K), (N, K)
    gates = torch.softmax(top_logits, dim=-1, dtype=torch.float32).to(logits.dtype)  # (N, K)
    return gates, experts


class MoE(nn.Module):
    """Sparse mixture of SwiGLU experts with renormalised top-k gates (paper: E = 6, k = 3)."""

    def __init__(self, dim: int, cfg: FFNConfig) -> None:
        super().__init__()
        self.top_k = cfg.top_k
        self.gate = nn.Linear(dim, cfg.n_experts, bias=False)
        self.experts = nn.ModuleList([SwiGLU(dim, cfg.hidden) for _ in range(cfg.n_experts)])

    def forward(self, x: torch.Tensor) -> FFNOut:
        N, D = x.shape
        logits = self.gate(x)  # (N, E)
        gates, experts = route(logits, self.top_k)  # (N, K), (N, K)
        y = torch.zeros_like(x)  # (N, D)
        for i, expert in enumerate(self.experts):
            token, slot = torch.where(experts == i)  # tokens routed to expert i and in which of their k slots
            y = y.index_add(0, token, gates[token, slot, None] * expert(x[token]))
        return FFNOut(y, logits, experts)


class DenseFFN(nn.Module):
    """One SwiGLU MLP for every token (the ``no_moe`` ablation); no router."""

    def __init__(self, dim: int, cfg: FFNConfig) -> None:
        super().__init__()
        self.mlp = SwiGLU(dim, cfg.hidden)

    def forward(self, x: torch.Tensor) -> FFNOut:
        return FFNOut(self.mlp(x), None, None)


FFNS: dict[str, type[nn.Module]] = {"moe": MoE, "dense": DenseFFN}
"""``FFNConfig.kind`` -> token MLP class."""
