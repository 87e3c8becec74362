"""Closed-loop evaluation: files and keys, failure isolation, expert beats the scripted baselines."""

import csv
import json

import pytest

from d2p_rl.cli import main
from d2p_rl.config import ConfigError, merge_config
from d2p_rl.evaluate import EvalConfig, evaluate, evaluate_policy, load_benchmark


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
