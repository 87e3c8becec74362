"""Several candidate plans (``decoder.n_modes``): shapes, the best-scored plan drives, one mode is the paper's
head, the winner-takes-all loss, and a bad combination is refused."""

import pytest
import torch

from d2p_rl.imitation.losses import multiple_choice_loss, waypoint_l1
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.bench import random_observation


def _obs(batch: int = 4):
    return random_observation(batch, "cpu", torch.Generator().manual_seed(0))


def test_modes_have_their_shapes_and_the_best_scored_one_drives():
    planner = build_planner(load_planner_config("tiny+modes3")).eval()
    out = planner(_obs())
    B, T = 4, planner.cfg.t_future
    assert out.modes.shape == (B, 3, T, 2) and out.mode_logits.shape == (B, 3)
    best = out.mode_logits.argmax(-1)
    torch.testing.assert_close(out.waypoints, out.modes[torch.arange(B), best])
    assert not torch.allclose(out.modes[:, 0], out.modes[:, 1])  # distinct readouts


def test_one_mode_is_the_single_plan_head():
    cfg = load_planner_config("tiny")
    assert cfg.decoder.n_modes == 1
    planner = build_planner(cfg)
    out = planner(_obs())
    assert out.modes is None and out.mode_logits is None
    assert planner.head.score is None and planner.head.head.out_features == 2  # no new parameters


def test_the_scores_read_the_last_plan_token_only_after_the_whole_plan():
    """Changing an early plan query changes the scores (the last plan token attends to it) and never the
    earlier waypoints of any mode (hybrid mask: no plan query attends to a later one)."""
    planner = build_planner(load_planner_config("tiny+modes3")).eval()
    obs = _obs(2)
    base = planner(obs)
    with torch.no_grad():
        planner.head.plan_queries[4] += 1.0
    moved = planner(obs)
    torch.testing.assert_close(moved.modes[:, :, :4], base.modes[:, :, :4])
    assert not torch.allclose(moved.modes[:, :, 4:], base.modes[:, :, 4:])
    assert not torch.allclose(moved.mode_logits, base.mode_logits)


def test_multiple_choice_loss_regresses_only_the_nearest_mode():
    g = torch.Generator().manual_seed(1)
    target = torch.randn(3, 10, 2, generator=g)
    modes = torch.randn(3, 4, 10, 2, generator=g)
    modes[0, 2] = target[0] + 0.01  # sample 0: mode 2 is nearly the label
    modes = modes.requires_grad_()
    logits = torch.zeros(3, 4, requires_grad=True)
    l1, ce, best = multiple_choice_loss(modes, logits, target)
    assert best[0] == 2
    per_mode = (modes - target[:, None]).abs().sum(-1).mean(-1)  # (B, K)
    assert torch.equal(best, per_mode.argmin(-1))
    torch.testing.assert_close(l1, waypoint_l1(modes[torch.arange(3), best], target))
    torch.testing.assert_close(ce, torch.log(torch.tensor(4.0)))  # uniform scores
    (l1 + ce).backward()
    for b in range(3):
        for k in range(4):
            touched = bool(modes.grad[b, k].abs().sum() > 0)
            assert touched == (k == int(best[b]))
    assert (logits.grad[torch.arange(3), best] < 0).all()  # the scores move towards the best mode


def test_multiple_choice_loss_with_one_mode_is_the_l1():
    g = torch.Generator().manual_seed(2)
    target, pred = torch.randn(5, 10, 2, generator=g), torch.randn(5, 1, 10, 2, generator=g)
    mask = torch.rand(5, 10, generator=g) > 0.3
    w = torch.rand(5, generator=g)
    l1, ce, best = multiple_choice_loss(pred, torch.zeros(5, 1), target, mask, None, w)
    torch.testing.assert_close(l1, waypoint_l1(pred[:, 0], target, mask, None, w))
    assert float(ce) == 0.0 and best.eq(0).all()


def test_modes_need_the_ar_head():
    with pytest.raises(ValueError, match=r"decoder\.n_modes = 3 needs head = 'ar'"):
        load_planner_config("tiny+modes3", overrides=["head=mlp"])
    with pytest.raises(ValueError, match="n_modes"):
        load_planner_config("tiny", overrides=["decoder.n_modes=0"])
