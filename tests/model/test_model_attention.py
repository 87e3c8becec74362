"""Attention math and the hybrid causal mask of the AR decoder (paper Sec. 3.3)."""

import torch
import torch.nn.functional as F

from d2p_rl.model.config import DecoderConfig
from d2p_rl.model.decoder import ARDecoder, Transformer
from d2p_rl.model.layers import apply_rotary_emb, attention, hybrid_mask, rotary_freqs


def test_attention_matches_sdpa_without_and_with_mask():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, 7, 8, generator=g) for _ in range(3))
    out, w = attention(q, k, v)
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k, v), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 3, 7))
    mask = torch.rand(2, 1, 7, 7, generator=g) > 0.5
    mask[..., 0] = True  # keep one key per row
    out, w = attention(q, k, v, mask)
    torch.testing.assert_close(
        out, F.scaled_dot_product_attention(q, k, v, attn_mask=mask), atol=1e-5, rtol=1e-5
    )
    assert (w[~mask.expand_as(w)] == 0).all()


def test_hybrid_mask_layout():
    m = hybrid_mask(4, 3)
    assert m.shape == (7, 7)
    assert m[:4, :4].all()  # context <-> context both ways
    assert not m[:4, 4:].any()  # context never sees plan queries
    assert m[4:, :4].all()  # plan queries see the whole context
    assert torch.equal(m[4:, 4:], torch.ones(3, 3, dtype=torch.bool).tril())  # causal among plan queries


def _decoder(
    n_context: int, t_future: int, d: int = 16, layers: int = 2, positions: str = "learned"
) -> ARDecoder:
    torch.manual_seed(0)
    cfg = DecoderConfig(n_layers=layers, n_heads=2, ffn_hidden=32, positions=positions)
    return ARDecoder(cfg, d, n_context, t_future).eval()


def test_plan_query_j_does_not_affect_earlier_queries():
    for positions in ("learned", "rotary"):
        n_ctx, T_f, d = 5, 6, 16
        dec = _decoder(n_ctx, T_f, d, positions=positions)
        ctx = torch.randn(2, n_ctx, d)
        mask = torch.ones(2, n_ctx, dtype=torch.bool)
        types = torch.tensor([0, 1, 1, 2, 2])
        base = dec(ctx, mask, types).waypoints
        j = 3
        with torch.no_grad():
            dec.plan_queries[j] += 1.0
        pert = dec(ctx, mask, types).waypoints
        torch.testing.assert_close(pert[:, :j], base[:, :j], atol=1e-6, rtol=0)
        assert (pert[:, j] - base[:, j]).abs().max() > 1e-4  # the perturbed query itself does change


def test_context_outputs_ignore_plan_queries_and_see_each_other():
    n_ctx, T_f, d = 5, 4, 16
    tr = _decoder(n_ctx, T_f, d, layers=1).transformer
    assert isinstance(tr, Transformer)
    mask = hybrid_mask(n_ctx, T_f)[None, None]
    x = torch.randn(1, n_ctx + T_f, d)
    h, _ = tr(x, mask)
    x_plan = x.clone()
    x_plan[:, n_ctx:] += torch.randn(1, T_f, d)
    h_plan, _ = tr(x_plan, mask)
    torch.testing.assert_close(h_plan[:, :n_ctx], h[:, :n_ctx], atol=1e-6, rtol=0)
    for a in range(n_ctx):
        x_a = x.clone()
        x_a[:, a] += 1.0
        h_a, _ = tr(x_a, mask)
        change = (h_a[0, :n_ctx] - h[0, :n_ctx]).abs().amax(-1)  # (n_ctx,)
        assert (change > 1e-5).all(), f"context token {a} is not seen by all context tokens: {change}"


def test_masked_context_tokens_are_ignored():
    n_ctx, T_f, d = 5, 3, 16
    dec = _decoder(n_ctx, T_f, d)
    types = torch.tensor([0, 1, 1, 2, 2])
    ctx = torch.randn(1, n_ctx, d)
    mask = torch.tensor([[True, True, True, False, False]])
    base = dec(ctx, mask, types)
    ctx2 = ctx.clone()
    ctx2[:, 3:] = torch.randn(1, 2, d) * 100
    out = dec(ctx2, mask, types)
    torch.testing.assert_close(out.waypoints, base.waypoints, atol=1e-6, rtol=0)
    assert (out.fusion_attention[..., 1] == 0).all()
    assert (out.fusion_attention[..., 0] > 0).all()


def test_rotary_scores_depend_on_relative_position_only():
    g = torch.Generator().manual_seed(1)
    q, k = torch.randn(1, 1, 1, 8, generator=g), torch.randn(1, 1, 1, 8, generator=g)
    freqs = rotary_freqs(8, 16)

    def score(m: int, n: int) -> torch.Tensor:
        qm = apply_rotary_emb(q.expand(1, 1, 16, 8), freqs)[0, 0, m]
        kn = apply_rotary_emb(k.expand(1, 1, 16, 8), freqs)[0, 0, n]
        return qm @ kn

    torch.testing.assert_close(score(3, 1), score(7, 5), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(score(0, 0), (q @ k.transpose(-2, -1)).squeeze(), atol=1e-5, rtol=1e-5)
    assert (score(3, 1) - score(3, 2)).abs() > 1e-4
