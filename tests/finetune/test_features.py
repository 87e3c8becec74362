"""The frozen-feature / trainable-head split reproduces Planner.forward, also after the head was trained."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from d2p_rl.finetune.features import PlannerSplit, example_observation, freeze_for_finetuning
from d2p_rl.finetune.modules import build_actor
from d2p_rl.model import build_planner, load_planner_config


def _obs(batch: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = example_observation(batch)
    obs["bev"] = torch.randint(0, 256, obs["bev"].shape, dtype=torch.uint8, generator=g)
    obs["rsu_bev"] = torch.randint(0, 256, obs["rsu_bev"].shape, dtype=torch.uint8, generator=g)
    obs["target"] = torch.randn(batch, 2, generator=g) * 8
    obs["speed"] = torch.rand(batch, 1, generator=g) * 8
    obs["rsu_pose"] = torch.randn(batch, 3, generator=g) * 3
    obs["rsu_valid"] = (torch.arange(batch) % 3 != 1).float()[:, None]  # some RSU messages missing
    obs["rsu_age"] = torch.rand(batch, 1, generator=g)
    return obs


@pytest.mark.parametrize("variant", ["tiny", "tiny+no_moe", "tiny+no_ar", "tiny+single", "tiny+late_fusion",
                                     "tiny+perception_fusion"])
def test_head_of_frozen_features_equals_planner_forward_after_training_the_head(variant):
    torch.manual_seed(0)
    planner = build_planner(load_planner_config(variant))
    split = PlannerSplit(planner)
    obs = _obs(5)
    feats = split.features(obs)
    assert not any(v.requires_grad for v in feats.values())
    trainable = freeze_for_finetuning(planner)
    with torch.no_grad():  # as if PPO had moved the decoder and the routers a lot
        for p in trainable:
            p.add_(torch.randn_like(p) * 0.5)
    ref = planner(obs)
    out = split.head_from(feats)
    # waypoints of up to ~10 m through two computation orders: float32 reassociation reaches ~2e-5 m
    torch.testing.assert_close(out.waypoints, ref.waypoints, atol=1e-4, rtol=1e-5)
    assert out.router_logits.keys() == ref.router_logits.keys()
    for name in ref.router_logits:
        torch.testing.assert_close(out.router_logits[name], ref.router_logits[name], atol=1e-5, rtol=1e-5)
        assert torch.equal(out.expert_indices[name], ref.expert_indices[name])
    out.waypoints.sum().backward()
    assert all(p.grad is not None for p in planner.param_groups()["decoder"])
    assert all(p.grad is not None for p in planner.param_groups()["router"])
    frozen = [p for n, p in planner.named_parameters() if not p.requires_grad]
    assert frozen and all(p.grad is None for p in frozen)


def test_zero_features_of_departed_vehicles_stay_finite_with_finite_gradients():
    planner = build_planner(load_planner_config("tiny"))
    split = PlannerSplit(planner)
    feats = {k: torch.zeros(3, *shape, dtype=torch.bool if k == "context_mask" else torch.float32)
             for k, shape in split.feature_shapes().items()}
    out = split.head_from(feats)
    assert torch.isfinite(out.waypoints).all()
    out.waypoints.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in planner.param_groups()["decoder"] if p.grad is not None)


def test_deterministic_actor_drives_with_the_planner_waypoints_and_samples_around_them():
    torch.manual_seed(0)
    planner = build_planner(load_planner_config("tiny"))
    freeze_for_finetuning(planner)
    split = PlannerSplit(planner)
    actor = build_actor(split, init_std=0.1)
    obs = _obs(4, seed=1)
    feats = split.features(obs)
    from tensordict import TensorDict

    td = TensorDict({("vehicle", "features", k): v for k, v in feats.items()}, batch_size=[])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td.clone())
    torch.testing.assert_close(det["vehicle", "action"], planner(obs).waypoints, atol=1e-5, rtol=1e-5)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        rnd = actor(td.clone())
    noise = rnd["vehicle", "action"] - rnd["vehicle", "loc"]
    assert 0.05 < float(noise.std()) < 0.2  # std 0.1 m per coordinate
    assert rnd["vehicle", "action_log_prob"].shape == (4,)  # one log-prob per vehicle (event dims 10 x 2)
