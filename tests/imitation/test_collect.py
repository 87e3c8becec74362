"""``d2p-rl collect``: the written dataset equals what the env produced; resume equals one uninterrupted run."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from d2p_rl import spaces as S
from d2p_rl.config import ConfigError, load_config, merge_config
from d2p_rl.envs import POLICIES, V2XParallelEnv
from d2p_rl.envs.scoring import STATUS
from d2p_rl.evaluate import load_benchmark
from d2p_rl.geometry import world_to_frame
from d2p_rl.imitation import collect as collect_module
from d2p_rl.imitation.collect import CollectConfig, PerturbConfig, Perturber, collect, episode_spec, retime_plan
from d2p_rl.imitation.dataset import EPISODE_DATA, ExpertDataset, discover_episodes, episode_dir, load_manifest


def small_config(**overrides) -> CollectConfig:
    data = {"episodes": 1, "seed": 5, "scenarios": ["vru_emerging", "occluded_crossing"],
            "env": {"n_vehicles": 2, "duration": 3.0}, "latency_ms": [0], "packet_loss": [0.3, 0.3],
            "pose_noise": [0.4, 0.4], "labels": "future", "perturb": {"prob": 0.0}}
    data.update(overrides)
    return merge_config(CollectConfig, data, origin="test")


def replay(cfg: CollectConfig, index: int, plans: dict | None = None):
    """Run episode ``index`` ourselves: per step, each live vehicle's observation and world pose (and, into
    ``plans``, the expert's clean plan per (vehicle, step), executed through the episode's perturbations)."""
    spec = episode_spec(cfg, index)
    env = V2XParallelEnv(spec.env, spec.channel)
    policy = POLICIES[cfg.policy]()
    obs, _ = env.reset(seed=spec.env_seed)
    policy.reset(env)
    perturber = Perturber(cfg.perturb, spec.perturb_seed)
    steps = []

    def record(obs):
        steps.append({a: ({k: np.copy(v) for k, v in obs[a].items()},
                          (float(env.vehicles[a].ego.position[0]), float(env.vehicles[a].ego.position[1]),
                           float(env.vehicles[a].ego.heading)))
                      for a in env.vehicle_agents if a in obs})

    record(obs)
    while env.agents:
        actions = policy.act(env, obs)
        if plans is not None:
            plans.update({(a, env.step_count): np.copy(w) for a, w in actions.items()})
        obs, _, _, _, _ = env.step(perturber(env.step_count, actions))
        record(obs)
    return steps, {a: v.score.status for a, v in env.vehicles.items()}


def episode_tensors(root) -> dict[int, TensorDict]:
    return {i: TensorDict.load_memmap(p / EPISODE_DATA) for i, p in discover_episodes(root)}


def assert_same_dataset(a, b) -> None:
    ta, tb = episode_tensors(a), episode_tensors(b)
    assert sorted(ta) == sorted(tb)
    for i in ta:
        assert set(ta[i].keys(True, True)) == set(tb[i].keys(True, True))
        for key in ta[i].keys(True, True):
            assert torch.equal(ta[i][key], tb[i][key]), (i, key)


@pytest.mark.parametrize("latency", [0, 400])
def test_dataset_round_trips_to_what_the_env_produced(tmp_path, latency):
    cfg = small_config(latency_ms=[latency])
    collect(cfg, out=tmp_path)
    steps, statuses = replay(cfg, 0)
    ds = ExpertDataset(tmp_path, exclude_status=(), min_future=0)
    assert len(ds) == sum(len(s) for s in steps)
    seen = set()
    for i in range(len(ds)):
        item = ds[i]
        a, t = f"vehicle_{int(item['vehicle'])}", int(item["step"])
        seen.add((a, t))
        obs, pose = steps[t][a]
        assert item["bev"].shape == (S.T_HIST, len(S.EGO_CHANNELS), *S.EGO_GRID.shape)
        for key in S.VEHICLE_OBS_KEYS:  # full rebuilt histories and the current scalars, bit for bit
            expected = torch.from_numpy(obs[key])
            assert item[key].dtype == (torch.uint8 if key in ("bev", "rsu_bev") else torch.float32), key
            assert torch.equal(item[key], expected), (a, t, key)
        for k in range(1, S.T_FUTURE + 1):
            later = steps[t + k].get(a) if t + k < len(steps) else None
            if later is not None:
                assert bool(item["waypoints_valid"][k - 1])
                np.testing.assert_allclose(item["waypoints"][k - 1].numpy(),
                                           world_to_frame(np.array(later[1][:2]), pose), atol=1e-4)
            else:
                assert not bool(item["waypoints_valid"][k - 1])
                assert torch.equal(item["waypoints"][k - 1], item["waypoints"][k - 2] if k > 1 else
                                   torch.zeros(2))  # the last known position is held
        assert int(item["episode"]) == 0 and int(item["route_id"]) == int(item["vehicle"])
        assert ds.scenario_names[int(item["scenario"])] == cfg.scenarios[0]
    assert seen == {(a, t) for t, s in enumerate(steps) for a in s}
    # one label by hand: vehicle_0 at t = 3, waypoint k = 4 is its world position at t = 7 seen from t = 3
    j = next(i for i in range(len(ds)) if int(ds[i]["vehicle"]) == 0 and int(ds[i]["step"]) == 3)
    x, y, h = steps[3]["vehicle_0"][1]
    wx, wy, _ = steps[7]["vehicle_0"][1]
    by_hand = world_to_frame(np.array([wx, wy]), (x, y, h))
    np.testing.assert_allclose(ds[j]["waypoints"][3].numpy(), by_hand, atol=1e-4)
    # the RSU history is zeros before step 0 while the ego history repeats the first frame
    first = ds[next(i for i in range(len(ds)) if int(ds[i]["step"]) == 0)]
    assert all(torch.equal(first["bev"][k], first["bev"][-1]) for k in range(S.T_HIST))
    assert int(first["rsu_bev"][:-1].abs().sum()) == 0
    # route status as the env scored it
    meta = json.loads((episode_dir(tmp_path, 0) / "episode.json").read_text())
    assert [r["status"] for r in meta["routes"]] == [statuses[f"vehicle_{j}"] for j in range(2)]
    td = TensorDict.load_memmap(episode_dir(tmp_path, 0) / EPISODE_DATA)
    assert td["routes", "status"].tolist() == [STATUS[statuses[f"vehicle_{j}"]] for j in range(2)]


def test_episode_spec_is_a_function_of_seed_and_index():
    cfg = small_config(latency_ms=[0, 200, 400, 600], packet_loss=[0.1, 0.5], pose_noise=[0.0, 0.6], episodes=8)
    specs = [episode_spec(cfg, i) for i in range(8)]
    assert [s.env_seed for s in specs] == [episode_spec(cfg, i).env_seed for i in range(8)]
    assert len({s.env_seed for s in specs}) == 8
    assert [s.scenario for s in specs] == [cfg.scenarios[i % 2] for i in range(8)]
    for s in specs:
        assert s.channel.latency_ms in cfg.latency_ms
        assert 0.1 <= s.channel.packet_loss <= 0.5 and 0.0 <= s.channel.pose_noise <= 0.6
        assert s.env.scenario == s.scenario and s.env.n_vehicles == 2
    assert len({s.channel.packet_loss for s in specs}) == 8
    other = small_config(seed=6)
    assert episode_spec(other, 0).env_seed != specs[0].env_seed


def test_manifest_records_config_seeds_versions_and_throughput(tmp_path):
    cfg = load_config(CollectConfig, "collect", "smoke")
    summary = collect(cfg, out=tmp_path)
    manifest = load_manifest(tmp_path)
    assert set(manifest["versions"]) >= {"d2p_rl", "torch", "tensordict", "highway-env"}
    assert manifest["config"]["episodes"] == cfg.episodes and manifest["seeds"]["seed"] == cfg.seed
    assert [e["index"] for e in manifest["episodes"]] == list(range(cfg.episodes))
    assert [e["env_seed"] for e in manifest["episodes"]] == [episode_spec(cfg, i).env_seed for i in range(2)]
    stats = manifest["stats"]
    assert stats["samples"] == summary["samples"] == len(ExpertDataset(tmp_path, exclude_status=(), min_future=0))
    assert summary["samples_per_s"] > 0 and stats["samples_per_s"] > 0
    assert summary["bytes_per_sample"] == stats["bytes_per_sample"]
    raster_bytes = len(S.EGO_CHANNELS) * S.EGO_GRID.height * S.EGO_GRID.width \
        + len(S.RSU_CHANNELS) * S.RSU_GRID.height * S.RSU_GRID.width
    assert raster_bytes < stats["bytes_per_sample"] < raster_bytes + 1024
    assert json.loads((tmp_path / "summary.json").read_text())["samples"] == summary["samples"]
    assert (tmp_path / "config.yaml").is_file()
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("episode,scenario,latency_ms") and len(lines) == 1 + cfg.episodes


def test_resume_after_interruption_equals_one_run(tmp_path, monkeypatch):
    cfg = small_config(episodes=4)
    collect(cfg, out=tmp_path / "whole")

    real = collect_module.rollout_episode

    def crash_at_2(cfg, index):
        if index == 2:
            raise KeyboardInterrupt("simulated kill")
        return real(cfg, index)

    monkeypatch.setattr(collect_module, "rollout_episode", crash_at_2)
    with pytest.raises(KeyboardInterrupt):
        collect(cfg, out=tmp_path / "resumed")
    monkeypatch.setattr(collect_module, "rollout_episode", real)
    assert [i for i, _ in discover_episodes(tmp_path / "resumed")] == [0, 1]
    assert len(ExpertDataset(tmp_path / "resumed")) > 0  # the killed run's dataset loads
    summary = collect(cfg, out=tmp_path / "resumed", resume=True)
    assert summary["new_episodes"] == 2 and summary["episodes"] == 4
    assert_same_dataset(tmp_path / "whole", tmp_path / "resumed")
    # extending a finished dataset: episodes=3 then episodes=4
    collect(small_config(episodes=3), out=tmp_path / "extended")
    collect(cfg, out=tmp_path / "extended", resume=True)
    assert_same_dataset(tmp_path / "whole", tmp_path / "extended")
    assert [e["index"] for e in load_manifest(tmp_path / "extended")["episodes"]] == [0, 1, 2, 3]
    # nothing left to do
    assert collect(cfg, out=tmp_path / "extended", resume=True)["new_episodes"] == 0


def test_parallel_workers_write_the_same_dataset(tmp_path):
    """Episode i is a function of (seed, i): two spawned workers write what one process writes, and a
    dataset collected with one worker can be resumed with two."""
    cfg = small_config(episodes=3)
    collect(cfg, out=tmp_path / "one")
    summary = collect(dataclasses.replace(cfg, workers=2), out=tmp_path / "two")
    assert summary["new_episodes"] == 3
    assert_same_dataset(tmp_path / "one", tmp_path / "two")
    collect(small_config(episodes=4), out=tmp_path / "one", resume=True)
    collect(dataclasses.replace(small_config(episodes=4), workers=2), out=tmp_path / "two", resume=True)
    assert_same_dataset(tmp_path / "one", tmp_path / "two")


def test_partial_episode_is_ignored_and_redone(tmp_path):
    cfg = small_config(episodes=2)
    collect(cfg, out=tmp_path / "ref")
    root = tmp_path / "run"
    collect(cfg, out=root)
    n_full = len(ExpertDataset(root, exclude_status=(), min_future=0))
    # as if the run had been killed while writing episode 1: a temporary directory, part of the files
    partial = root / "episodes" / ".000001.tmp-12345"
    episode_dir(root, 1).rename(partial)
    next(partial.rglob("*.memmap")).unlink()
    (partial / "episode.json").unlink()
    ds = ExpertDataset(root, exclude_status=(), min_future=0)
    assert ds.episode_indices == [0] and 0 < len(ds) < n_full
    collect(cfg, out=root, resume=True)
    assert not partial.exists()
    assert [i for i, _ in discover_episodes(root)] == [0, 1]
    assert_same_dataset(tmp_path / "ref", root)


def test_existing_dataset_needs_resume_and_the_same_config(tmp_path):
    cfg = small_config()
    collect(cfg, out=tmp_path)
    with pytest.raises(ConfigError, match="--resume"):
        collect(cfg, out=tmp_path)
    with pytest.raises(ConfigError, match="pose_noise"):
        collect(small_config(pose_noise=[0.0, 0.4]), out=tmp_path, resume=True)
    with pytest.raises(ConfigError, match="env.n_vehicles"):
        collect(small_config(env={"n_vehicles": 3, "duration": 3.0}), out=tmp_path, resume=True)


def test_a_dataset_written_before_a_config_field_existed_still_resumes(tmp_path):
    """A manifest without a field added later (``driver_ensemble``, session 10) reads as that field's default."""
    cfg = small_config()
    collect(cfg, out=tmp_path)
    path = tmp_path / "manifest.json"
    manifest = json.loads(path.read_text())
    del manifest["config"]["driver_ensemble"]
    path.write_text(json.dumps(manifest))
    assert collect(dataclasses.replace(cfg, episodes=2), out=tmp_path, resume=True)["new_episodes"] == 1
    with pytest.raises(ConfigError, match="driver_ensemble.window"):
        collect(small_config(episodes=3, driver_ensemble={"window": 4}), out=tmp_path, resume=True)


def test_resume_on_an_empty_directory_starts_fresh(tmp_path):
    summary = collect(small_config(), out=tmp_path / "new", resume=True)
    assert summary["new_episodes"] == 1


@pytest.mark.parametrize("override, field", [
    ({"episodes": 0}, "episodes"),
    ({"seed": -1}, "seed"),
    ({"scenarios": []}, "scenarios"),
    ({"scenarios": ["occluded_crossing", "nowhere"]}, "scenarios[1]"),
    ({"latency_ms": [0, 100]}, "latency_ms[1]"),
    ({"latency_ms": [1200]}, "latency_ms[0]"),
    ({"latency_ms": []}, "latency_ms"),
    ({"packet_loss": [0.5, 0.2]}, "packet_loss[1]"),
    ({"packet_loss": [0.0, 1.5]}, "packet_loss[1]"),
    ({"packet_loss": [0.1]}, "packet_loss"),
    ({"pose_noise": [-0.1, 0.2]}, "pose_noise[0]"),
    ({"comm_range": -5.0}, "comm_range"),
    ({"policy": "telepathy"}, "policy"),
    ({"env": {"n_vehicles": 9}}, "env.n_vehicles"),
    ({"latency_ms": ["fast"]}, "latency_ms"),
    ({"bogus": 1}, "bogus"),
    ({"workers": 0}, "workers"),
])
def test_bad_config_values_name_the_field(override, field):
    with pytest.raises(ConfigError) as err:
        merge_config(CollectConfig, override, origin="test")
    assert field in str(err.value)


def test_shipped_configs_load():
    default = load_config(CollectConfig, "collect", "default")
    smoke = load_config(CollectConfig, "collect", "smoke")
    assert default.policy == smoke.policy == "expert"
    assert smoke.episodes <= 3 and smoke.env.duration <= 5
    assert default.episodes > smoke.episodes


def test_occlusion_config_collects_the_occlusion_benchmark_scenarios_on_other_episodes():
    """`configs/collect/occlusion.yaml` is extra data for the `occlusion` benchmark: exactly its scenarios, other
    episodes than the default dataset's, and the contrast plan that `loss.contrast_weight` reads."""
    occlusion = load_config(CollectConfig, "collect", "occlusion")
    default = load_config(CollectConfig, "collect", "default")
    routes = load_benchmark("occlusion").routes
    assert sorted(occlusion.scenarios) == sorted({r.scenario for r in routes})
    assert occlusion.seed != default.seed
    seeds = {episode_spec(occlusion, i).env_seed for i in range(occlusion.episodes)}
    assert not seeds & {episode_spec(default, i).env_seed for i in range(default.episodes)}
    assert not seeds & {r.seed for r in routes}  # no held-out benchmark episode
    assert occlusion.contrast == "expert_ego" and occlusion.perturb.stop_prob > 0


def test_killed_run_leaves_no_directory_that_the_loader_would_take(tmp_path):
    cfg = small_config()
    collect(cfg, out=tmp_path)
    shutil.copytree(episode_dir(tmp_path, 0), tmp_path / "episodes" / ".000000.tmp-1")
    shutil.copytree(episode_dir(tmp_path, 0), tmp_path / "episodes" / "000001-partial")
    assert [i for i, _ in discover_episodes(tmp_path)] == [0]


def test_plan_labels_are_the_clean_expert_plan_while_perturbations_drive(tmp_path):
    cfg = small_config(labels="plan", perturb={"prob": 1.0, "segment": 0.4, "speed_scale": [1.3, 1.3],
                                               "lateral": 0.5}, env={"n_vehicles": 2, "duration": 4.0})
    collect(cfg, out=tmp_path)
    plans: dict = {}
    steps, _ = replay(cfg, 0, plans)
    ds = ExpertDataset(tmp_path, min_future=0)
    assert ds.exclude_status == () and ds.labels == "plan"
    labelled = 0
    for i in range(len(ds)):
        item = ds[i]
        key = (f"vehicle_{int(item['vehicle'])}", int(item["step"]))
        obs, _ = steps[key[1]][key[0]]
        assert torch.equal(item["bev"][-1], torch.from_numpy(obs["bev"][-1]))  # the same (perturbed) states
        if key in plans:
            labelled += 1
            assert bool(item["waypoints_valid"].all())
            np.testing.assert_array_equal(item["waypoints"].numpy(), plans[key])
        else:  # the terminal frame: no plan was made from it
            assert not bool(item["waypoints_valid"].any())
    assert labelled == len(plans) > 0
    meta = json.loads((episode_dir(tmp_path, 0) / "episode.json").read_text())
    assert meta["labels"] == "plan" and meta["perturbed_fraction"] == 1.0
    # the perturbation changed what was driven: the same episode without it reaches other states
    clean = small_config(labels="plan", env={"n_vehicles": 2, "duration": 4.0})
    other, _ = replay(clean, 0)
    assert any(not np.allclose(other[-1][a][1], steps[-1][a][1]) for a in other[-1] if a in steps[-1])


def test_stop_perturbation_brings_the_vehicles_to_a_standstill_while_the_labels_go(tmp_path):
    cfg = small_config(labels="plan", perturb={"prob": 1.0, "segment": 4.0, "stop_prob": 1.0},
                       env={"n_vehicles": 2, "duration": 4.0})
    collect(cfg, out=tmp_path)
    ds = ExpertDataset(tmp_path, min_future=0)
    speed, vehicle, step = (ds.column(k).reshape(-1) for k in ("speed", "vehicle", "step"))
    for v in np.unique(vehicle):  # every vehicle brakes from its initial speed to a standstill and stays there
        mine = vehicle == v
        assert speed[mine & (step == 0)].item() > 1.0 and (mine & (step >= 10)).sum() >= 5
        assert (speed[mine & (step >= 10)] < 0.3).all()  # stopped after 2 s
    standing = np.nonzero(speed < 0.3)[0]
    wps, valid = ds.column("waypoints", standing), ds.column("waypoints_valid", standing).all(-1)  # (N, T_f, 2), (N,)
    lengths = np.linalg.norm(np.diff(wps, axis=1, prepend=0.0), axis=-1).sum(-1)[valid]  # (N_valid,) [m] from origin
    assert lengths.max() > 2.0  # the labels are the expert's own plans from standstill: it would go


def test_retime_plan_scales_progress_along_the_path():
    wp = np.stack([np.arange(1, 11) * 1.0, np.zeros(10)], axis=1).astype(np.float32)  # 5 m/s straight ahead
    np.testing.assert_allclose(retime_plan(wp, 0.5)[:, 0], np.arange(1, 11) * 0.5, atol=1e-6)
    np.testing.assert_allclose(retime_plan(wp, 1.5)[:, 0], np.arange(1, 11) * 1.5, atol=1e-5)  # extended
    np.testing.assert_allclose(retime_plan(wp, 1.0), wp, atol=1e-6)
    # a quarter circle keeps its shape: retimed points lie on the same circle
    theta = np.linspace(0.1, 1.0, 10)
    arc = np.stack([10 * np.sin(theta), 10 * (1 - np.cos(theta))], axis=1).astype(np.float32)
    r = np.linalg.norm(retime_plan(arc, 0.7) - np.array([0.0, 10.0]), axis=1)
    np.testing.assert_allclose(r, 10.0, atol=0.05)
    stop = np.zeros((10, 2), np.float32)
    np.testing.assert_array_equal(retime_plan(stop, 1.3), stop)  # a standing plan stays standing


def test_perturber_redraws_per_segment_and_is_seeded():
    cfg = PerturbConfig(prob=1.0, segment=1.0, speed_scale=[1.0, 1.0], lateral=1.0, ramp=1)
    plan = {"vehicle_0": np.stack([np.arange(1, 11) * 1.0, np.zeros(10)], axis=1).astype(np.float32)}
    a, b = Perturber(cfg, seed=3), Perturber(cfg, seed=3)
    shifts = [float(a(t, plan)["vehicle_0"][0, 1]) for t in range(10)]
    assert shifts == [float(b(t, plan)["vehicle_0"][0, 1]) for t in range(10)]
    assert len(set(shifts[:5])) == 1 and len(set(shifts[5:])) == 1 and shifts[0] != shifts[5]  # 5 steps = 1 s
    assert all(abs(s) <= 1.0 for s in shifts)
    off = Perturber(PerturbConfig(prob=0.0), seed=3)
    assert off(0, plan)["vehicle_0"] is plan["vehicle_0"]


def test_stop_perturbation_stands_still_and_leaves_other_draws_as_they_were():
    plan = {"vehicle_0": np.stack([np.arange(1, 11) * 1.0, np.zeros(10)], axis=1).astype(np.float32)}
    stops = Perturber(PerturbConfig(prob=1.0, segment=0.2, lateral=0.5, stop_prob=0.5), seed=5)
    executed = [stops(t, plan)["vehicle_0"] for t in range(200)]
    standing = [bool(np.all(wp == 0.0)) for wp in executed]
    assert 60 < sum(standing) < 140  # about half the segments stand still: the plan stays at its origin
    assert all(np.abs(wp).max() > 0.5 for wp, s in zip(executed, standing) if not s)  # the others still move
    # stop_prob=0 draws nothing more: the perturbations, and so a dataset, are those drawn before it existed
    cfg = PerturbConfig(prob=0.7, segment=0.2, speed_scale=[1.0, 1.0], lateral=1.0, ramp=1, stop_prob=0.0)
    off, rng = Perturber(cfg, seed=5), np.random.default_rng(5)
    for t in range(50):  # one segment per step: (active, scale, lateral) in that order, nothing else
        active, _, lateral = rng.random() < 0.7, rng.uniform(1.0, 1.0), rng.uniform(-1.0, 1.0)
        assert float(off(t, plan)["vehicle_0"][0, 1]) == pytest.approx(lateral if active else 0.0, abs=1e-6)
    with pytest.raises(ValueError, match="perturb.stop_prob"):
        PerturbConfig(stop_prob=1.5)


def test_perturbation_needs_plan_labels():
    with pytest.raises(ConfigError, match="labels=plan"):
        small_config(labels="future", perturb={"prob": 0.5})
    with pytest.raises(ValueError, match="labels"):
        small_config(labels="actual")


def test_contrast_gap_is_the_distance_between_the_two_plans_from_each_state(tmp_path):
    """contrast=expert_ego: every labelled frame stores the mean L2 between the expert's plan and the ego-view
    expert's plan from the same state; the contrast never drives (the data equal a run without it)."""
    cfg = small_config(labels="plan", contrast="expert_ego", scenarios=["ghost_pedestrian"],
                       env={"n_vehicles": 2, "duration": 8.0})
    collect(cfg, out=tmp_path / "with")
    collect(dataclasses.replace(cfg, contrast=""), out=tmp_path / "without")
    a, b = episode_tensors(tmp_path / "with")[0], episode_tensors(tmp_path / "without")[0]
    contrast_keys = {("frames", k) for k in ("contrast_gap", "contrast_waypoints", "contrast_valid")}
    for key in a.keys(True, True):
        if key not in contrast_keys:
            assert torch.equal(a[key], b[key]), key
    assert not b["frames", "contrast_gap"].any() and not b["frames", "contrast_valid"].any()
    assert not b["frames", "contrast_waypoints"].any()
    # recompute the gap of every frame by replaying the episode with both policies
    spec = episode_spec(cfg, 0)
    env = V2XParallelEnv(spec.env, spec.channel)
    expert, ego_view = POLICIES["expert"](), POLICIES["expert_ego"]()
    obs, _ = env.reset(seed=spec.env_seed)
    expert.reset(env)
    ego_view.reset(env)
    want: dict = {}
    want_plan: dict = {}
    while env.agents:
        plans, other = expert.act(env, obs), ego_view.act(env, obs)
        for agent, wp in plans.items():
            want[(int(agent.split("_")[1]), env.step_count)] = np.linalg.norm(wp - other[agent], axis=-1).mean()
            want_plan[(int(agent.split("_")[1]), env.step_count)] = np.asarray(other[agent], np.float32)
        obs, _, _, _, _ = env.step(plans)
    frames = a["frames"]
    got = {(int(v), int(t)): float(g) for v, t, g in zip(frames["vehicle"], frames["step"], frames["contrast_gap"])}
    for key, gap in got.items():
        assert gap == pytest.approx(want.get(key, 0.0), abs=1e-5), key  # the terminal frame (no plan): 0
    # the contrast plan itself is stored, valid exactly where it was made
    for i, (v, t) in enumerate(zip(frames["vehicle"].tolist(), frames["step"].tolist())):
        plan = want_plan.get((v, t))
        assert bool(frames["contrast_valid"][i].all()) == (plan is not None) == bool(frames["contrast_valid"][i].any())
        if plan is not None:
            np.testing.assert_allclose(frames["contrast_waypoints"][i].numpy(), plan, atol=1e-6)
    assert max(got.values()) > 0.5  # the hidden pedestrian changes the expert's plan somewhere


def test_contrast_needs_plan_labels_and_a_known_policy():
    with pytest.raises(ConfigError, match="contrast.*labels=plan"):
        small_config(labels="future", contrast="expert_ego")
    with pytest.raises(ConfigError, match="contrast"):
        small_config(labels="plan", contrast="telepathy")


def test_a_dataset_without_contrast_gap_reads_it_as_zeros(tmp_path):
    collect(small_config(), out=tmp_path)
    path = episode_dir(tmp_path, 0) / EPISODE_DATA
    td = TensorDict.load_memmap(path).clone()
    for key in ("contrast_gap", "contrast_waypoints", "contrast_valid"):
        del td["frames", key]  # as written before the fields existed
    shutil.rmtree(path)
    td.memmap_(path)
    ds = ExpertDataset(tmp_path)
    assert torch.equal(ds[0]["contrast_gap"], torch.tensor(0.0))
    assert torch.equal(ds[0]["contrast_waypoints"], torch.zeros(S.T_FUTURE, 2))
    assert torch.equal(ds[0]["contrast_valid"], torch.zeros(S.T_FUTURE, dtype=torch.bool))
    batch = ds.load_into_memory().batch(np.arange(len(ds)))
    assert not batch["contrast_gap"].any() and not batch["contrast_valid"].any()
    assert batch["contrast_waypoints"].shape == (len(ds), S.T_FUTURE, 2)


def _sigterm_in_episode(monkeypatch, index: int):
    """Patch the episode rollout to send this process SIGTERM as episode ``index`` starts; returns the real one."""
    import signal

    real = collect_module.rollout_episode

    def rollout(cfg, i):
        if i == index:
            signal.raise_signal(signal.SIGTERM)
        return real(cfg, i)

    monkeypatch.setattr(collect_module, "rollout_episode", rollout)
    return real


def test_a_signal_stops_the_collection_after_its_episode_and_the_cli_resumes_it(tmp_path, monkeypatch):
    """SIGTERM while an episode is collected: that episode is finished and written, no other starts, the run
    stops as interrupted saying how to continue, and ``d2p-rl collect --resume --out DIR`` alone (DIR's own
    config.yaml, not the default one) completes the dataset an uninterrupted run writes."""
    import signal

    from d2p_rl.cli import main

    cfg = small_config(episodes=4)
    collect(cfg, out=tmp_path / "whole")
    real = _sigterm_in_episode(monkeypatch, 1)
    before = signal.getsignal(signal.SIGTERM)
    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt, match=rf"stopped by SIGTERM after 2 of 4 episodes; {run} holds them: "
                                                rf"continue with d2p-rl collect --resume --out {run}"):
        collect(cfg, out=run)
    assert signal.getsignal(signal.SIGTERM) == before
    assert [e["index"] for e in load_manifest(run)["episodes"]] == [0, 1]
    monkeypatch.setattr(collect_module, "rollout_episode", real)
    assert main(["collect", "--resume", "--out", str(run)]) == 0
    assert_same_dataset(tmp_path / "whole", run)


def test_sigterm_to_the_process_group_stops_a_pooled_collection_that_resumes(tmp_path, group_sigterm):
    """A scheduler's SIGTERM reaches the collection's workers too: the parent keeps the written episodes, says how
    to continue instead of failing on the dead pool, and --resume completes the dataset."""
    from d2p_rl.cli import main

    run, ref = tmp_path / "run", tmp_path / "ref"
    err = group_sigterm(["collect", "--config", "smoke", "episodes=8", "workers=2", "--out", str(run)], tmp_path,
                        lambda: (run / "manifest.json").is_file() and len(load_manifest(run)["episodes"]) >= 2)
    assert f"continue with d2p-rl collect --resume --out {run}" in err
    assert 2 <= len(load_manifest(run)["episodes"]) < 8
    assert main(["collect", "--resume", "--out", str(run), "workers=1"]) == 0
    collect(load_config(CollectConfig, "collect", "smoke", ["episodes=8"]), out=ref)
    assert_same_dataset(ref, run)


def test_a_signal_in_the_last_episode_still_stops_the_caller(tmp_path, monkeypatch):
    """A stop asked for while the last episode runs: the dataset is complete and summarised, and the stop is not
    swallowed (imitate would otherwise train on with the scheduler's SIGTERM spent)."""
    cfg = small_config(episodes=2)
    _sigterm_in_episode(monkeypatch, 1)
    with pytest.raises(KeyboardInterrupt, match=rf"after the last episode; {tmp_path} is complete: continue with R"):
        collect(cfg, out=tmp_path, resume_hint="R")
    assert [e["index"] for e in load_manifest(tmp_path)["episodes"]] == [0, 1]
    assert json.loads((tmp_path / "summary.json").read_text())["episodes"] == 2
