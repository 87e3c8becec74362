"""End to end: a short PPO run on a tiny planner, its files and metrics, frozen weights, resume, seeds, workers."""

import csv
import math
import signal

import numpy as np
import pytest
import torch

from d2p_rl.checkpoint import load_checkpoint
from d2p_rl.config import load_config, merge_config
from d2p_rl.finetune.config import FinetuneConfig
from d2p_rl.finetune.env import SeededPettingZooWrapper, check_disjoint_seeds
from d2p_rl.finetune.train import REQUIRED_METRICS, finetune
from d2p_rl.imitation.policy import PlannerPolicy, planner_from_checkpoint
from d2p_rl.model import build_planner, load_planner_config


def _cfg(bench, **kw) -> FinetuneConfig:
    base = {"env": {"n_vehicles": 2, "duration": 3.0, "scenario": "any"}, "frames_per_batch": 100,
            "total_frames": 200, "ppo": {"epochs": 2, "minibatch_size": 25, "critic_warmup": 0, "lr": 1e-3},
            "eval_config": "smoke", "eval_benchmark": str(bench), "eval_workers": 1, "eval_every": 0}
    base.update(kw)
    return merge_config(FinetuneConfig, base)


@pytest.fixture(scope="module")
def run(tmp_path_factory, tiny_checkpoint, tiny_bench):
    out = tmp_path_factory.mktemp("ft_run")
    summary = finetune(_cfg(tiny_bench), out=out, algo="ppo", checkpoint=str(tiny_checkpoint))
    return out, summary


def _rows(out):
    with open(out / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_short_run_writes_the_run_folder_and_every_metric(run):
    out, summary = run
    for f in ("config.yaml", "metrics.csv", "last.pt", "best.pt", "summary.json", "learning_curve.png",
              "eval/summary.json", "eval/iter_0000/summary.json", "eval/iter_0002/summary.json"):
        assert (out / f).is_file(), f
    assert list((out / "tb").glob("events.*"))
    assert summary["iterations"] == 2 and summary["frames"] == 200
    rows = _rows(out)
    header = list(rows[0])
    for key in (*REQUIRED_METRICS, "moe/ego/load_0", "moe/ego/entropy", "moe/ego/cv", "moe/road/load_5",
                "moe/road/entropy", "moe/road/cv", "eval/ds"):
        assert key in header, key
    train_rows = [r for r in rows if r["step"] in ("1", "2")]
    assert len(train_rows) == 2
    for r in train_rows:
        for key in REQUIRED_METRICS:
            assert np.isfinite(float(r[key])), (key, r[key])  # 3 s routes: several end in every batch
        assert abs(sum(float(r[f"moe/ego/load_{i}"]) for i in range(6)) - 1) < 1e-5
    assert rows[0]["step"] == "0" and rows[0]["eval/ds"] != ""  # the imitation policy's DS, the one to beat


def test_output_checkpoints_drive_like_any_planner(run, tiny_checkpoint):
    out, _ = run
    for name in ("best.pt", "last.pt"):
        planner, ckpt = planner_from_checkpoint(out / name)
        assert ckpt["kind"] == "finetune" and "model_config" in ckpt
    from d2p_rl.envs import parallel_env

    env = parallel_env(n_vehicles=1, duration=0.6)
    obs, _ = env.reset(seed=123)
    policy = PlannerPolicy.from_checkpoint(out / "last.pt")
    while env.agents:
        obs, *_ = env.step(policy.act(env, obs))


def test_only_decoder_routers_and_log_std_trained(run, tiny_checkpoint):
    out, _ = run
    init = load_checkpoint(tiny_checkpoint)["model"]
    last = load_checkpoint(out / "last.pt")
    planner = build_planner(load_planner_config("tiny"))
    groups = planner.param_groups()
    names = {id(p): n for n, p in planner.named_parameters()}
    trainable = {names[id(p)] for p in groups["decoder"] + groups["router"]}
    assert trainable and any("gate" in n for n in trainable)
    changed = {n for n in init if not torch.equal(init[n], last["model"][n])}
    frozen = set(init) - trainable
    assert not changed & frozen, f"frozen weights moved: {sorted(changed & frozen)[:5]}"
    for group in ("decoder", "router"):
        assert any(names[id(p)] in changed for p in groups[group]), f"no {group} weight changed"
    assert not torch.equal(last["algo_state"]["log_std"], torch.full((10, 2), float(np.log(0.1))))
    n_opt = sum(len(g["params"]) for g in last["algo_state"]["optimizer"]["param_groups"])
    n_critic = len(last["algo_state"]["critic"])
    assert n_opt == len(trainable) + 1 + n_critic  # decoder + routers, log-std, critic: nothing frozen


def test_resume_continues_from_last_checkpoint(run, tmp_path, tiny_checkpoint, tiny_bench, recwarn):
    import shutil

    out, _ = run
    resumed = tmp_path / "resumed"
    shutil.copytree(out, resumed)
    summary = finetune(_cfg(tiny_bench, total_frames=300, eval_at_start=False), resume=str(resumed),
                       checkpoint=str(tiny_checkpoint))
    assert summary["iterations"] == 3 and summary["frames"] == 300
    steps = [r["step"] for r in _rows(resumed)]
    assert steps == ["0", "1", "2", "3"]
    assert load_checkpoint(resumed / "last.pt")["iteration"] == 3
    # the budget and eval_at_start may change on resume without a warning (RESUME_MAY_CHANGE); a learning rate
    # would be named (d2p_rl.config.warn_resume_changes)
    assert not [w for w in recwarn if "--resume" in str(w.message)]


def test_training_seeds_are_drawn_from_a_range_disjoint_from_the_benchmark(tiny_bench):
    check_disjoint_seeds((0, 10000), "default")
    with pytest.raises(ValueError, match="overlap the seeds of eval benchmark"):
        check_disjoint_seeds((0, 20000), "default")
    with pytest.raises(ValueError, match="overlap"):
        check_disjoint_seeds((9000, 10001), str(tiny_bench))
    from d2p_rl.envs import parallel_env

    env = SeededPettingZooWrapper(parallel_env(n_vehicles=1, duration=0.4), use_mask=True, done_on_any=False,
                                  seed_range=(500, 510), stream=(0, 0, 0))
    for _ in range(5):
        env.reset()
    assert len(env.episode_seeds) == 6 and all(500 <= s < 510 for s in env.episode_seeds)


def test_missing_checkpoint_and_bad_flags_fail_clearly(tmp_path, tiny_bench):
    with pytest.raises(ValueError, match="--checkpoint"):
        finetune(_cfg(tiny_bench), out=tmp_path)
    with pytest.raises(ValueError, match="workers"):
        finetune(_cfg(tiny_bench), out=tmp_path, workers=3, checkpoint="x.pt")  # 100 frames / 3 workers


def test_two_workers_collect_with_the_weights_pushed_after_an_update(tiny_checkpoint):
    """MultiSyncCollector (spawned workers): each batch holds both workers' frames, and after
    update_policy_weights_() the workers' actions come from the updated planner."""
    from d2p_rl.finetune.features import PlannerSplit, freeze_for_finetuning
    from d2p_rl.finetune.modules import build_actor, build_policy
    from d2p_rl.finetune.train import build_collector, env_factories, load_planner

    cfg = load_config(FinetuneConfig, "finetune", "smoke", ["eval_benchmark=''", "frames_per_batch=20", "workers=2"])
    planner, ckpt = load_planner(tiny_checkpoint)
    freeze_for_finetuning(planner)
    split = PlannerSplit(planner)
    actor = build_actor(split, 0.1)
    collector = build_collector(cfg, env_factories(cfg, planner, ckpt["model_config"], 0), build_policy(actor))

    def recomputed_loc(batch):
        with torch.no_grad():
            return actor(batch.select(*actor.in_keys).clone())["vehicle", "loc"]

    try:
        it = iter(collector)
        first = next(it)
        assert first.shape == (2, 10)  # stacked: worker x time
        alive = first["vehicle", "mask"]
        torch.testing.assert_close(first["vehicle", "loc"][alive], recomputed_loc(first)[alive])
        with torch.no_grad():
            planner.head.head.bias.add_(torch.tensor([3.0, -2.0]) / planner.waypoint_scale)  # shift every waypoint
        collector.update_policy_weights_()
        second = next(it)
        alive = second["vehicle", "mask"]
        torch.testing.assert_close(second["vehicle", "loc"][alive], recomputed_loc(second)[alive])
        stale = second["vehicle", "loc"] - torch.tensor([3.0, -2.0])
        assert not torch.allclose(second["vehicle", "loc"][alive], stale[alive])
    finally:
        collector.shutdown()


def test_held_exploration_trains_through_the_loop(tmp_path, tiny_checkpoint, tiny_bench):
    """``ppo.exploration=held``: the workers' envs write the noise, the loss reads it, the head trains."""
    cfg = _cfg(tiny_bench, total_frames=100, eval_benchmark="", workers=2,
               ppo={"epochs": 1, "minibatch_size": 25, "critic_warmup": 0, "lr": 1e-3, "exploration": "held",
                    "noise_hold": 5})
    summary = finetune(cfg, out=tmp_path, algo="ppo", checkpoint=str(tiny_checkpoint))
    assert summary["iterations"] == 1
    before = planner_from_checkpoint(tiny_checkpoint)[0].state_dict()
    after = planner_from_checkpoint(tmp_path / "last.pt")[0].state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before if "decoder" in k or "head" in k)


@pytest.mark.parametrize(("signum", "workers"), [(signal.SIGINT, 2), (signal.SIGTERM, 1)], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_after_its_iteration_with_last_pt_written(tmp_path, tiny_checkpoint, tiny_bench, monkeypatch,
                                                                 recwarn, signum, workers):
    """Ctrl-C or a kill in the middle of an iteration loses nothing: the iteration finishes and is logged, last.pt
    holds it, the run stops as interrupted without its closing files (its collector workers shut down), and
    --resume finishes the run."""
    import d2p_rl.finetune.train as train

    metrics_of = train.route_metrics
    calls: list[int] = []

    def signal_in_collection(batch):
        if not calls:
            signal.raise_signal(signum)
        calls.append(1)
        return metrics_of(batch)

    monkeypatch.setattr(train, "route_metrics", signal_in_collection)
    before = signal.getsignal(signum)
    cfg = _cfg(tiny_bench, total_frames=300, checkpoint_every=10, workers=workers)  # last.pt at the end, or a stop
    with pytest.raises(KeyboardInterrupt, match=r"after iteration 1; .*last\.pt holds it: continue the run with "
                                                r"--resume"):
        finetune(cfg, out=tmp_path, algo="ppo", checkpoint=str(tiny_checkpoint))
    assert signal.getsignal(signum) == before  # the run gave the signal its handler back
    last = load_checkpoint(tmp_path / "last.pt")
    assert last["iteration"] == 1 and last["frames"] == 100 and math.isfinite(last["baseline_ds"])
    assert [r["step"] for r in _rows(tmp_path)] == ["0", "1"]
    assert not (tmp_path / "summary.json").exists() and not (tmp_path / "eval" / "summary.json").exists()
    monkeypatch.setattr(train, "route_metrics", metrics_of)
    summary = finetune(cfg, resume=str(tmp_path), checkpoint=str(tiny_checkpoint))
    assert summary["iterations"] == 3 and summary["frames"] == 300
    assert summary["baseline_ds"] == last["baseline_ds"]
    assert [r["step"] for r in _rows(tmp_path)] == ["0", "1", "2", "3"]
    assert not [w for w in recwarn if "--resume" in str(w.message)]


def test_a_signal_in_the_starting_evaluation_stops_before_collecting(tmp_path, tiny_checkpoint, tiny_bench,
                                                                     monkeypatch):
    """A stop asked for while the starting policy is evaluated: last.pt at iteration 0 keeps its DS, the run
    collects nothing, and the resumed run does not evaluate it again."""
    import d2p_rl.finetune.train as train

    evaluate = train.closed_loop_eval
    evaluated: list[str] = []

    def evaluate_then_signal(cfg, checkpoint, out, *args):
        evaluated.append(out.name)
        result = evaluate(cfg, checkpoint, out, *args)
        if len(evaluated) == 1:
            signal.raise_signal(signal.SIGTERM)
        return result

    monkeypatch.setattr(train, "closed_loop_eval", evaluate_then_signal)
    cfg = _cfg(tiny_bench, total_frames=100)
    with pytest.raises(KeyboardInterrupt, match="after iteration 0"):
        finetune(cfg, out=tmp_path, algo="ppo", checkpoint=str(tiny_checkpoint))
    last = load_checkpoint(tmp_path / "last.pt")
    assert last["iteration"] == 0 and last["frames"] == 0 and math.isfinite(last["baseline_ds"])
    summary = finetune(cfg, resume=str(tmp_path), checkpoint=str(tiny_checkpoint))
    assert evaluated == ["iter_0000", "iter_0001"]  # the start once, then the end of the resumed run
    assert summary["iterations"] == 1 and summary["baseline_ds"] == last["baseline_ds"]


def test_sigterm_to_the_process_group_stops_a_run_whose_collector_workers_it_kills(tmp_path, tiny_checkpoint,
                                                                                    tiny_bench, group_sigterm):
    """A scheduler's SIGTERM reaches the MultiSyncCollector's workers too: they die mid-batch, and the run stops at
    the last iteration's boundary with last.pt written (not torchrl's "process failed" traceback); --resume
    finishes it."""
    from d2p_rl.cli import main

    run = tmp_path / "run"
    args = ["--checkpoint", str(tiny_checkpoint), "--workers", "2", "frames_per_batch=100", "total_frames=400",
            f"eval_benchmark={tiny_bench}", "eval_at_start=false", "checkpoint_every=10"]

    def iterations_logged() -> int:
        return len(_rows(run)) if (run / "metrics.csv").is_file() else 0

    err = group_sigterm(["finetune", "--config", "smoke", *args, "--out", str(run)], tmp_path,
                        lambda: iterations_logged() >= 1)
    assert "last.pt holds it: continue the run with --resume" in err
    last = load_checkpoint(run / "last.pt")
    assert 1 <= last["iteration"] < 4 and last["frames"] == 100 * last["iteration"]
    assert not (run / "summary.json").exists()
    assert main(["finetune", "--resume", str(run)]) == 0
    assert load_checkpoint(run / "last.pt")["iteration"] == 4
    assert [r["step"] for r in _rows(run)] == ["1", "2", "3", "4"]


def test_a_run_stopped_in_its_last_evaluation_resumes_by_finishing_it(tmp_path, tiny_checkpoint, monkeypatch):
    """SIGTERM while the final iteration is evaluated (two routes, one worker): the route under way finishes, the
    run stops naming finetune --resume with the iteration's training metrics logged; the resumed run plays only the
    missing route, scores what an uninterrupted run scores, and collects nothing more."""
    import d2p_rl.evaluate as ev

    bench = tmp_path / "bench.yaml"
    bench.write_text("routes:\n- {scenario: occluded_crossing, seed: 10000}\n- {scenario: vru_emerging, seed: 10001}\n"
                     "env: {n_vehicles: 1, duration: 2.0}\n")
    cfg = _cfg(bench, eval_at_start=False)  # 2 iterations, evaluated once, at the end
    ref = finetune(cfg, out=tmp_path / "ref", algo="ppo", checkpoint=str(tiny_checkpoint))
    run_route = ev.run_route
    played: list[str] = []

    def signal_in_first_route(job):
        played.append(job["scenario"])
        if len(played) == 1:
            signal.raise_signal(signal.SIGTERM)
        return run_route(job)

    monkeypatch.setattr(ev, "run_route", signal_in_first_route)
    run = tmp_path / "run"
    hint = rf"after 1 of 2 episodes; .*continue with d2p-rl finetune --resume {run}"
    with pytest.raises(KeyboardInterrupt, match=hint):
        finetune(cfg, out=run, algo="ppo", checkpoint=str(tiny_checkpoint))
    assert load_checkpoint(run / "last.pt")["iteration"] == 2
    rows = _rows(run)
    assert [r["step"] for r in rows] == ["1", "2"] and rows[1]["rollout/ds"] and not rows[1].get("eval/ds")
    summary = finetune(cfg, resume=str(run), checkpoint=str(tiny_checkpoint))
    assert played == ["occluded_crossing", "vru_emerging"]  # the resumed run played the missing route alone
    assert summary["iterations"] == 2 and summary["frames"] == 200
    assert summary["eval"]["ds"] == ref["eval"]["ds"] and summary["best_ds"] == ref["best_ds"]
    rows = _rows(run)
    assert [r["step"] for r in rows] == ["1", "2"] and float(rows[1]["eval/ds"]) == ref["eval"]["ds"]
    assert not (run / "eval" / "iter_0002" / ev.PARTIAL).exists()


def test_a_group_sigterm_between_collection_and_update_stops_without_waiting_on_dead_workers(
        tmp_path, tiny_checkpoint, tiny_bench, monkeypatch):
    """SIGTERM to the whole job just after a batch came in: the collector workers are dead before the update, the
    run finishes the iteration, pushes no weights to them (torchrl would wait for their answer for a minute) and
    stops with last.pt written; --resume finishes the run."""
    import multiprocessing as mp
    import os
    import time

    import d2p_rl.finetune.train as train

    metrics_of = train.route_metrics
    calls: list[int] = []

    def group_sigterm_after_collection(batch):
        if not calls:
            workers = mp.active_children()
            for p in workers:
                os.kill(p.pid, signal.SIGTERM)
            for p in workers:
                p.join(timeout=30)
            signal.raise_signal(signal.SIGTERM)
        calls.append(1)
        return metrics_of(batch)

    monkeypatch.setattr(train, "route_metrics", group_sigterm_after_collection)
    cfg = _cfg(tiny_bench, total_frames=300, workers=2, eval_at_start=False)
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt, match=r"after iteration 1; .*last\.pt holds it"):
        finetune(cfg, out=tmp_path, algo="ppo", checkpoint=str(tiny_checkpoint))
    assert time.monotonic() - t0 < 50  # (the weight sync's own timeout is 120 s)
    assert load_checkpoint(tmp_path / "last.pt")["iteration"] == 1
    monkeypatch.setattr(train, "route_metrics", metrics_of)
    summary = finetune(cfg, resume=str(tmp_path), checkpoint=str(tiny_checkpoint))
    assert summary["iterations"] == 3
