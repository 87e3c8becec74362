"""Closed-loop evaluation: files and keys, failure isolation, expert beats the scripted baselines, a stopped
evaluation resumes to the uninterrupted result."""

import csv
import json
import os
import signal
from pathlib import Path

import pytest

import d2p_rl.evaluate as ev
from d2p_rl.cli import main
from d2p_rl.config import ConfigError, merge_config, run_config
from d2p_rl.evaluate import EvalConfig, evaluate, evaluate_policy, load_benchmark, read_partial


def test_evaluate_two_routes_writes_promised_files(tmp_path):
    assert main(["evaluate", "--config", "smoke", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in ("ds", "rc", "is", "n_routes", "n_failed", "per_scenario", "infractions_per_km", "completion_rate",
                "collisions_vehicle", "collisions_vru", "comm_rate"):
        assert key in summary, key
    assert summary["n_failed"] == 0 and summary["n_routes"] == 4  # 2 episodes x 2 vehicles
    assert set(summary["per_scenario"]) == {"occluded_crossing", "vru_emerging"}
    for block in summary["per_scenario"].values():
        assert {"ds", "rc", "is"} <= set(block)
    rows = list(csv.DictReader((tmp_path / "routes.csv").read_text().splitlines()))
    assert len(rows) == 4
    assert summary["ds"] == pytest.approx(sum(float(r["ds"]) for r in rows) / 4)
    # mean speed pools every route: total distance over total time driven
    dist, time = sum(float(r["distance_m"]) for r in rows), sum(float(r["time_s"]) for r in rows)
    assert time > 0 and summary["mean_speed"] == pytest.approx(dist / time)
    for r in rows:
        assert float(r["mean_speed"]) == pytest.approx(float(r["distance_m"]) / float(r["time_s"]))


def test_failing_route_is_reported_and_others_continue(tmp_path):
    bench = tmp_path / "bench.yaml"
    bench.write_text("routes: [{scenario: occluded_crossing, seed: 1}, {scenario: vru_emerging, seed: 2}]\n"
                     "env: {n_vehicles: 1, duration: 3.0}\n")

    class Exploding:
        def reset(self, env):
            self.scenario = env.scenario.name

        def act(self, env, obs):
            if self.scenario == "vru_emerging":
                raise RuntimeError("boom")
            return {a: [[0.0, 0.0]] * 10 for a in env.agents if a in env.vehicles}

    cfg = merge_config(EvalConfig, {"benchmark": str(bench), "workers": 1})
    summary = evaluate_policy(cfg, Exploding, tmp_path / "out")
    assert summary["n_failed"] == 1 and summary["n_routes"] == 1
    rows = list(csv.DictReader((tmp_path / "out" / "routes.csv").read_text().splitlines()))
    assert any("boom" in r["error"] for r in rows)


def test_bad_benchmark_names_the_field(tmp_path):
    bad = tmp_path / "b.yaml"
    bad.write_text("routes: [{scenario: nowhere, seed: 1}]\n")
    with pytest.raises(ConfigError, match=r"routes\[0\].scenario='nowhere'"):
        load_benchmark(str(bad))
    with pytest.raises(ConfigError, match="unknown benchmark 'nosuch'.*default"):
        load_benchmark("nosuch")
    with pytest.raises(ConfigError, match="policy='teleport'"):
        merge_config(EvalConfig, {"policy": "teleport"})


def test_expert_beats_route_and_idle_and_is_deterministic(tmp_path):
    bench = tmp_path / "bench.yaml"
    bench.write_text("routes: [{scenario: occluded_crossing, seed: 3}, {scenario: unprotected_left, seed: 4},"
                     " {scenario: vru_emerging, seed: 5}]\nenv: {n_vehicles: 2}\n")
    cfg = merge_config(EvalConfig, {"benchmark": str(bench), "workers": 1})
    ds = {p: evaluate(cfg, policy=p)["ds"] for p in ("expert", "route", "idle")}
    assert ds["expert"] > ds["route"] and ds["expert"] > ds["idle"]
    assert evaluate(cfg, policy="expert")["ds"] == ds["expert"]


def test_mixed_policy_gives_each_policy_its_own_vehicles_only():
    from d2p_rl.envs import POLICIES, parallel_env
    from d2p_rl.envs.policies import MixedPolicy

    seen = []

    class Recording:
        def reset(self, env):
            pass

        def act(self, env, obs):
            seen.append(set(obs))
            return POLICIES["idle"]().act(env, obs)  # an action for every live vehicle: the mix keeps its own

    env = parallel_env(n_vehicles=3, scenario="occluded_crossing")
    obs, _ = env.reset(seed=3)
    route = POLICIES["route"]()
    mixed = MixedPolicy(Recording(), route, {"vehicle_0"})
    mixed.reset(env)
    actions = mixed.act(env, obs)
    assert seen == [{"vehicle_0"}]
    assert set(actions) == {"vehicle_0", "vehicle_1", "vehicle_2"}
    assert not actions["vehicle_0"].any()  # idle: every waypoint at the ego
    reference = route.act(env, obs)
    for a in ("vehicle_1", "vehicle_2"):
        assert (actions[a] == reference[a]).all() and actions[a].any()


def test_traffic_drives_the_others_and_scores_vehicle_0_only(tmp_path):
    cfg = merge_config(EvalConfig, {"benchmark": "smoke", "workers": 1, "traffic": "expert"})
    summary = evaluate(cfg, policy="idle", out=tmp_path)
    rows = list(csv.DictReader((tmp_path / "routes.csv").read_text().splitlines()))
    assert [r["vehicle"] for r in rows] == ["vehicle_0", "vehicle_0"]  # 2 episodes, the tested vehicle's rows
    assert summary["n_routes"] == 2 and summary["traffic"] == "expert"
    # idle brakes from its initial 7-8.5 m/s to a stop among the experts; driving, the expert covers ~40 m in the 6 s
    assert all(float(r["distance_m"]) < 10.0 for r in rows)
    assert evaluate(merge_config(EvalConfig, {"benchmark": "smoke", "workers": 1}), policy="idle")["traffic"] is None
    with pytest.raises(ConfigError, match="traffic='teleport'"):
        merge_config(EvalConfig, {"traffic": "teleport"})


def _stop_after(monkeypatch, n: int, signals: int = 1) -> list[int]:
    """Patch the serial route runner to send this process ``signals`` SIGTERMs after its ``n``-th episode;
    returns the call log."""
    real, calls = ev.run_route, []

    def run(job):
        rows = real(job)
        calls.append(job["seed"])
        if len(calls) == n:
            for _ in range(signals):
                os.kill(os.getpid(), signal.SIGTERM)
        return rows

    monkeypatch.setattr(ev, "run_route", run)
    return calls


def _count(monkeypatch) -> list[int]:
    """Undo earlier patches and log the episodes the serial runner plays, without signals."""
    monkeypatch.undo()
    return _stop_after(monkeypatch, n=-1)


def _same_summary(a: Path, b: Path) -> None:
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    sa.pop("wall_s"), sb.pop("wall_s")
    assert sa == sb
    assert (a / "routes.csv").read_text() == (b / "routes.csv").read_text()


def test_a_stopped_evaluation_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch, capsys):
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert main(["evaluate", "--config", "smoke", "--episodes", "2", "--out", str(ref)]) == 0
    assert not (ref / ev.PARTIAL).exists()  # a finished evaluation leaves only its results
    calls = _stop_after(monkeypatch, 2)
    assert main(["evaluate", "--config", "smoke", "--episodes", "2", "--out", str(run)]) == 130
    assert "stopped by SIGTERM after 2 of 4 episodes" in capsys.readouterr().err
    assert not (run / "summary.json").exists()
    lines = (run / ev.PARTIAL).read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[0])["header"]["policy"] == "expert"
    with open(run / ev.PARTIAL, "a") as f:
        f.write('{"job": 3, "rows": [{"scen')  # killed while writing an episode: that one runs again
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler was given back
    calls = _count(monkeypatch)
    assert main(["evaluate", "--resume", str(run)]) == 0  # its own config.yaml and policy
    assert len(calls) == 2  # only the episodes that had not finished
    _same_summary(ref, run)
    assert not (run / ev.PARTIAL).exists()


def test_resume_refuses_another_evaluation_naming_what_differs(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    _stop_after(monkeypatch, 1)
    assert main(["evaluate", "--config", "smoke", "--out", str(run)]) == 130
    capsys.readouterr()
    assert main(["evaluate", "--resume", str(run), "--episodes", "3"]) == 2
    assert "episodes: 1 -> 3" in capsys.readouterr().err
    assert main(["evaluate", "--resume", str(run), "--policy", "idle"]) == 2
    assert "it evaluated 'expert', not 'idle'" in capsys.readouterr().err
    assert main(["evaluate", "--resume", str(run), "--out", str(tmp_path / "other")]) == 2
    assert "names another" in capsys.readouterr().err
    cfg = merge_config(EvalConfig, json.loads(json.dumps(run_config(run))))
    header = read_partial(run / ev.PARTIAL)[0]
    with pytest.raises(ConfigError, match="it evaluated 'expert', not 'checkpoint b.pt'"):
        ev._resume_state(run, cfg, {**header, "policy": "checkpoint b.pt", "checkpoint": "b.pt", "sha256": "0" * 64})
    with pytest.raises(ConfigError, match="episodes differ"):
        ev._resume_state(run, cfg, {**header, "jobs": header["jobs"][:1]})
    monkeypatch.undo()
    assert main(["evaluate", "--resume", str(run), "workers=1"]) == 0  # resources may change
    assert main(["evaluate", "--resume", str(run)]) == 2
    assert "finished (summary.json); nothing to resume" in capsys.readouterr().err
    assert main(["evaluate", "--resume", str(tmp_path / "nothing")]) == 2
    assert "no routes.jsonl there" in capsys.readouterr().err


def test_a_second_signal_stops_at_once_and_the_run_still_resumes(tmp_path, monkeypatch, capsys):
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert main(["evaluate", "--config", "smoke", "--episodes", "2", "--out", str(ref)]) == 0
    calls = _stop_after(monkeypatch, 1, signals=2)
    assert main(["evaluate", "--config", "smoke", "--episodes", "2", "--out", str(run)]) == 130
    err = capsys.readouterr().err
    assert "stopped at once after 0 of 4 episodes" in err  # the episode that was ending is lost, nothing else
    assert f"continue with d2p-rl evaluate --resume {run}" in err
    calls = _count(monkeypatch)
    assert main(["evaluate", "--resume", str(run)]) == 0 and len(calls) == 4
    _same_summary(ref, run)


def test_sigterm_to_the_process_group_stops_a_pooled_evaluation_that_resumes(tmp_path, group_sigterm):
    """A scheduler's SIGTERM reaches every process of the job, pool workers too: the parent stops with what
    finished (it does not wait on a dead worker's episode), and --resume completes it."""
    ref, run = tmp_path / "ref", tmp_path / "run"
    partial = run / ev.PARTIAL
    err = group_sigterm(["evaluate", "--config", "smoke", "--episodes", "3", "--workers", "2", "--out", str(run)],
                        tmp_path, lambda: partial.is_file() and len(partial.read_text().splitlines()) >= 2)
    assert "continue with d2p-rl evaluate --resume" in err
    assert not (run / "summary.json").exists()
    assert main(["evaluate", "--resume", str(run), "workers=1"]) == 0
    assert main(["evaluate", "--config", "smoke", "--episodes", "3", "--out", str(ref)]) == 0
    _same_summary(ref, run)


def test_a_checkpoints_evaluation_resumes_with_its_planner_and_refuses_another_file(tmp_path, monkeypatch, capsys):
    from d2p_rl.checkpoint import save_checkpoint
    from d2p_rl.config import to_dict
    from d2p_rl.model import build_planner, load_planner_config

    def write(path: Path, seed: int) -> None:
        mcfg = load_planner_config("tiny", overrides=[f"seed={seed}"])
        save_checkpoint(path, {"model": build_planner(mcfg).state_dict(), "model_config": to_dict(mcfg)})

    monkeypatch.chdir(tmp_path)  # the checkpoint spelt relative to where the evaluation started
    ckpt, ref, run = Path("planner.pt"), tmp_path / "ref", tmp_path / "run"
    write(ckpt, 0)
    assert main(["evaluate", "--config", "smoke", "--checkpoint", str(ckpt), "--out", str(ref)]) == 0
    calls = _stop_after(monkeypatch, 1)
    assert main(["evaluate", "--config", "smoke", "--checkpoint", str(ckpt), "--out", str(run)]) == 130
    monkeypatch.chdir(tmp_path / "run")  # resumed from elsewhere: the recorded absolute path, the label as spelt
    write(tmp_path / ckpt, 1)  # the same path, another planner: its rows would not be this evaluation's
    capsys.readouterr()
    assert main(["evaluate", "--resume", str(run)]) == 2
    assert "another file's contents" in capsys.readouterr().err
    write(tmp_path / ckpt, 0)
    calls = _count(monkeypatch)
    monkeypatch.chdir(tmp_path / "run")
    assert main(["evaluate", "--resume", str(run)]) == 0  # the recorded checkpoint drives, under its label
    assert len(calls) == 1
    _same_summary(ref, run)


class DiesOnVruEmerging:
    """A policy whose process is killed (as the OOM killer would) when its episode is a `vru_emerging` one."""

    def reset(self, env):
        if env.scenario.name == "vru_emerging":
            os.kill(os.getpid(), signal.SIGKILL)

    def act(self, env, obs):
        return {a: [[0.0, 0.0]] * 10 for a in env.agents if a in env.vehicles}


def test_a_dead_worker_fails_the_evaluation_instead_of_hanging_it(tmp_path):
    cfg = merge_config(EvalConfig, {"benchmark": "smoke", "workers": 2})
    with pytest.raises(ev.WorkerDied, match="worker process died.*continue with d2p-rl evaluate --resume"):
        evaluate_policy(cfg, DiesOnVruEmerging, tmp_path / "out")
    assert not (tmp_path / "out" / "summary.json").exists()
    assert json.loads((tmp_path / "out" / ev.PARTIAL).read_text().splitlines()[0])["header"]


def test_evaluate_into_finishes_the_runs_own_stopped_evaluation_and_replaces_another(tmp_path, monkeypatch):
    """What imitate's closing evaluation and finetune's use: the unfinished evaluation of the same checkpoint in the
    folder is finished (the missing episodes alone), one of another checkpoint is replaced, with a warning."""
    from d2p_rl.checkpoint import save_checkpoint
    from d2p_rl.config import to_dict
    from d2p_rl.model import build_planner, load_planner_config
    from d2p_rl.signals import StopRequest

    ckpt, other = tmp_path / "a.pt", tmp_path / "b.pt"
    for path, seed in ((ckpt, 0), (other, 1)):
        mcfg = load_planner_config("tiny", overrides=[f"seed={seed}"])
        save_checkpoint(path, {"model": build_planner(mcfg).state_dict(), "model_config": to_dict(mcfg)})
    cfg = merge_config(EvalConfig, {"benchmark": "smoke", "episodes": 2})
    ref = ev.evaluate_into(cfg, ckpt, tmp_path / "ref", "planner")
    calls = _stop_after(monkeypatch, 1)
    with StopRequest() as stop, pytest.raises(KeyboardInterrupt, match="after 1 of 4 episodes.*continue with X"):
        ev.evaluate_into(cfg, ckpt, tmp_path / "run", "planner", stop, resume_hint="X")
    calls = _count(monkeypatch)
    assert ev.evaluate_into(cfg, ckpt, tmp_path / "run", "planner")["ds"] == ref["ds"]
    assert len(calls) == 3
    _same_summary(tmp_path / "ref", tmp_path / "run")
    _stop_after(monkeypatch, 1)
    with StopRequest() as stop, pytest.raises(KeyboardInterrupt):
        ev.evaluate_into(cfg, other, tmp_path / "mixed", "planner", stop)
    calls = _count(monkeypatch)
    with pytest.warns(UserWarning, match="another evaluation .*another file's contents.*evaluating afresh"):
        assert ev.evaluate_into(cfg, ckpt, tmp_path / "mixed", "planner")["ds"] == ref["ds"]
    assert len(calls) == 4
