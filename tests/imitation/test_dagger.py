"""DAgger: the learner drives, the expert labels; several datasets train as one; rounds resume."""

import json

import numpy as np
import pytest
import torch

from d2p_rl.checkpoint import load_checkpoint
from d2p_rl.config import ConfigError, load_config, merge_config, to_dict
from d2p_rl.envs import POLICIES, V2XParallelEnv
from d2p_rl.imitation.collect import CollectConfig, DriverMix, collect, episode_spec, without_rsu
from d2p_rl.imitation.dataset import ROUTE_BLOCK, ConcatExpertDataset, ExpertDataset, split_by_route
from d2p_rl.imitation.policy import PlannerPolicy
from d2p_rl.imitation.train import ImitateConfig, epoch_train_indices, imitate, timing_line


@pytest.fixture()
def driver(tiny_checkpoint):
    return tiny_checkpoint


def _dagger_cfg(driver, **kw) -> CollectConfig:
    data = {"episodes": 1, "seed": 3, "scenarios": ["occluded_crossing"], "env": {"n_vehicles": 2, "duration": 3.0},
            "latency_ms": [0], "packet_loss": [0.0, 0.0], "pose_noise": [0.0, 0.0], "perturb": {"prob": 0.0},
            "driver": str(driver), "driver_mix": 0.5}
    data.update(kw)
    return merge_config(CollectConfig, data, origin="test")


def test_driver_mix_is_seeded_and_segment_constant():
    expert = {"vehicle_0": np.zeros((10, 2), np.float32), "vehicle_1": np.zeros((10, 2), np.float32)}
    learner = {a: np.ones((10, 2), np.float32) for a in expert}
    a, b = DriverMix(0.5, 1.0, seed=7), DriverMix(0.5, 1.0, seed=7)
    def run(mix: DriverMix) -> list[list[float]]:
        return [[float(w[0, 0]) for w in mix(t, expert, learner).values()] for t in range(20)]

    picks = run(a)
    assert picks == run(b)
    for seg in range(4):  # 1 s = 5 policy steps: one driver per vehicle per segment
        assert all(picks[seg * 5 + k] == picks[seg * 5] for k in range(5))
    assert {p for row in picks for p in row} == {0.0, 1.0}
    assert all(float(DriverMix(1.0, 1.0, 0)(0, expert, learner)[v][0, 0]) == 0.0 for v in expert)
    assert all(float(DriverMix(0.0, 1.0, 0)(0, expert, learner)[v][0, 0]) == 1.0 for v in expert)


def _replay_labels(cfg: CollectConfig, learner: PlannerPolicy, blind: bool = False) -> dict:
    """The expert's plans along the episode that ``learner`` drives alone (reading no RSU message if ``blind``)."""
    spec = episode_spec(cfg, 0)
    env = V2XParallelEnv(spec.env, spec.channel)
    expert = POLICIES["expert"]()
    obs, _ = env.reset(seed=spec.env_seed)
    learner.reset(env)
    labels = {}
    while env.agents:
        plans = expert.act(env, obs)
        labels.update({(a, env.step_count): w for a, w in plans.items()})
        seen = {a: without_rsu(o) if blind and a in env.vehicles else o for a, o in obs.items()}
        obs, *_ = env.step(learner.act(env, seen))
    return labels


@pytest.mark.parametrize("window", [1, 4])
def test_learner_drives_and_expert_plans_are_the_labels(driver, tmp_path, window):
    """The learner (with its temporal ensembling, dagger.ensemble) drives; the expert's plans are the labels."""
    cfg = _dagger_cfg(driver, driver_mix=0.0, driver_ensemble={"window": window, "decay": 0.2})
    collect(cfg, out=tmp_path)
    # replay: the learner's plans are executed, the expert's are recorded
    labels = _replay_labels(cfg, PlannerPolicy.from_checkpoint(driver, ensemble=cfg.driver_ensemble))
    ds = ExpertDataset(tmp_path, min_future=1)
    assert len(ds) == len(labels)
    for i in range(len(ds)):
        item = ds[i]
        key = (f"vehicle_{int(item['vehicle'])}", int(item["step"]))
        np.testing.assert_array_equal(item["waypoints"].numpy(), labels[key])
    if window > 1:  # the ensemble changed where the learner drove, hence the labels
        raw = _replay_labels(cfg, PlannerPolicy.from_checkpoint(driver))
        assert any(not np.array_equal(raw[k], labels[k]) for k in labels if k in raw)
    meta = json.loads(next((tmp_path / "episodes").glob("*/episode.json")).read_text())
    assert meta["learner_fraction"] == 1.0
    assert meta["learner_without_rsu"] == []


def test_driver_without_rsu_reads_no_message_while_the_data_keep_it(driver, tmp_path):
    """dagger.rsu_dropout: the learner drives as if no RSU message came; the recorded frames hold the message it
    did not read, and the expert's plans from the states it reached are the labels."""
    cfg = _dagger_cfg(driver, driver_mix=0.0, driver_rsu_dropout=1.0)
    collect(cfg, out=tmp_path)
    labels = _replay_labels(cfg, PlannerPolicy.from_checkpoint(driver), blind=True)
    ds = ExpertDataset(tmp_path, min_future=1)
    assert len(ds) == len(labels)
    valid = []
    for i in range(len(ds)):
        item = ds[i]
        np.testing.assert_array_equal(item["waypoints"].numpy(),
                                      labels[(f"vehicle_{int(item['vehicle'])}", int(item["step"]))])
        valid.append(float(item["rsu_valid"]))
    assert max(valid) == 1.0  # a perfect link: the messages are in the data
    meta = json.loads(next((tmp_path / "episodes").glob("*/episode.json")).read_text())
    assert meta["learner_without_rsu"] == ["vehicle_0", "vehicle_1"]
    # the blind driver went elsewhere than the one reading the RSU (the tiny planner's road stream moves its plan)
    seeing = _replay_labels(cfg, PlannerPolicy.from_checkpoint(driver))
    assert any(not np.array_equal(seeing[k], labels[k]) for k in labels if k in seeing)
    with pytest.raises(ValueError, match="driver_rsu_dropout"):
        _dagger_cfg(driver, driver_rsu_dropout=-0.1)


def test_driver_needs_plan_labels_and_an_existing_checkpoint(driver, tmp_path):
    with pytest.raises(ConfigError, match="labels=plan"):
        _dagger_cfg(driver, labels="future")
    with pytest.raises(ConfigError, match="not found"):
        _dagger_cfg(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="driver_mix"):
        _dagger_cfg(driver, driver_mix=1.5)


def test_concat_dataset_keeps_routes_distinct_and_splits_per_part(tmp_path):
    smoke = load_config(CollectConfig, "collect", "smoke")
    collect(smoke, out=tmp_path / "a")
    collect(merge_config(CollectConfig, {**to_dict(smoke), "seed": 9}), out=tmp_path / "b")
    a, b = ExpertDataset(tmp_path / "a"), ExpertDataset(tmp_path / "b")
    both = ConcatExpertDataset([a, b])
    assert len(both) == len(a) + len(b)
    assert set(both.route_ids[:len(a)].tolist()) == set(a.route_ids.tolist())
    assert set(both.route_ids[len(a):].tolist()) == {r + ROUTE_BLOCK for r in b.route_ids.tolist()}
    j = len(a) + 3
    item = both[j]
    assert int(item["route_id"]) == int(b[3]["route_id"]) + ROUTE_BLOCK
    assert torch.equal(item["bev"], b[3]["bev"])
    np.testing.assert_array_equal(both.column("curvature", [1, j]), np.stack([a.column("curvature", [1])[0],
                                                                               b.column("curvature", [3])[0]]))
    train_a, val_a = split_by_route(a, 0.3, seed=0)
    train, val = split_by_route(both, 0.3, seed=0)
    assert [i for i in val if i < len(a)] == val_a and [i for i in train if i < len(a)] == train_a  # stable
    assert set(train).isdisjoint(val) and len(train) + len(val) == len(both)
    with pytest.raises(IndexError):
        both[len(both)]


def test_dagger_round_trains_on_both_datasets_and_resumes(tmp_path):
    base = {"model": ["tiny"], "data": "smoke", "epochs": 1, "batch_size": 8, "val_fraction": 0.3, "log_every": 1,
            "eval_benchmark": "", "loss": {"router_anneal_steps": 10}, "checkpoint_every": 1000,
            "dagger": {"rounds": 1, "episodes": 2, "epochs": 1, "ensemble": {"window": 3, "decay": 0.5},
                       "rsu_dropout": 0.5}}
    cfg = merge_config(ImitateConfig, base)
    summary = imitate(cfg, out=tmp_path)
    for f in ("round_0/best.pt", "round_0/summary.json", "dagger_1/manifest.json", "best.pt", "last.pt",
              "metrics.csv", "summary.json", "config.yaml"):
        assert (tmp_path / f).is_file(), f
    assert summary["dagger"]["datasets"] == [str(tmp_path / "data"), str(tmp_path / "dagger_1")]
    # where the time went, phase by phase: they add up to no more than the whole run
    timing = summary["timing"]
    assert timing == json.loads((tmp_path / "summary.json").read_text())["timing"]
    phases = [timing["collect_s"], *timing["fit_s"], *timing["dagger_collect_s"]]
    assert len(phases) == 4 and all(p > 0 for p in phases) and sum(phases) <= timing["total_s"]
    manifest = json.loads((tmp_path / "dagger_1" / "manifest.json").read_text())
    assert manifest["config"]["driver"] == str(tmp_path / "round_0" / "best.pt")
    # dagger.ensemble reached it
    assert manifest["config"]["driver_ensemble"] == {"window": 3, "decay": 0.5, "fusion": "mean"}
    assert manifest["config"]["driver_rsu_dropout"] == 0.5  # dagger.rsu_dropout reached it (default 0: off)
    assert merge_config(ImitateConfig, {}).dagger.rsu_dropout == 0.0
    with pytest.raises(ValueError, match="dagger.rsu_dropout"):
        merge_config(ImitateConfig, {"dagger": {"rsu_dropout": 1.5}})
    r0, final = load_checkpoint(tmp_path / "round_0" / "best.pt"), load_checkpoint(tmp_path / "last.pt")
    assert torch.equal(r0["kmeans_centres"], final["kmeans_centres"])  # the round kept the maneuver clusters
    n_union = len(ExpertDataset(tmp_path / "data")) + len(ExpertDataset(tmp_path / "dagger_1"))
    assert summary["train_samples"] + summary["val_samples"] == n_union
    assert merge_config(ImitateConfig, {}, []).dagger.rounds >= 0
    assert "dagger" in (tmp_path / "config.yaml").read_text()  # the run's config, not the round's
    # resume after the final round was lost: round 0 and the DAgger data are kept, the round redone
    mtime = (tmp_path / "round_0" / "best.pt").stat().st_mtime_ns
    for f in ("last.pt", "best.pt", "summary.json"):
        (tmp_path / f).unlink()
    again = imitate(cfg, resume=tmp_path)
    assert (tmp_path / "round_0" / "best.pt").stat().st_mtime_ns == mtime
    assert again["timing"]["fit_s"][0] is None and again["timing"]["fit_s"][1] > 0  # round 0 was finished
    assert "behaviour cloning skipped" in timing_line(again["timing"])
    assert (tmp_path / "best.pt").is_file() and again["train_samples"] == summary["train_samples"]
    # --data given and RUN does not exist yet: the run creates it
    # (with dagger.replay: each epoch of the round trains on all new samples and half of the earlier ones;
    # with dagger.start_weight the round's loss weighs the starts so, behaviour cloning's keeps loss.start_weight)
    fresh = tmp_path / "new" / "run"
    half = imitate(merge_config(ImitateConfig, {**base, "dagger": {"rounds": 1, "episodes": 1, "epochs": 1,
                                                                   "replay": 0.5, "start_weight": 4.0}}),
                   out=fresh, data=tmp_path / "data")
    assert load_checkpoint(fresh / "round_0" / "best.pt")["config"]["loss"]["start_weight"] == 1.0
    assert load_checkpoint(fresh / "best.pt")["config"]["loss"]["start_weight"] == 4.0
    assert load_checkpoint(tmp_path / "best.pt")["config"]["loss"]["start_weight"] == 1.0  # None: the loss's own
    with pytest.raises(ValueError, match="dagger.start_weight"):
        merge_config(ImitateConfig, {"dagger": {"start_weight": -1.0}})
    assert (fresh / "config.yaml").is_file() and (fresh / "round_0" / "best.pt").is_file()
    r0 = json.loads((fresh / "round_0" / "summary.json").read_text())
    n_new = half["train_samples"] - r0["train_samples"]
    assert r0["epoch_samples"] == r0["train_samples"]  # the behaviour-cloning stage trains on everything
    assert half["epoch_samples"] == n_new + round(0.5 * r0["train_samples"])
    assert half["steps"] == half["epoch_samples"] // 8  # one epoch of full batches of 8


def test_replay_keeps_every_new_sample_and_draws_the_old_per_epoch():
    train = np.array([0, 2, 3, 5, 7, 8, 11, 12, 13, 20, 21, 22])  # the newest dataset starts at index 11
    assert epoch_train_indices(train, 11, 1.0, 0, 0) is train
    e0, e1 = (epoch_train_indices(train, 11, 0.5, 0, e) for e in (0, 1))
    for e in (e0, e1):
        assert set(e) >= {11, 12, 13, 20, 21, 22} and len(e) == 6 + 3  # round(0.5 * 6) old ones
        assert set(e) <= set(train) and len(set(e)) == len(e) and np.all(np.diff(e) > 0)
    assert not np.array_equal(e0, e1) or not np.array_equal(e0, epoch_train_indices(train, 11, 0.5, 0, 2))
    np.testing.assert_array_equal(e0, epoch_train_indices(train, 11, 0.5, 0, 0))  # seeded: resume-safe
    assert len(epoch_train_indices(train, 11, 0.0, 0, 0)) == 6
    with pytest.raises(ValueError, match="dagger.replay"):
        merge_config(ImitateConfig, {"dagger": {"replay": 1.5}})


def test_dagger_data_is_drawn_as_its_driver_was_trained(driver, tmp_path):
    """A driver trained on cyclists and pedestrians drawn 1 m larger collects its DAgger data drawn so, even
    when the collect config says otherwise: its rasters and the dataset's manifest both follow the checkpoint."""
    from d2p_rl.checkpoint import save_checkpoint

    ckpt = load_checkpoint(driver)
    ckpt["observation"] = {"vru_margin": 1.0}
    grown = save_checkpoint(tmp_path / "grown.pt", ckpt)
    cfg = _dagger_cfg(grown, driver_mix=0.0)
    assert cfg.env.vru_margin == 0.0
    collect(cfg, out=tmp_path / "data")
    manifest = json.loads((tmp_path / "data" / "manifest.json").read_text())
    assert manifest["config"]["env"]["vru_margin"] == 1.0
    assert ExpertDataset(tmp_path / "data").manifest["config"]["env"]["vru_margin"] == 1.0
