"""MoE token MLP (6 experts, top-3, renormalised gates) vs the dense ablation."""

import pytest
import torch

from d2p_rl.model.config import FFNConfig
from d2p_rl.model.moe import DenseFFN, MoE, route


def test_one_expert_top1_equals_dense_with_same_weights():
    torch.manual_seed(0)
    moe = MoE(16, FFNConfig(kind="moe", hidden=24, n_experts=1, top_k=1))
    dense = DenseFFN(16, FFNConfig(kind="dense", hidden=24))
    dense.mlp.load_state_dict(moe.experts[0].state_dict())
    x = torch.randn(10, 16)
    out = moe(x)
    torch.testing.assert_close(out.y, dense(x).y)
    assert out.router_logits.shape == (10, 1) and (out.expert_indices == 0).all()


def test_gates_sum_to_one_and_exactly_top_k_distinct_experts():
    logits = torch.randn(50, 6)
    gates, experts = route(logits, 3)
    assert gates.shape == experts.shape == (50, 3)
    torch.testing.assert_close(gates.sum(-1), torch.ones(50))
    assert (gates > 0).all()
    assert all(len(set(row.tolist())) == 3 for row in experts)
    # the chosen experts are the 3 largest logits, and gates are the full softmax renormalised over them
    assert torch.equal(experts.sort(-1).values, logits.topk(3, -1).indices.sort(-1).values)
    p = logits.softmax(-1).gather(1, experts)
    torch.testing.assert_close(gates, p / p.sum(-1, keepdim=True))


def test_moe_output_is_gate_weighted_sum_of_the_chosen_experts():
    torch.manual_seed(1)
    moe = MoE(8, FFNConfig(hidden=16, n_experts=6, top_k=3))
    x = torch.randn(20, 8)
    out = moe(x)
    assert out.expert_indices.shape == (20, 3)
    gates, experts = route(out.router_logits, 3)
    all_y = torch.stack([e(x) for e in moe.experts], dim=1)  # (N, E, D)
    ref = (gates[..., None] * all_y.gather(1, experts[..., None].expand(-1, -1, 8))).sum(1)
    torch.testing.assert_close(out.y, ref, atol=1e-6, rtol=1e-5)
    out.y.sum().backward()
    assert moe.gate.weight.grad is not None and moe.gate.weight.grad.abs().sum() > 0


def test_top_k_above_n_experts_is_rejected():
    with pytest.raises(ValueError, match="top_k"):
        FFNConfig(n_experts=2, top_k=3)
    with pytest.raises(ValueError, match="kind"):
        FFNConfig(kind="sparse")
