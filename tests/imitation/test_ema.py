"""The weight average of ``d2p-rl imitate`` (``ema``): its update rule, swapping in and out, and a run that scores,
stores and resumes it."""

import pytest
import torch
from test_imitate import _cfg  # the tiny-run config of the training tests
from torch import nn

from d2p_rl.checkpoint import CheckpointError, load_checkpoint, load_state_strict
from d2p_rl.config import merge_config
from d2p_rl.imitation.dataset import ExpertDataset, split_by_route
from d2p_rl.imitation.ema import WeightAverage, ema_decay
from d2p_rl.imitation.train import ImitateConfig, imitate, validate
from d2p_rl.model import build_planner, load_planner_config


def _net() -> nn.Module:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4), nn.Linear(4, 2))
    net.register_buffer("const", torch.arange(3.0))
    return net


def test_decay_warms_up_then_holds():
    assert ema_decay(0, 0.999) == pytest.approx(0.1)
    assert ema_decay(10, 0.999) == pytest.approx(11 / 20)
    assert ema_decay(10_000, 0.999) == 0.999
    assert ema_decay(10, 0.3) == 0.3


def test_update_is_the_moving_average_of_the_weights():
    net = _net()
    avg = WeightAverage(net, decay=0.5)
    expected = {n: p.detach().clone() for n, p in net.named_parameters()}
    for step in range(4):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        avg.update(step)
        d = ema_decay(step, 0.5)
        for n, p in net.named_parameters():
            expected[n] = d * expected[n] + (1 - d) * p.detach()
    for n, a in avg.state_dict().items():
        torch.testing.assert_close(a, expected[n])


def test_applied_swaps_the_average_in_and_restores_the_live_weights():
    net = _net()
    avg = WeightAverage(net, decay=0.9)
    live = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        for a in avg.avg.values():
            a.add_(1.0)
    x = torch.randn(5, 3)
    with avg.applied():
        for n, p in net.named_parameters():
            torch.testing.assert_close(p, live[n] + 1.0)
        y_avg = net(x)
    for k, v in net.state_dict().items():
        assert torch.equal(v, live[k]), k
    state = avg.module_state()
    assert set(state) == set(live) and torch.equal(state["const"], live["const"])  # buffers from the live module
    other = _net()
    other.load_state_dict(state)
    torch.testing.assert_close(other(x), y_avg)


def test_a_run_scores_stores_and_resumes_the_average(data, tmp_path):
    summary = imitate(_cfg(max_steps=4, ema=0.9), out=tmp_path / "a", data=data)
    best, last = load_checkpoint(tmp_path / "a" / "best.pt"), load_checkpoint(tmp_path / "a" / "last.pt")
    assert best["averaged"] and not last["averaged"]
    for n, a in best["ema"].items():
        assert torch.equal(best["model"][n], a), n  # best.pt drives with the average
    assert any(not torch.equal(last["model"][n], a) for n, a in last["ema"].items())  # last.pt: the live weights
    # validation scored the average: re-validating best.pt's weights gives the run's best val ADE
    cfg = merge_config(ImitateConfig, {"model": ["tiny"], "val_fraction": 0.3})
    planner = build_planner(load_planner_config("tiny"))
    load_state_strict(planner, best["model"])
    ds = ExpertDataset(data, min_future=cfg.min_future)
    _, val_idx = split_by_route(ds, cfg.val_fraction, cfg.seed)
    res = validate(planner, ds, val_idx, 8, torch.device("cpu"))
    assert res["val/ade"] == pytest.approx(summary["best_val_ade"], rel=1e-5)
    # the live weights are those of the same run without the average (it does not touch training)
    imitate(_cfg(max_steps=4), out=tmp_path / "plain", data=data)
    plain = load_checkpoint(tmp_path / "plain" / "last.pt")
    for k in plain["model"]:
        torch.testing.assert_close(last["model"][k], plain["model"][k], rtol=1e-5, atol=1e-6)
    # resume: 2 steps + 2 more equals 4, the average included
    imitate(_cfg(max_steps=2, ema=0.9), out=tmp_path / "b", data=data)
    imitate(_cfg(max_steps=4, ema=0.9), out=tmp_path / "b", data=data, resume=tmp_path / "b")
    resumed = load_checkpoint(tmp_path / "b" / "last.pt")
    for k in last["ema"]:
        torch.testing.assert_close(resumed["ema"][k], last["ema"][k], rtol=1e-5, atol=1e-6)
    # a run started without the average cannot be resumed with one
    with pytest.raises(CheckpointError, match="ema=0.9.*no weight average"), pytest.warns(UserWarning, match="ema"):
        imitate(_cfg(max_steps=6, ema=0.9), out=tmp_path / "plain", data=data, resume=tmp_path / "plain")


def test_decay_out_of_range_is_named():
    with pytest.raises(ValueError, match=r"ema=1\.0 is out of range"):
        merge_config(ImitateConfig, {"ema": 1.0})
