"""Counterfactual erasure: the expert that ignores a kind of road user, its plans in the dataset, the erasure
of that kind from both rasters, and the objective that trains the erased samples on the counterfactual plan."""

import csv
from dataclasses import replace

import numpy as np
import pytest
import torch

from d2p_rl import spaces as S
from d2p_rl.config import ConfigError, load_config, merge_config
from d2p_rl.envs import parallel_env
from d2p_rl.envs.expert import ExpertConfig, ExpertPolicy, VulnerableRoadUser
from d2p_rl.envs.raster import VELOCITY_ZERO
from d2p_rl.imitation.augment import erase_kind, shows_kind
from d2p_rl.imitation.collect import CollectConfig, collect
from d2p_rl.imitation.dataset import ExpertDataset, collate
from d2p_rl.imitation.train import ImitateConfig, Objective, imitate
from d2p_rl.model import build_planner, load_planner_config


def _rasters(channels: tuple[str, ...], B: int = 3, T: int = 2, H: int = 6, W: int = 6) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    bev = torch.randint(0, 255, (B, T, len(channels), H, W), dtype=torch.uint8, generator=g)
    for kind in ("vrus", "vehicles"):
        bev[:, :, channels.index(kind)] = 0
    bev[:, :, channels.index("vrus"), 1, 1] = 255  # a pedestrian
    bev[:, :, channels.index("vehicles"), 3:5, 2:4] = 255  # a car
    bev[:, :, channels.index("vehicles"), 1, 1] = 255  # ... that touches the pedestrian's pixel
    return bev


@pytest.mark.parametrize("channels", [S.EGO_CHANNELS, S.RSU_CHANNELS])
def test_erase_kind_clears_that_kind_and_its_velocity_in_every_frame_of_the_hit_samples_only(channels):
    bev = _rasters(channels)
    before = bev.clone()
    hit = torch.tensor([True, False, True])
    out = erase_kind(bev, channels, "vrus", hit)
    assert torch.equal(bev, before)  # a new tensor
    v, vx, vy, car = (channels.index(c) for c in ("vrus", "vx", "vy", "vehicles"))
    assert torch.equal(out[1], bev[1])  # not hit: untouched
    assert not out[hit][:, :, v].any()  # no pedestrian left, in any frame
    assert (out[hit][:, :, vx, 1, 1] == VELOCITY_ZERO).all() and (out[hit][:, :, vy, 1, 1] == VELOCITY_ZERO).all()
    assert torch.equal(out[hit][:, :, car], bev[hit][:, :, car])  # the car's occupancy stays, the shared pixel too
    keep = torch.ones(6, 6, dtype=torch.bool)
    keep[1, 1] = False
    assert torch.equal(out[hit][..., keep], bev[hit][..., keep][:, :, :, :])  # every other pixel of every layer
    assert shows_kind(bev, channels, "vrus").all() and not shows_kind(out, channels, "vrus")[hit].any()


def test_the_expert_that_ignores_vrus_plans_as_if_they_were_not_there():
    """Over a vru_emerging episode: the ignoring expert's plan equals the expert's with the VRUs taken out of
    the road, at every step, and differs from the expert's own when the VRU is in its way."""
    env = parallel_env(n_vehicles=1, scenario="vru_emerging", traffic_scale=0.0)
    obs, _ = env.reset(seed=1)
    expert, blind = ExpertPolicy(), ExpertPolicy(ExpertConfig(ignore=["vrus"]))
    differs = 0
    for _ in range(60):
        if not env.agents:
            break
        plan, cf = expert.plan(env, "vehicle_0"), blind.plan(env, "vehicle_0")
        road = env.world.road.vehicles
        vrus = [o for o in road if isinstance(o, VulnerableRoadUser)]
        env.world.road.vehicles = [o for o in road if not isinstance(o, VulnerableRoadUser)]
        try:
            without = expert.plan(env, "vehicle_0")
        finally:
            env.world.road.vehicles = road
        np.testing.assert_array_equal(cf, without)
        differs += bool(vrus) and float(np.abs(plan - cf).max()) > 0.5
        obs, *_ = env.step({"vehicle_0": plan})
    assert differs > 0


def test_ignore_refuses_an_unknown_kind_naming_the_field():
    with pytest.raises(ValueError, match=r"expert.ignore\[0\].*vrus, vehicles"):
        ExpertConfig(ignore=["bikes"])


def test_collect_stores_the_counterfactual_plan_beside_the_label(tmp_path):
    cfg = load_config(CollectConfig, "collect", "smoke")
    collect(replace(cfg, counterfactual="vrus", scenarios=["vru_emerging"], episodes=1,
                    env=replace(cfg.env, duration=8.0)), out=tmp_path / "vru")
    b = collate([x for x in ExpertDataset(tmp_path / "vru")])
    assert torch.equal(b["cf_valid"], b["waypoints_valid"])
    gap = (b["cf_waypoints"] - b["waypoints"]).norm(dim=-1).mean(-1)  # (N,) [m]
    torch.testing.assert_close(b["cf_gap"], gap, rtol=1e-5, atol=1e-5)
    assert (b["cf_gap"] > 0.5).any()  # somewhere the VRU changes the expert's plan
    # without any VRU in the scene the counterfactual plan is the label itself
    collect(replace(cfg, counterfactual="vrus", scenarios=["occluded_crossing"], episodes=1,
                    env=replace(cfg.env, vrus=False)), out=tmp_path / "none")
    b = collate([x for x in ExpertDataset(tmp_path / "none")])
    assert torch.equal(b["cf_waypoints"], b["waypoints"]) and not b["cf_gap"].any()


def test_collect_refuses_a_counterfactual_it_cannot_label():
    with pytest.raises(ValueError, match=r"counterfactual='bikes'.*vrus, vehicles"):
        merge_config(CollectConfig, overrides=["counterfactual=bikes"])
    with pytest.raises(ConfigError, match=r"policy='route' is not one"):
        merge_config(CollectConfig, overrides=["counterfactual=vrus", "policy=route"])


def test_the_objective_trains_the_erased_samples_on_the_counterfactual_plan(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    for key, channels in (("bev", S.EGO_CHANNELS), ("rsu_bev", S.RSU_CHANNELS)):
        batch[key][:, :, channels.index("vrus")] = 0
    has_vru = torch.tensor([True, False, True, True, True, False])
    batch["bev"][has_vru, :, S.EGO_CHANNELS.index("vrus"), 20:22, 30] = 255  # a pedestrian ahead
    batch["cf_waypoints"] = batch["waypoints"] + torch.tensor([2.0, 0.0])  # [m] the plan without it
    batch["cf_valid"] = torch.ones(6, S.T_FUTURE, dtype=torch.bool)
    batch["cf_valid"][3] = False  # sample 3: no counterfactual plan
    drawn = torch.tensor([True, True, True, True, False, False])  # 1: nothing to erase; 4: not drawn
    erased = torch.tensor([True, False, True, False, False, False])
    planner = build_planner(load_planner_config("tiny")).eval()
    seen = {}

    class Spy(torch.nn.Module):  # records what the objective shows the planner
        def __init__(self) -> None:
            super().__init__()
            self.inner = planner

        def forward(self, obs):
            seen.update(obs)
            return self.inner(obs)

    obj = Objective(Spy(), ImitateConfig().loss, torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3},
                    counterfactual_kind="vrus")
    with torch.no_grad():
        _, parts, out = obj(batch, 0.0, counterfactual=drawn)
        obs = {k: batch[k] for k in S.VEHICLE_OBS_KEYS}
        full = planner(obs)
        gone = planner(dict(obs, bev=erase_kind(obs["bev"], S.EGO_CHANNELS, "vrus", erased)))
    torch.testing.assert_close(out.waypoints[erased], gone.waypoints[erased], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.waypoints[~erased], full.waypoints[~erased], rtol=1e-5, atol=1e-5)
    assert not shows_kind(seen["bev"], S.EGO_CHANNELS, "vrus")[erased].any()
    assert torch.equal(seen["bev"][~erased], batch["bev"][~erased])
    assert torch.equal(batch["bev"][:, :, S.EGO_CHANNELS.index("vrus")].flatten(1).any(1), has_vru)  # untouched
    target = torch.where(erased[:, None, None], batch["cf_waypoints"], batch["waypoints"])
    per_sample = (out.waypoints - target).abs().sum(-1).mean(-1) / 2  # (B,) all 10 valid
    torch.testing.assert_close(parts["train/l1"], per_sample.mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(parts["augment/counterfactual"], torch.tensor(2 / 6))


def test_a_road_user_only_in_an_rsu_message_the_planner_does_not_get_is_not_erased(data):
    """A VRU drawn only in the RSU raster of a message that is invalid, or dropped by ``rsu_drop``, is not in the
    planner's input: erasing it would train a new label on an unchanged input, so the sample keeps its label."""
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(4)])
    for key, channels in (("bev", S.EGO_CHANNELS), ("rsu_bev", S.RSU_CHANNELS)):
        batch[key][:, :, channels.index("vrus")] = 0
    batch["rsu_bev"][:, :, S.RSU_CHANNELS.index("vrus"), 30, 30] = 255  # a pedestrian only the RSU draws
    batch["rsu_valid"] = torch.tensor([[1.0], [0.0], [1.0], [1.0]])  # 1: the message did not arrive
    rsu_drop = torch.tensor([False, False, True, False])  # 2: dropped by the augmentation
    batch["cf_waypoints"] = batch["waypoints"] + torch.tensor([2.0, 0.0])
    batch["cf_valid"] = torch.ones(4, S.T_FUTURE, dtype=torch.bool)
    planner = build_planner(load_planner_config("tiny")).eval()
    obj = Objective(planner, ImitateConfig().loss, torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3},
                    counterfactual_kind="vrus")
    with torch.no_grad():
        _, parts, out = obj(batch, 0.0, rsu_drop=rsu_drop, counterfactual=torch.ones(4, dtype=torch.bool))
    erased = torch.tensor([True, False, False, True])  # only where the planner gets the RSU message
    target = torch.where(erased[:, None, None], batch["cf_waypoints"], batch["waypoints"])
    per_sample = (out.waypoints - target).abs().sum(-1).mean(-1) / 2  # (B,)
    torch.testing.assert_close(parts["train/l1"], per_sample.mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(parts["augment/counterfactual"], torch.tensor(2 / 4))


def test_counterfactual_weight_weights_both_halves_of_the_states_that_kind_changes(data):
    ds = ExpertDataset(data, min_future=10)
    batch = collate([ds[i] for i in range(6)])
    for key, channels in (("bev", S.EGO_CHANNELS), ("rsu_bev", S.RSU_CHANNELS)):
        batch[key][:, :, channels.index("vrus")] = 0
    batch["bev"][:3, :, S.EGO_CHANNELS.index("vrus"), 20:22, 30] = 255  # samples 0-2 show a pedestrian
    batch["cf_waypoints"] = batch["waypoints"] + torch.tensor([1.0, 0.0])
    batch["cf_valid"] = torch.ones(6, S.T_FUTURE, dtype=torch.bool)
    batch["cf_gap"] = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0, 0.0])  # where the pedestrian changes the plan
    drawn = torch.tensor([True, True, False, False, False, False])
    erased = torch.tensor([True, True, False, False, False, False])
    planner = build_planner(load_planner_config("tiny")).eval()
    loss = replace(ImitateConfig().loss, counterfactual_weight=3.0)
    with torch.no_grad():
        _, parts, out = Objective(planner, loss, torch.zeros(6, 4), torch.ones(4), {"ego": 3, "road": 3},
                                  counterfactual_kind="vrus")(batch, 0.0, counterfactual=drawn)
    target = torch.where(erased[:, None, None], batch["cf_waypoints"], batch["waypoints"])
    per_sample = (out.waypoints - target).abs().sum(-1).mean(-1) / 2  # (B,)
    w = torch.tensor([3.0, 1.0, 3.0, 3.0, 1.0, 1.0])  # erased or not, by cf_gap
    torch.testing.assert_close(parts["train/l1"], (per_sample * w).sum() / w.sum(), rtol=1e-5, atol=1e-6)


def test_ego_max_pools_the_ego_streams_object_layers_only():
    base, ego = load_planner_config("default", "road_max"), load_planner_config("default", "road_max", "ego_max")
    assert ego.ego_motion.max_pool == ["vehicles", "vrus"] and base.ego_motion.max_pool == []
    assert replace(ego, ego_motion=base.ego_motion, name=base.name) == base  # nothing else differs
    assert load_planner_config("single", "ego_max").ego_motion.max_pool == ["vehicles", "vrus"]


def test_counterfactual_rate_needs_data_with_a_counterfactual(data, tmp_path):
    cfg = merge_config(ImitateConfig, {"model": ["tiny"], "max_steps": 1, "eval_benchmark": "",
                                       "counterfactual_rate": 0.5})
    with pytest.raises(ConfigError, match=r"counterfactual_rate=0.5 needs data collected with one "
                                          r"counterfactual kind"):
        imitate(cfg, out=tmp_path, data=data)
    cfg = merge_config(ImitateConfig, {"model": ["tiny"], "max_steps": 1, "eval_benchmark": "",
                                       "loss": {"counterfactual_weight": 3.0}})
    with pytest.raises(ConfigError, match=r"loss.counterfactual_weight=3.0 needs data .* \(set "
                                          r"loss.counterfactual_weight=1 or"):
        imitate(cfg, out=tmp_path, data=data)
    with pytest.raises(ValueError, match=r"counterfactual_rate"):
        merge_config(ImitateConfig, overrides=["counterfactual_rate=1.5"])


def test_a_tiny_run_with_counterfactual_erasure_trains_and_logs_it(data, tmp_path):
    cfg = load_config(CollectConfig, "collect", "smoke")
    small = replace(cfg, scenarios=["vru_emerging"], env=replace(cfg.env, duration=6.0))
    collect(replace(small, counterfactual="vrus"), out=tmp_path / "data")
    # a dataset without a counterfactual (``data``, e.g. an older DAgger round) may train beside it
    icfg = merge_config(ImitateConfig, {"model": ["tiny"], "max_steps": 3, "batch_size": 16, "val_fraction": 0.3,
                                        "log_every": 1, "eval_benchmark": "", "counterfactual_rate": 1.0,
                                        "extra_data": [str(data)]})
    imitate(icfg, out=tmp_path / "run", data=tmp_path / "data")
    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    shares = [float(r["augment/counterfactual"]) for r in rows if r.get("augment/counterfactual")]
    assert len(shares) == 3 and max(shares) > 0  # every step logs it; some samples were erased
    collect(replace(small, counterfactual="vehicles", episodes=1), out=tmp_path / "other")
    with pytest.raises(ConfigError, match=r"needs data collected with one counterfactual kind.*vehicles"):
        imitate(replace(icfg, extra_data=[str(tmp_path / "other")]), out=tmp_path / "mixed", data=tmp_path / "data")
