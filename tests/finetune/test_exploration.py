"""Held (temporally correlated) exploration: the env holds the noise for ``noise_hold`` steps, the actor adds it
to the planner's waypoints, and the log-prob stays the per-step Normal marginal."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from d2p_rl.config import to_dict
from d2p_rl.finetune.config import PPOConfig
from d2p_rl.finetune.env import EnvFactory, HeldNoise
from d2p_rl.finetune.features import PlannerSplit, freeze_for_finetuning
from d2p_rl.finetune.modules import build_actor, build_policy, uses_held_noise
from d2p_rl.model import build_planner, load_planner_config


@pytest.fixture(scope="module")
def held_rollout():
    torch.manual_seed(0)  # the planner's init decides how the vehicles drive (and whether an episode ends early)
    cfg = load_planner_config("tiny")
    planner = build_planner(cfg).eval()
    factory = EnvFactory({"n_vehicles": 2, "duration": 3.0, "scenario": "occluded_crossing"}, {}, to_dict(cfg),
                         planner.state_dict(), (0, 100), seed=0, noise_hold=3)
    env = factory()
    check_env_specs(env)
    freeze_for_finetuning(planner)
    actor = build_actor(PlannerSplit(planner), init_std=0.1, exploration="held")
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        batch = env.rollout(9, policy=build_policy(actor), break_when_any_done=False)
    return env, actor, batch


def test_noise_is_held_for_noise_hold_steps_then_redrawn(held_rollout):
    _, _, batch = held_rollout
    noise = batch.get(("vehicle", "noise"))  # (T, n_vehicles, T_f, 2)
    assert noise.shape == (9, 2, 10, 2)
    changed = [bool((noise[t + 1] != noise[t]).any()) for t in range(8)]
    # redrawn every noise_hold = 3 steps, and at the reset after an episode ends (the count restarts there)
    done = batch.get(("next", "done")).flatten().tolist()
    expected, age = [], 0
    for t in range(8):
        age = 0 if done[t] else age + 1
        expected.append(done[t] or age == 3)
        age %= 3
    assert changed == expected
    assert any(e and not d for e, d in zip(expected, done))  # the hold itself is exercised, not only resets
    assert not torch.equal(noise[0, 0], noise[0, 1])  # vehicles explore independently


def test_held_action_is_mean_plus_scaled_noise_and_log_prob_is_the_normal_marginal(held_rollout):
    _, actor, batch = held_rollout
    loc, scale = batch.get(("vehicle", "loc")), batch.get(("vehicle", "scale"))
    action = batch.get(("vehicle", "action"))
    torch.testing.assert_close(action, loc + scale * batch.get(("vehicle", "noise")))
    marginal = torch.distributions.Normal(loc, scale).log_prob(action).sum((-2, -1))
    torch.testing.assert_close(batch.get(("vehicle", "action_log_prob")), marginal)
    torch.testing.assert_close(actor.get_dist(batch).log_prob(action), marginal)  # what the PPO loss recomputes


def test_deterministic_mode_ignores_the_noise(held_rollout):
    _, actor, batch = held_rollout
    td = batch[0].exclude(("vehicle", "action"), ("vehicle", "action_log_prob"))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td)
    torch.testing.assert_close(det.get(("vehicle", "action")), det.get(("vehicle", "loc")))


def test_exploration_config_is_validated():
    assert uses_held_noise("held") and not uses_held_noise("iid")
    with pytest.raises(ValueError, match="ppo.exploration"):
        PPOConfig(exploration="pink")
    with pytest.raises(ValueError, match="ppo.noise_hold"):
        PPOConfig(noise_hold=0)
    with pytest.raises(ValueError, match="noise_hold"):
        HeldNoise(0, seed=0)
