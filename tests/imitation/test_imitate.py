"""Imitation training: end-to-end tiny run, overfitting, resume == uninterrupted, DDP gradients, checkpoints."""

import json
import os
import re
import shutil
import signal
import socket
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as tmp

from d2p_rl import spaces as S
from d2p_rl.checkpoint import CheckpointError, load_checkpoint, load_state_strict
from d2p_rl.config import ConfigError, load_config, merge_config, to_dict
from d2p_rl.envs.raster import VELOCITY_ZERO
from d2p_rl.imitation.augment import shows_kind
from d2p_rl.imitation.dataset import ExpertDataset, collate
from d2p_rl.imitation.losses import ade_fde, fit_maneuver_clusters, keyframes, starts
from d2p_rl.imitation.policy import planner_from_checkpoint
from d2p_rl.imitation.train import (
    ImitateConfig,
    Objective,
    batch_loader,
    combine_weights,
    imitate,
    plan_response,
    resolve_precision,
    scenario_weight_table,
    timing_line,
    validate,
)
from d2p_rl.model import build_planner, load_planner_config


def _cfg(**kw):
    base = {"model": ["tiny"], "epochs": 2, "batch_size": 8, "val_fraction": 0.3, "log_every": 1,
            "eval_benchmark": "", "loss": {"router_anneal_steps": 10}, "checkpoint_every": 1000}
    for k, v in kw.items():
        base[k] = v
    return merge_config(ImitateConfig, base)


def test_tiny_run_writes_checkpoints_and_metrics(data, tmp_path):
    summary = imitate(_cfg(max_steps=3), out=tmp_path, data=data)
    for f in ("config.yaml", "metrics.csv", "last.pt", "best.pt", "summary.json", "expert_activation.json",
              "expert_activation.png"):
        assert (tmp_path / f).is_file(), f
    assert list((tmp_path / "tb").glob("events.*"))
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    for key in ("train/l1", "train/router", "train/balance", "val/ade", "val/fde", "moe/ego/load_0",
                "moe/road/entropy"):
        assert key in header, key
    ckpt = load_checkpoint(tmp_path / "last.pt")
    for key in ("model", "optimizer", "scheduler", "step", "model_config", "kmeans_centres", "versions"):
        assert key in ckpt, key
    assert ckpt["step"] == summary["steps"] == 3
    assert ckpt["kmeans_centres"].shape[0] == 6
    # the wall-time breakdown: the data was given (no collection), one training, the whole run at least as long
    timing = json.loads((tmp_path / "summary.json").read_text())["timing"]
    assert "collect_s" not in timing and timing["dagger_collect_s"] == []
    assert len(timing["fit_s"]) == 1 and 0 < timing["fit_s"][0] <= timing["total_s"]
    assert timing_line(timing).startswith("imitate: ") and "training" in timing_line(timing)


def test_a_planner_with_several_plans_trains_and_logs_its_modes(data, tmp_path):
    imitate(_cfg(max_steps=3, model=["tiny", "modes3"]), out=tmp_path, data=data)
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    for key in ("train/mode_ce", "val/ade_min_modes", "val/mode_0", "val/mode_2"):
        assert key in header, key
    planner, _ = planner_from_checkpoint(tmp_path / "best.pt")
    assert planner.head.n_modes == 3


@pytest.mark.parametrize("head, model, channels, keys, absent", [
    ("road_aux", ["tiny", "road_aux"], ["vehicles", "vrus"],
     ("train/road_aux", "val/road_aux/vrus_recall", "val/road_aux/vehicles_precision"), None),
    ("ego_aux", ["tiny", "d2p_late", "ego_aux"], ["vrus"],
     ("train/ego_aux", "val/ego_aux/vrus_recall", "val/ego_aux/vrus_precision"), "val/road_aux"),
])
def test_a_planner_with_an_occupancy_head_trains_it_and_reports_it(data, tmp_path, head, model, channels, keys,
                                                                    absent):
    imitate(_cfg(max_steps=3, model=model), out=tmp_path, data=data)
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    for key in keys:
        assert key in header, key
    if absent is not None:
        assert not any(k.startswith(absent) for k in header)
    planner, _ = planner_from_checkpoint(tmp_path / "best.pt")
    assert getattr(planner, head) is not None and getattr(planner.cfg, head).channels == channels
    ds = ExpertDataset(data)
    batch = collate([ds[i] for i in range(8)])
    feats = torch.zeros(6, 4), torch.ones(4)
    off = replace(ImitateConfig().loss, **{f"{head}_weight": 0.0})
    _, parts, _ = Objective(planner, off, *feats, {"ego": 3, "road": 3})(batch, 0.0)
    assert f"train/{head}" not in parts  # weight 0: the head is not trained
    _, parts, _ = Objective(planner, ImitateConfig().loss, *feats, {"ego": 3, "road": 3})(batch, 0.0)
    assert float(parts[f"train/{head}"]) > 0


def test_loss_decreases_when_overfitting_a_fixed_batch(data):
    torch.manual_seed(0)
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(8)])
    feats = np.stack([ds[i]["curvature"].numpy() for i in range(len(ds))])
    c, s = fit_maneuver_clusters(feats.astype(np.float64), 6, 0)
    planner = build_planner(load_planner_config("tiny"))
    obj = Objective(planner, ImitateConfig().loss, torch.from_numpy(c), torch.from_numpy(s), {"ego": 3, "road": 3})
    opt = torch.optim.AdamW(planner.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss, parts, _ = obj(batch, 0.03)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(parts["train/l1"]))
    assert losses[-1] < 0.5 * losses[0]


@pytest.mark.parametrize("extra", [{}, {"rsu_dropout": 0.5, "ego_blackout": 0.5, "speed_dropout": 0.5,
                                         "shadow": {"p": 0.5}, "precision": "bf16", "num_workers": 1}],
                         ids=["plain", "augmented-bf16-loader"])
def test_resume_equals_uninterrupted(data, tmp_path, extra):
    imitate(_cfg(max_steps=3, **extra), out=tmp_path / "a", data=data)
    imitate(_cfg(max_steps=6, **extra), out=tmp_path / "a", data=data, resume=tmp_path / "a")
    imitate(_cfg(max_steps=6, **extra), out=tmp_path / "b", data=data)
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert a["step"] == b["step"] == 6
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6)
    rows_a = (tmp_path / "a" / "metrics.csv").read_text().splitlines()
    assert len([r for r in rows_a[1:] if r.split(",")[0] == "6"]) >= 1
    if extra:  # the options change the run (they are not ignored by the loop)
        imitate(_cfg(max_steps=6), out=tmp_path / "c", data=data)
        c = load_checkpoint(tmp_path / "c" / "last.pt")
        assert any(not torch.allclose(b["model"][k], c["model"][k]) for k in b["model"])


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_the_run_after_its_step_with_last_pt_written(data, tmp_path, monkeypatch, signum):
    """Ctrl-C or a kill between two checkpoints loses nothing: the step under way finishes, last.pt holds it, the
    run stops as interrupted, and --resume reaches the uninterrupted run."""
    import d2p_rl.imitation.train as train

    schedule = train.lambda_router

    def signal_at_step_3(step, *args):
        if step == 3:
            signal.raise_signal(signum)
        return schedule(step, *args)

    monkeypatch.setattr(train, "lambda_router", signal_at_step_3)
    before = signal.getsignal(signum)
    with pytest.raises(KeyboardInterrupt, match=r"after step 4; .*last\.pt holds it: continue the run with --resume"):
        imitate(_cfg(max_steps=6, num_workers=1), out=tmp_path / "a", data=data)  # checkpoint_every=1000
    assert load_checkpoint(tmp_path / "a" / "last.pt")["step"] == 4
    assert signal.getsignal(signum) == before  # the run gave the signal its handler back
    monkeypatch.setattr(train, "lambda_router", schedule)
    imitate(_cfg(max_steps=6, num_workers=1), out=tmp_path / "a", data=data, resume=tmp_path / "a")
    imitate(_cfg(max_steps=6), out=tmp_path / "b", data=data)
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6)


def test_a_signal_in_the_last_validation_stops_before_the_closing_work(data, tmp_path, monkeypatch):
    """Ctrl-C while the last epoch validates: the run does not go on to its closing report and evaluation."""
    import d2p_rl.imitation.train as train

    validate_and_keep_best = train._validate_and_keep_best

    def validate_then_signal(*args, **kwargs):
        result = validate_and_keep_best(*args, **kwargs)
        signal.raise_signal(signal.SIGTERM)
        return result

    monkeypatch.setattr(train, "_validate_and_keep_best", validate_then_signal)
    with pytest.raises(KeyboardInterrupt, match="after step 3"):
        imitate(_cfg(max_steps=3), out=tmp_path, data=data)
    assert load_checkpoint(tmp_path / "last.pt")["step"] == 3
    assert not (tmp_path / "summary.json").exists() and not (tmp_path / "expert_activation.json").exists()


def test_cli_resume_continues_the_run_it_names(data, tmp_path):
    """``d2p-rl imitate --resume RUN`` alone continues RUN as it was started: its config.yaml (with the overrides
    given then) and its --data, not the default recipe and a fresh collection; it reaches the uninterrupted run."""
    from d2p_rl.cli import main

    tiny = ["eval_benchmark=", "checkpoint_every=1000", "log_every=1", "batch_size=8"]
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["imitate", "--config", "smoke", "--data", str(data), "--out", str(a), "max_steps=3", *tiny]) == 0
    assert main(["imitate", "--resume", str(a), "max_steps=6"]) == 0
    assert main(["imitate", "--config", "smoke", "--data", str(data), "--out", str(b), "max_steps=6", *tiny]) == 0
    assert not (a / "data").exists()  # trained on the recorded dataset, collected none
    la, lb = load_checkpoint(a / "last.pt"), load_checkpoint(b / "last.pt")
    assert la["step"] == lb["step"] == 6 and la["config"]["data_dir"] == str(data)
    for k in lb["model"]:
        torch.testing.assert_close(la["model"][k], lb["model"][k], rtol=1e-5, atol=1e-6)
    # a resume that changes what a step learns continues (a way to branch a run), but says so, naming the key
    with pytest.warns(UserWarning, match=r"differs from the run's.*optim\.lr: 0\.001 -> 0\.0005.*max_steps"):
        assert main(["imitate", "--resume", str(a), "max_steps=8", "optim.lr=0.0005"]) == 0
    other = tmp_path / "other_data"
    shutil.copytree(data, other)
    with pytest.warns(UserWarning, match=re.escape(f"data_dir: '{data}' -> '{other}'")):  # so does another dataset
        imitate(load_config(ImitateConfig, "imitate", str(a / "config.yaml"), ["max_steps=9"]), resume=a, data=other)
    with pytest.raises(ConfigError, match="no config.yaml"):  # a folder that is no run
        imitate(_cfg(), resume=tmp_path / "none")


def test_resume_of_a_run_that_does_not_record_its_dataset(data, tmp_path):
    """A run written before ``data_dir`` existed (its config.yaml lacks the key) and trained on --data resumes only
    when told the dataset again, instead of collecting the default one into RUN/data."""
    imitate(_cfg(max_steps=2), out=tmp_path, data=data)
    cfg_file = tmp_path / "config.yaml"
    cfg_file.write_text("\n".join(line for line in cfg_file.read_text().splitlines()
                                  if not line.startswith("data_dir:")) + "\n")
    with pytest.raises(ConfigError, match="does not record its dataset.*--data"):
        imitate(_cfg(max_steps=4), resume=tmp_path)
    assert not (tmp_path / "data").exists()
    imitate(_cfg(max_steps=4), resume=tmp_path, data=data)
    assert load_checkpoint(tmp_path / "last.pt")["step"] == 4


def _assert_dropout_zeroes(batch: dict, key: str, drop: torch.Tensor, **masks: torch.Tensor) -> None:
    """The objective's plans under the augmentation ``masks`` equal the planner's with ``batch[key]`` zeroed on
    the samples of ``drop`` and the planner's own on the others, and the drop changes those plans."""
    planner = build_planner(load_planner_config("tiny")).eval()
    obj = Objective(planner, ImitateConfig().loss, torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3})
    with torch.no_grad():
        _, _, out = obj(batch, 0.0, **masks)
        full = planner({k: batch[k] for k in S.VEHICLE_OBS_KEYS})
        dropped = {k: batch[k] for k in S.VEHICLE_OBS_KEYS}
        dropped[key] = torch.zeros_like(batch[key])
        none = planner(dropped)
    torch.testing.assert_close(out.waypoints[drop], none.waypoints[drop], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.waypoints[~drop], full.waypoints[~drop], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(out.waypoints[drop], full.waypoints[drop], atol=1e-4)


def test_rsu_dropout_removes_the_road_stream_of_the_dropped_samples_only(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    batch["rsu_valid"] = torch.ones_like(batch["rsu_valid"])
    drop = torch.tensor([True, False, True, False, False, True])
    _assert_dropout_zeroes(batch, "rsu_valid", drop, rsu_drop=drop)


def test_speed_dropout_zeroes_the_speed_of_the_dropped_samples_only(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    batch["speed"] = torch.full_like(batch["speed"], 6.0)  # [m/s] every sample moving, so a drop shows
    drop = torch.tensor([False, True, True, False, True, False])
    _assert_dropout_zeroes(batch, "speed", drop, speed_drop=drop)
    assert torch.equal(batch["speed"], torch.full_like(batch["speed"], 6.0))  # the batch itself is untouched


def test_speed_dropout_keeps_the_keyframe_weights_of_the_true_speed(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    batch["speed"] = torch.full_like(batch["speed"], 6.0)  # moving: a dropped speed (0) would look standing
    planner = build_planner(load_planner_config("tiny")).eval()
    loss = replace(ImitateConfig().loss, keyframe_weight=3.0)
    key = keyframes(batch["speed"], batch["waypoints"], batch["waypoints_valid"], loss.keyframe_speed, S.POLICY_DT)
    key0 = keyframes(torch.zeros_like(batch["speed"]), batch["waypoints"], batch["waypoints_valid"],
                     loss.keyframe_speed, S.POLICY_DT)
    assert not torch.equal(key, key0)  # the batch tells the two weightings apart
    _assert_weighted_l1(planner, loss, batch, 1.0 + 2.0 * key.float(), speed_drop=torch.ones(6, dtype=torch.bool))


def _assert_weighted_l1(planner, loss, batch: dict, w: torch.Tensor, drop: torch.Tensor | None = None,
                        scenario_weight: torch.Tensor | None = None, speed_drop: torch.Tensor | None = None,
                        ) -> None:
    """The objective's L1 under ``loss`` is the ``w``-weighted mean of the per-sample L1, the default loss's the
    plain mean (every waypoint of ``batch`` valid)."""
    args = (torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3})
    with torch.no_grad():
        _, parts, out = Objective(planner, loss, *args, scenario_weight=scenario_weight)(batch, 0.0, drop,
                                                                                        speed_drop=speed_drop)
        _, plain, _ = Objective(planner, ImitateConfig().loss, *args)(batch, 0.0, drop, speed_drop=speed_drop)
    per_sample = (out.waypoints - batch["waypoints"]).abs().sum(-1).mean(-1) / 2  # (B,) all 10 valid
    torch.testing.assert_close(parts["train/l1"], (per_sample * w).sum() / w.sum(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(plain["train/l1"], per_sample.mean(), rtol=1e-5, atol=1e-6)


def _planner_ade(planner, ds: ExpertDataset, idx: list[int]) -> tuple[dict, torch.Tensor]:
    """The batch of ``idx`` and the planner's per-sample ADE on it, computed directly (validate's reference)."""
    batch = ds.batch(idx)
    with torch.no_grad():
        out = planner({k: batch[k] for k in S.VEHICLE_OBS_KEYS})
    ade, _ = ade_fde(out.waypoints, batch["waypoints"], batch["waypoints_valid"])
    return batch, ade


def test_scenario_weights_weight_the_l1_of_that_scenario_only(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    names = ds.scenario_names
    batch["scenario"] = torch.tensor([0, 1, 0, 1, 0, 1]) % len(names)
    planner = build_planner(load_planner_config("tiny")).eval()
    heavy = {names[0]: 5.0}
    table = scenario_weight_table(heavy, names)
    assert table.tolist() == [5.0] + [1.0] * (len(names) - 1)
    assert scenario_weight_table({}, names) is None
    _assert_weighted_l1(planner, replace(ImitateConfig().loss, scenario_weights=heavy), batch,
                        table[batch["scenario"]], scenario_weight=table)
    with pytest.raises(ConfigError, match=r"loss.scenario_weights names no_such_scene.*allowed: "):
        scenario_weight_table({"no_such_scene": 2.0}, names)
    with pytest.raises(ConfigError, match=r"loss.scenario_weights.ghost_pedestrian"):
        merge_config(ImitateConfig, overrides=["loss.scenario_weights.ghost_pedestrian=-1"])


def test_contrast_weight_weights_the_samples_where_the_rsu_matters_and_is_valid(data, tmp_path):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    batch["contrast_gap"] = torch.tensor([0.0, 2.0, 0.49, 0.5, 3.0, 1.0])
    batch["rsu_valid"] = torch.tensor([[1.0], [1.0], [1.0], [1.0], [0.0], [1.0]])  # sample 4: no RSU message
    drop = torch.tensor([False, False, False, False, False, True])  # sample 5: its RSU dropped in training
    planner = build_planner(load_planner_config("tiny")).eval()
    loss = replace(ImitateConfig().loss, contrast_weight=4.0, contrast_threshold=0.5)
    _assert_weighted_l1(planner, loss, batch, torch.tensor([1.0, 4.0, 1.0, 4.0, 1.0, 1.0]), drop)
    with pytest.raises(ValueError, match="loss.contrast_weight"):
        merge_config(ImitateConfig, overrides=["loss.contrast_weight=-1"])
    # the smoke data has no contrast policy: a weight other than 1 would weight nothing, so it is refused
    with pytest.raises(ConfigError, match=r"loss.contrast_weight=4.0 needs data collected with a contrast"):
        imitate(_cfg(max_steps=1, loss={"contrast_weight": 4.0}), out=tmp_path, data=data)


@pytest.mark.parametrize("how", ["product", "max"])
def test_weight_combine_takes_the_product_or_the_largest_weight_of_a_sample(data, how):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    batch["speed"] = torch.tensor([[5.0], [5.0], [6.0], [6.0], [5.0], [6.0]])  # [m/s]
    batch["waypoints"] = torch.stack([_motion(4.0, 0.0), _motion(4.0, 0.0), _motion(6.0, 6.0), _motion(6.0, 6.0),
                                      _motion(4.0, 0.0), _motion(6.0, 6.0)])  # stops (keyframes) and cruises
    batch["waypoints_valid"] = torch.ones(6, S.T_FUTURE, dtype=torch.bool)
    batch["contrast_gap"] = torch.tensor([2.0, 0.0, 2.0, 0.0, 2.0, 0.0])  # [m]
    batch["rsu_valid"] = torch.ones(6, 1)
    planner = build_planner(load_planner_config("tiny")).eval()
    loss = replace(ImitateConfig().loss, contrast_weight=4.0, keyframe_weight=3.0, weight_combine=how)
    key = keyframes(batch["speed"], batch["waypoints"], batch["waypoints_valid"], loss.keyframe_speed, S.POLICY_DT)
    assert key.tolist() == [True, True, False, False, True, False]
    both = 12.0 if how == "product" else 4.0  # a critical stop
    _assert_weighted_l1(planner, loss, batch, torch.tensor([both, 3.0, 4.0, 1.0, both, 1.0]))
    assert combine_weights([], how) is None


def test_label_without_rsu_contrast_trains_the_samples_without_an_rsu_message_on_the_contrast_plan(data, tmp_path):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    batch["contrast_waypoints"] = batch["waypoints"] + torch.tensor([1.0, -2.0])  # [m] another plan everywhere
    batch["contrast_valid"] = torch.ones(6, S.T_FUTURE, dtype=torch.bool)
    batch["contrast_valid"][3] = False  # sample 3: no contrast plan, keeps the expert's
    batch["contrast_gap"] = torch.tensor([2.0, 2.0, 0.0, 2.0, 2.0, 0.0])
    batch["rsu_valid"] = torch.tensor([[1.0], [0.0], [0.0], [0.0], [1.0], [1.0]])  # lost in the data: 1, 2, 3
    drop = torch.tensor([False, False, False, False, True, False])  # sample 4: dropped in training
    planner = build_planner(load_planner_config("tiny")).eval()
    loss = replace(ImitateConfig().loss, label_without_rsu="contrast", contrast_weight=4.0)
    args = (torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3})
    with torch.no_grad():
        _, parts, out = Objective(planner, loss, *args)(batch, 0.0, drop)
    swap = torch.tensor([False, True, True, False, True, False])
    target = torch.where(swap[:, None, None], batch["contrast_waypoints"], batch["waypoints"])
    per_sample = (out.waypoints - target).abs().sum(-1).mean(-1) / 2  # (B,) all 10 valid
    # critical (gap >= 0.5): sample 0 with its RSU message, 1 and 4 on the contrast plan without it; 3 has
    # neither an RSU message nor a contrast plan, so its expert label is not weighted
    w = torch.tensor([4.0, 4.0, 1.0, 1.0, 4.0, 1.0])
    torch.testing.assert_close(parts["train/l1"], (per_sample * w).sum() / w.sum(), rtol=1e-5, atol=1e-6)
    # the smoke data has no contrast plans: refused, naming the field
    with pytest.raises(ConfigError, match=r"loss.label_without_rsu=contrast needs the contrast policy's plans"):
        imitate(_cfg(max_steps=1, loss={"label_without_rsu": "contrast"}), out=tmp_path, data=data)
    with pytest.raises(ConfigError, match=r"loss.label_without_rsu.*allowed"):
        merge_config(ImitateConfig, overrides=["loss.label_without_rsu=ego"])


def test_weight_combine_max_refuses_a_weight_below_one():
    with pytest.raises(ConfigError, match=r"loss.weight_combine=max .*loss.scenario_weights.ghost_pedestrian=0.5"):
        merge_config(ImitateConfig, overrides=["loss.weight_combine=max", "loss.scenario_weights.ghost_pedestrian=0.5"])
    with pytest.raises(ConfigError, match=r"loss.weight_combine.*allowed"):
        merge_config(ImitateConfig, overrides=["loss.weight_combine=sum"])


def test_validation_reports_the_ade_of_the_rsu_critical_samples(data):
    ds = ExpertDataset(data, min_future=10).load_into_memory()
    gap = ds._mem["contrast_gap"]
    gap.copy_(torch.arange(len(gap)) % 3 == 0)  # every third frame "critical" (gap 1 m), as a contrast would mark
    idx = list(range(len(ds)))
    planner = build_planner(load_planner_config("tiny")).eval()
    res = validate(planner, ds, idx, 16, torch.device("cpu"), critical_threshold=0.5)
    batch, ade = _planner_ade(planner, ds, idx)
    crit = (batch["contrast_gap"] >= 0.5) & (batch["rsu_valid"][:, 0] > 0)
    assert 0 < int(crit.sum()) < len(idx) and res["val/rsu_critical_samples"] == int(crit.sum())
    assert res["val/ade/rsu_critical"] == pytest.approx(float(ade[crit].mean()), rel=1e-5)
    assert "val/ade/rsu_critical" not in validate(planner, ds, idx, 16, torch.device("cpu"))  # no contrast data


def _pedestrian_batch(ds: ExpertDataset, n: int) -> dict[str, torch.Tensor]:
    """n samples without pedestrians, then a pedestrian painted (every frame) into the ego raster of the first
    quarter, into the RSU raster only of the second (message valid), of the third with the message invalid."""
    batch = collate([ds[i] for i in range(n)])
    obs = {k: batch[k].clone() for k in S.VEHICLE_OBS_KEYS}
    e, r = S.EGO_CHANNELS.index("vrus"), S.RSU_CHANNELS.index("vrus")
    obs["bev"][:, :, e] = 0
    obs["rsu_bev"][:, :, r] = 0
    q = n // 4
    obs["bev"][:q, :, e, 20:40, 20:40] = 255  # a crowd: big enough to reach an untrained planner
    obs["rsu_bev"][q:3 * q, :, r, 20:40, 20:40] = 255
    obs["rsu_valid"][q:2 * q] = 1
    obs["rsu_valid"][2 * q:3 * q] = 0
    return obs


def test_plan_response_measures_the_plan_change_on_the_samples_that_show_the_kind(data):
    ds = ExpertDataset(data, min_future=10)
    obs = _pedestrian_batch(ds, 16)
    torch.manual_seed(0)
    d2p = build_planner(load_planner_config("tiny")).eval()
    change, ego = plan_response(d2p, obs, d2p(obs).waypoints, "vrus")
    # the ego quarter and the valid-RSU quarter; a pedestrian in an invalid message is not in the input
    assert ego.tolist() == [True] * 4 + [False] * 4
    assert change.shape == (8,) and bool((change > 0).all())  # both reach an untrained D2P planner
    erased = dict(obs)
    for key, channels in (("bev", S.EGO_CHANNELS), ("rsu_bev", S.RSU_CHANNELS)):  # erased by hand
        raster = obs[key].clone()
        drawn = raster[:, :, channels.index("vrus")] > 0  # (B, T, H, W)
        raster[:, :, channels.index("vrus")] = 0
        for c in ("vx", "vy"):
            raster[:, :, channels.index(c)][drawn] = VELOCITY_ZERO
        erased[key] = raster
    reference = (d2p(obs).waypoints - d2p(erased).waypoints).norm(dim=-1).mean(-1)[:8]  # (8,) by hand
    torch.testing.assert_close(change, reference, rtol=1e-5, atol=1e-6)
    single = build_planner(load_planner_config("tiny", "single")).eval()
    change, ego = plan_response(single, obs, single(obs).waypoints, "vrus")
    assert bool((change[:4] > 0).all())
    # it never reads the RSU raster: no change beyond float noise (the erased samples run as a sub-batch, whose
    # kernels can differ from the whole batch's: ~2e-8 m on an AVX-512 CPU; D2P's RSU-only change here is ~1e-5)
    torch.testing.assert_close(change[4:], torch.zeros(4), rtol=0, atol=1e-7)
    none = {**obs, "bev": erased["bev"], "rsu_bev": erased["rsu_bev"]}
    assert plan_response(d2p, none, d2p(none).waypoints, "vrus")[0].numel() == 0


def test_validation_reports_the_response_to_pedestrians(data):
    ds = ExpertDataset(data, min_future=10)
    idx = list(range(len(ds)))
    planner = build_planner(load_planner_config("tiny")).eval()
    res = validate(planner, ds, idx, 16, torch.device("cpu"), response_kind="vrus")
    batch = collate([ds[i] for i in idx])
    ego = shows_kind(batch["bev"], S.EGO_CHANNELS, "vrus")
    rsu = shows_kind(batch["rsu_bev"], S.RSU_CHANNELS, "vrus") & (batch["rsu_valid"].reshape(-1) > 0.5)
    assert res["val/response/vrus_samples"] == int(ego.sum()) > 0  # the smoke data has pedestrians ahead
    assert res["val/response/vrus_rsu_only_samples"] == int((rsu & ~ego).sum())
    assert res["val/response/vrus"] > 0.0
    assert not any(k.startswith("val/response") for k in validate(planner, ds, idx, 16, torch.device("cpu")))
    with pytest.raises(ConfigError, match=r"val_response.*allowed"):
        merge_config(ImitateConfig, overrides=["val_response=pedestrians"])


def _motion(start_speed: float, end_speed: float) -> torch.Tensor:
    """(10, 2) waypoints straight ahead whose speed goes linearly from start_speed to end_speed [m/s]."""
    v = torch.linspace(start_speed, end_speed, S.T_FUTURE)
    return torch.stack([torch.cumsum(v * S.POLICY_DT, 0), torch.zeros(S.T_FUTURE)], dim=-1)


def test_keyframes_are_starts_from_standstill_and_stops_with_a_complete_plan():
    # (speed now, plan) per sample: start, stop, cruise, stand, start with a missing waypoint, the edge speed
    speed = torch.tensor([[0.0], [5.0], [5.0], [0.0], [0.0], [0.5], [0.49]])
    wp = torch.stack([_motion(0.5, 3.0), _motion(4.0, 0.0), _motion(5.0, 5.0), _motion(0.0, 0.0),
                      _motion(0.5, 3.0), _motion(0.5, 0.45), _motion(0.5, 0.6)])
    valid = torch.ones(7, S.T_FUTURE, dtype=torch.bool)
    valid[4, -1] = False
    key = keyframes(speed, wp, valid, still_speed=0.5, dt=S.POLICY_DT)
    # sample 5: moving at the threshold, the plan ends just below it (a stop); sample 6: the converse (a start)
    assert key.tolist() == [True, True, False, False, False, True, True]


def test_keyframes_with_a_speed_change_add_the_plans_that_brake_or_speed_up_while_moving():
    # (speed now, plan): brake 8 -> 4, speed up 4 -> 7, cruise 6 -> 5, start, stand, brake 8 -> 4 with a
    # missing waypoint; the end speed is the last step's (linspace from the first speed to the last)
    speed = torch.tensor([[8.0], [4.0], [6.0], [0.0], [0.0], [8.0]])
    wp = torch.stack([_motion(8.0, 4.0), _motion(4.0, 7.0), _motion(6.0, 5.0), _motion(0.5, 3.0),
                      _motion(0.0, 0.0), _motion(8.0, 4.0)])
    valid = torch.ones(6, S.T_FUTURE, dtype=torch.bool)
    valid[5, 3] = False
    off = keyframes(speed, wp, valid, still_speed=0.5, dt=S.POLICY_DT)
    assert off.tolist() == [False, False, False, True, False, False]  # 0 = starts and stops only
    on = keyframes(speed, wp, valid, still_speed=0.5, dt=S.POLICY_DT, speed_change=2.0)
    assert on.tolist() == [True, True, False, True, False, False]
    assert keyframes(speed, wp, valid, 0.5, S.POLICY_DT, speed_change=3.5).tolist() == [True, False, False, True,
                                                                                        False, False]


def test_keyframe_weight_weights_the_starts_and_stops(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(4)])
    batch["speed"] = torch.tensor([[0.0], [5.0], [5.0], [0.0]])
    batch["waypoints"] = torch.stack([_motion(0.5, 3.0), _motion(4.0, 0.0), _motion(5.0, 5.0),
                                      _motion(0.0, 0.0)])
    planner = build_planner(load_planner_config("tiny")).eval()
    loss = replace(ImitateConfig().loss, keyframe_weight=3.0)
    _assert_weighted_l1(planner, loss, batch, torch.tensor([3.0, 3.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="loss.keyframe_weight"):
        merge_config(ImitateConfig, overrides=["loss.keyframe_weight=-1"])
    with pytest.raises(ValueError, match="loss.keyframe_speed"):
        merge_config(ImitateConfig, overrides=["loss.keyframe_speed=-0.5"])
    # with a speed change the cruise 5 -> 5 stays 1, a brake 5 -> 2 now weighs 3 too
    batch["waypoints"][2] = _motion(5.0, 2.0)
    _assert_weighted_l1(planner, replace(loss, keyframe_speed_change=2.0), batch, torch.tensor([3.0, 3.0, 3.0, 1.0]))
    _assert_weighted_l1(planner, loss, batch, torch.tensor([3.0, 3.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="loss.keyframe_speed_change"):
        merge_config(ImitateConfig, overrides=["loss.keyframe_speed_change=-1"])


def test_start_weight_weights_the_starts_from_standstill_only_on_top_of_the_keyframe_weight(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(5)])
    batch["speed"] = torch.tensor([[0.0], [5.0], [0.0], [0.0], [0.2]])
    # a start, a stop, standing on, a start with a missing waypoint, a slow creep that speeds up (a start too)
    batch["waypoints"] = torch.stack([_motion(0.5, 3.0), _motion(4.0, 0.0), _motion(0.0, 0.0), _motion(0.5, 3.0),
                                      _motion(0.2, 2.0)])
    start = starts(batch["speed"], batch["waypoints"], batch["waypoints_valid"], 0.5, S.POLICY_DT)
    assert start.tolist() == [True, False, False, True, True]
    valid = batch["waypoints_valid"].clone()
    valid[3, -1] = False
    assert starts(batch["speed"], batch["waypoints"], valid, 0.5, S.POLICY_DT).tolist() == [True, False, False,
                                                                                           False, True]
    key = keyframes(batch["speed"], batch["waypoints"], batch["waypoints_valid"], 0.5, S.POLICY_DT)
    assert bool((start <= key).all())  # every start is a keyframe
    planner = build_planner(load_planner_config("tiny")).eval()
    loss = replace(ImitateConfig().loss, start_weight=4.0)
    _assert_weighted_l1(planner, loss, batch, torch.tensor([4.0, 1.0, 1.0, 4.0, 4.0]))
    _assert_weighted_l1(planner, replace(loss, keyframe_weight=3.0), batch, torch.tensor([12.0, 3.0, 1.0, 12.0, 12.0]))
    with pytest.raises(ValueError, match="loss.start_weight"):
        merge_config(ImitateConfig, overrides=["loss.start_weight=-1"])


def test_validation_reports_the_ade_of_the_start_and_stop_keyframes(data):
    ds = ExpertDataset(data, min_future=10).load_into_memory()
    ds._mem["speed"][::3] = 0.0  # every third frame stands still: those whose plan ends moving are starts
    ds._mem["speed"][1::3] = 5.0
    ds._mem["waypoints"][1::3] = _motion(4.0, 0.0)  # every third frame moves and its plan stops: stops
    idx = list(range(len(ds)))
    planner = build_planner(load_planner_config("tiny")).eval()
    res = validate(planner, ds, idx, 16, torch.device("cpu"), keyframe_speed=0.5)
    batch, ade = _planner_ade(planner, ds, idx)
    key = keyframes(batch["speed"], batch["waypoints"], batch["waypoints_valid"], 0.5, S.POLICY_DT)
    start = key & (batch["speed"][:, 0] < 0.5)
    stop = key & (batch["speed"][:, 0] >= 0.5)
    assert res["val/keyframe_start_samples"] == int(start.sum()) > 0
    assert res["val/keyframe_stop_samples"] == int(stop.sum()) > 0
    assert res["val/ade/keyframe_start"] == pytest.approx(float(ade[start].mean()), rel=1e-5)
    assert res["val/ade/keyframe_stop"] == pytest.approx(float(ade[stop].mean()), rel=1e-5)
    assert "val/keyframe_stop_samples" not in validate(planner, ds, idx, 16, torch.device("cpu"))


def test_bf16_autocast_keeps_waypoints_in_fp32(data):
    ds = ExpertDataset(data, min_future=10)
    obs = {k: v for k, v in collate([ds[i] for i in range(4)]).items() if k in S.VEHICLE_OBS_KEYS}
    planner = build_planner(load_planner_config("tiny")).eval()
    with torch.no_grad():
        ref = planner(obs).waypoints
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = planner(obs).waypoints
    assert out.dtype == torch.float32
    assert (out - ref).abs().max() < 0.05 * (1.0 + ref.abs().max())


def test_batch_loader_workers_yield_the_same_batches(data):
    ds = ExpertDataset(data)
    batches = [np.arange(i, i + 4) for i in range(0, 12, 4)]
    for x, y in zip(batch_loader(ds, batches, 0), batch_loader(ds, batches, 1), strict=True):
        assert set(x) == set(y)
        for k in x:
            assert torch.equal(x[k], y[k]), k


def test_init_starts_from_the_checkpoints_weights_and_maneuver_clusters(data, tmp_path):
    imitate(_cfg(max_steps=2), out=tmp_path / "a", data=data)
    start = load_checkpoint(tmp_path / "a" / "last.pt")
    # lr 0: the fine-tune's only step leaves the weights where init put them (AdamW's decay is lr-scaled too)
    imitate(_cfg(max_steps=1, init=str(tmp_path / "a" / "last.pt"), optim={"lr": 0.0, "warmup_steps": 0}),
            out=tmp_path / "b", data=data)
    tuned = load_checkpoint(tmp_path / "b" / "last.pt")
    assert tuned["step"] == 1
    for key, value in start["model"].items():
        torch.testing.assert_close(tuned["model"][key], value, rtol=0, atol=0, msg=key)
    torch.testing.assert_close(tuned["kmeans_centres"], start["kmeans_centres"], rtol=0, atol=0)
    fresh = load_checkpoint(imitate(_cfg(max_steps=1, optim={"lr": 0.0, "warmup_steps": 0}), out=tmp_path / "c",
                                    data=data)["out"] + "/last.pt")
    assert any(not torch.equal(fresh["model"][k], v) for k, v in start["model"].items())  # init did something


def test_init_refuses_a_missing_file_and_a_checkpoint_of_another_model(data, tmp_path):
    with pytest.raises(ConfigError, match="init="):
        imitate(_cfg(max_steps=1, init=str(tmp_path / "nothing.pt")), out=tmp_path / "x", data=data)
    imitate(_cfg(max_steps=1), out=tmp_path / "a", data=data)
    with pytest.raises(CheckpointError, match="shape mismatch"):
        imitate(_cfg(max_steps=1, init=str(tmp_path / "a" / "last.pt"), model_overrides=["d_model=32"]),
                out=tmp_path / "b", data=data)


def test_extra_data_trains_on_every_dataset_given(data, tmp_path):
    one = imitate(_cfg(max_steps=1), out=tmp_path / "one", data=data)
    two = imitate(_cfg(max_steps=1, extra_data=[str(data)]), out=tmp_path / "two", data=data)
    assert two["train_samples"] == 2 * one["train_samples"]  # each dataset split by its own routes, same seed
    with pytest.raises(ConfigError, match=r"extra_data\[0\]"):
        imitate(_cfg(max_steps=1, extra_data=[str(tmp_path)]), out=tmp_path / "bad", data=data)


def test_checkpoint_of_another_model_config_names_mismatched_keys(data, tmp_path):
    imitate(_cfg(max_steps=1), out=tmp_path, data=data)
    other = build_planner(load_planner_config("tiny", overrides=["d_model=32"]))
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_state_strict(other, load_checkpoint(tmp_path / "last.pt")["model"])
    single = build_planner(load_planner_config("tiny+single"))
    with pytest.raises(CheckpointError, match="unexpected keys"):
        load_state_strict(single, load_checkpoint(tmp_path / "last.pt")["model"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, root, out_dir):
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    grads = _grads(root, slice(rank * 4, (rank + 1) * 4), ddp=True)
    if rank == 0:
        torch.save(grads, os.path.join(out_dir, "ddp.pt"))
    dist.destroy_process_group()


def _grads(root, rows, ddp=False):
    torch.manual_seed(0)
    ds = ExpertDataset(root, min_future=10)
    batch = collate([ds[i] for i in range(8)[rows]])
    planner = build_planner(load_planner_config("tiny"))
    loss_cfg = merge_config(ImitateConfig, {"loss": {"lambda_moe": 0.0}}).loss
    obj = Objective(planner, loss_cfg, torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3})
    model = torch.nn.parallel.DistributedDataParallel(obj, find_unused_parameters=True) if ddp else obj
    loss, _, _ = model(batch, 0.03)
    loss.backward()
    return {n: p.grad.clone() for n, p in planner.named_parameters() if p.grad is not None}


def test_ddp_two_processes_match_single_process_gradients(data, tmp_path):
    port = _free_port()
    tmp.spawn(_ddp_worker, args=(2, port, str(data), str(tmp_path)), nprocs=2, join=True)
    ddp = torch.load(tmp_path / "ddp.pt")
    single = _grads(data, slice(0, 8))
    assert set(ddp) == set(single)
    for k in single:
        torch.testing.assert_close(ddp[k], single[k], rtol=1e-4, atol=1e-6)


def test_bad_config_values_are_named():
    with pytest.raises(ValueError, match="loss.router_label"):
        merge_config(ImitateConfig, {"loss": {"router_label": "fuzzy"}})
    with pytest.raises(ValueError, match="batch_size"):
        merge_config(ImitateConfig, {"batch_size": 0})
    assert resolve_precision("fp32", torch.device("cpu")) == "fp32"
    assert resolve_precision("auto", torch.device("cpu")) in ("fp32", "bf16")
    with pytest.raises(ValueError, match="precision.*fp32.*bf16"):
        merge_config(ImitateConfig, {"precision": "fp16"})
    with pytest.raises(ValueError, match="rsu_dropout"):
        merge_config(ImitateConfig, {"rsu_dropout": 1.5})
    with pytest.raises(ValueError, match="ego_blackout"):
        merge_config(ImitateConfig, {"ego_blackout": -0.1})
    with pytest.raises(ValueError, match="speed_dropout"):
        merge_config(ImitateConfig, {"speed_dropout": 2.0})
    with pytest.raises(ValueError, match="num_workers"):
        merge_config(ImitateConfig, {"num_workers": -1})
    assert S.T_FUTURE == 10


def test_single_baseline_is_trained_exactly_like_the_default():
    """configs/imitate/single.yaml repeats default.yaml (the loader has no inheritance): only the model differs."""
    default, single = (to_dict(load_config(ImitateConfig, "imitate", name)) for name in ("default", "single"))
    assert single.pop("model") == ["default", "single", "ego_aux"]
    assert default.pop("model") == ["default", "d2p_late", "ego_aux", "late_sync", "late_align"]
    assert single == default


def _data_drawn_with(data, root, margin: float):
    """A copy of ``data`` whose manifest says its rasters were drawn with ``env.vru_margin=margin``."""
    import json
    import shutil

    shutil.copytree(data, root)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["config"]["env"]["vru_margin"] = margin
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def test_checkpoint_records_how_its_rasters_were_drawn_and_the_env_must_draw_them_so(data, tmp_path):
    from d2p_rl.envs import V2XParallelEnv
    from d2p_rl.envs.config import EnvConfig
    from d2p_rl.evaluate import EvalConfig, evaluate_checkpoint
    from d2p_rl.imitation.policy import PlannerPolicy, drawn_for, observation_settings

    grown = _data_drawn_with(data, tmp_path / "grown", 1.0)
    imitate(_cfg(max_steps=1), out=tmp_path / "run", data=grown)
    for name in ("best.pt", "last.pt"):
        assert observation_settings(load_checkpoint(tmp_path / "run" / name)) == {
            "vru_margin": 1.0, "route_priority": 0.0, "intent": "none", "intent_horizon": 30.0, "intent_width": 2.0}
    before = {"vru_margin": 0.0, "route_priority": 0.0, "intent": "none", "intent_horizon": 30.0, "intent_width": 2.0}
    assert observation_settings({}) == before  # from before they were recorded
    assert observation_settings({"observation": {"vru_margin": 1.0}}) == {**before, "vru_margin": 1.0}
    with pytest.raises(ValueError, match="drawn with share_plans, which this version does not draw"):
        observation_settings({"observation": {"share_plans": 1.0}})
    # a planner never drives rasters drawn otherwise than those it was trained on
    policy = PlannerPolicy.from_checkpoint(tmp_path / "run" / "best.pt")
    with pytest.raises(ValueError, match=r"env.vru_margin=1; this env draws env.vru_margin=0"):
        policy.reset(V2XParallelEnv(EnvConfig(scenario="ghost_pedestrian")))
    policy.reset(V2XParallelEnv(drawn_for(EnvConfig(scenario="ghost_pedestrian"), policy.observation, "test")))
    # ... and evaluate draws them so by itself (the policy's reset would raise otherwise)
    cfg = load_config(EvalConfig, "evaluate", "smoke", ["benchmark=smoke"])
    assert cfg.env.vru_margin == 0.0
    summary = evaluate_checkpoint(cfg, tmp_path / "run" / "best.pt", tmp_path / "eval")
    assert summary["n_failed"] == 0 and summary["n_routes"] > 0
    # two datasets drawn differently cannot train one planner
    with pytest.raises(ConfigError, match="env.vru_margin"):
        imitate(_cfg(max_steps=1, extra_data=[str(data)]), out=tmp_path / "mixed", data=grown)


def test_sigterm_to_the_process_group_in_the_closing_evaluation_and_the_resume_that_finishes_it(data, tmp_path,
                                                                                                group_sigterm):
    """A scheduler's SIGTERM while the trained run evaluates itself (pool workers included): the run stops naming
    ``imitate --resume``, and the resumed run finishes that evaluation without training again, writing the summary,
    validation and expert-activation report an uninterrupted run writes."""
    from d2p_rl.cli import main

    run, ref = tmp_path / "run", tmp_path / "ref"
    args = ["--config", "smoke", "--data", str(data), "eval_workers=2"]
    err = group_sigterm(["imitate", *args, "--out", str(run)], tmp_path,
                        lambda: (run / "eval" / "routes.jsonl").is_file())
    assert f"continue with d2p-rl imitate --resume {run}" in err
    assert not (run / "summary.json").exists()
    last = load_checkpoint(run / "last.pt")
    assert main(["imitate", "--resume", str(run)]) == 0
    assert load_checkpoint(run / "last.pt")["step"] == last["step"]
    assert main(["imitate", *args, "--out", str(ref)]) == 0
    a, b = (json.loads((d / "summary.json").read_text()) for d in (run, ref))
    assert a["eval"]["ds"] == b["eval"]["ds"] and a["eval"]["n_routes"] == b["eval"]["n_routes"]
    assert a["val/ade"] == pytest.approx(b["val/ade"], rel=1e-5)
    ea, eb = (json.loads((d / "expert_activation.json").read_text()) for d in (run, ref))
    assert ea and ea.keys() == eb.keys() and all(ea[k]["counts"] == eb[k]["counts"] for k in ea)
    assert not (run / "eval" / "routes.jsonl").exists()
