"""PPO on a rollout where vehicle_0's route ends early: departed steps contribute nothing, GAE keys are per group."""

import copy

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives.value import GAE

from d2p_rl.config import merge_config
from d2p_rl.finetune.algorithms import ALGORITHMS, PPO, AlgoContext, build_algorithm, register_algorithm
from d2p_rl.finetune.config import FinetuneConfig, PPOConfig


def _ppo(setup, **kw) -> PPO:
    env, split, actor, critic = setup
    cfg = merge_config(PPOConfig, {"anchor": "none", "entropy_coeff": 0.01, "normalize_advantage": False, **kw})
    ctx = AlgoContext(actor=actor, critic=critic, split=split, reference=None,
                      policy_params=[p for p in split.planner.parameters() if p.requires_grad], init_std=0.1)
    return PPO(cfg, ctx)


def test_loss_ignores_departed_vehicle_steps_and_equals_manual_masked_mean(setup, departure_rollout):
    env, split, actor, critic = setup
    algo = _ppo(setup)
    data = algo.prepare(departure_rollout.clone())
    mask = data["vehicle", "mask"]  # (N, 2): vehicle_0 gone after its 4th step
    assert (~mask).any() and mask.any()

    with torch.no_grad():  # let the policy differ from the behaviour policy, so that ratios are not 1
        for p in algo.ctx.policy_params:
            p.add_(torch.randn_like(p) * 0.01)
    out = algo.loss(data)

    # manual: clipped surrogate, value and entropy terms averaged over live (vehicle, step) pairs only
    eps = algo.cfg.clip_epsilon
    dist = actor.get_dist(data)
    log_prob = dist.log_prob(data["vehicle", "action"])
    ratio = (log_prob - data["vehicle", "action_log_prob"]).exp()
    adv = data["vehicle", "advantage"].squeeze(-1)
    surrogate = -torch.min(ratio * adv, ratio.clamp(1 - eps, 1 + eps) * adv)
    value = critic(data.clone())["vehicle", "state_value"].squeeze(-1)
    value_loss = algo.cfg.critic_coeff * (value - data["vehicle", "value_target"].squeeze(-1)) ** 2
    entropy_loss = -algo.cfg.entropy_coeff * dist.entropy()
    torch.testing.assert_close(out["loss_objective"], surrogate[mask].mean())
    torch.testing.assert_close(out["loss_critic"], value_loss[mask].mean())
    torch.testing.assert_close(out["loss_entropy"], entropy_loss[mask].mean())
    assert not torch.isclose(surrogate.mean(), surrogate[mask].mean())  # the mask does change the result

    # garbage in the departed steps (huge advantages, targets, actions, log-probs) changes nothing
    poisoned = data.clone()
    gone = ~mask
    for key, value_ in ((("vehicle", "advantage"), 1e6), (("vehicle", "value_target"), -1e6),
                        (("vehicle", "action_log_prob"), 1e3), (("vehicle", "action"), 40.0)):
        t = poisoned.get(key).clone()
        t[gone] = value_
        poisoned.set(key, t)
    grads = []
    for td in (data, poisoned):
        algo.optimizer.zero_grad(set_to_none=True)
        res = algo.loss(td)
        (res["loss_objective"] + res["loss_critic"] + res["loss_entropy"]).backward()
        grads.append([p.grad.clone() for p in algo.trainable_parameters() if p.grad is not None])
        for k in ("loss_objective", "loss_critic", "loss_entropy"):
            torch.testing.assert_close(res[k], out[k].detach())
    for a, b in zip(*grads):
        assert torch.isfinite(b).all()
        torch.testing.assert_close(a, b)


class _RSUValue(nn.Module):
    """An arbitrary RSU value function (3 x comm_rate + 1) for a second, RSU-group GAE."""

    def forward(self, comm_rate: torch.Tensor) -> torch.Tensor:
        return 3.0 * comm_rate[..., None] + 1.0


@pytest.mark.parametrize("bootstrap_truncated", [False, True])
def test_gae_writes_vehicle_keys_and_an_rsu_gae_does_not_overwrite_them(setup, departure_rollout,
                                                                       bootstrap_truncated):
    env, split, actor, critic = setup
    algo = _ppo(setup, gamma=0.9, lmbda=0.8, bootstrap_truncated=bootstrap_truncated)
    batch = departure_rollout.clone()
    with torch.no_grad():
        algo.loss.value_estimator(batch)
    for key in ("advantage", "value_target", "state_value"):
        assert ("vehicle", key) in batch.keys(True)
        assert key not in batch.keys()  # noqa: SIM118 (TensorDict has no `in`); nothing at the root
    adv = batch["vehicle", "advantage"].clone()

    # manual GAE per vehicle (time is dim 0): bootstrap unless terminated (by default the time limit ends
    # a route's return too), cut the recursion when done
    v = batch["vehicle", "state_value"].squeeze(-1)
    with torch.no_grad():
        v_next = critic(batch["next"].clone())["vehicle", "state_value"].squeeze(-1)
    r = batch["next", "vehicle", "reward"].squeeze(-1)
    done = batch["next", "vehicle", "done"].squeeze(-1).float()
    term = batch["next", "vehicle", "terminated" if bootstrap_truncated else "done"].squeeze(-1).float()
    assert (batch["next", "vehicle", "truncated"] & ~batch["next", "vehicle", "terminated"]).any()
    manual = torch.zeros_like(v)
    running = torch.zeros(v.shape[1])
    for t in reversed(range(v.shape[0])):
        delta = r[t] + 0.9 * v_next[t] * (1 - term[t]) - v[t]
        running = delta + 0.9 * 0.8 * (1 - done[t]) * running
        manual[t] = running
    torch.testing.assert_close(adv.squeeze(-1), manual, atol=1e-5, rtol=1e-5)

    # the RSU group's own estimator (its keys under "rsu") leaves the vehicle advantages alone
    rsu_value = TensorDictModule(_RSUValue(), in_keys=[("rsu", "info", "comm_rate")], out_keys=[("rsu", "v")])
    rsu_gae = GAE(gamma=0.99, lmbda=0.95, value_network=rsu_value)
    rsu_gae.set_keys(advantage=("rsu", "advantage"), value_target=("rsu", "value_target"), value=("rsu", "v"),
                     reward=("rsu", "reward"), done=("rsu", "done"), terminated=("rsu", "terminated"))
    with torch.no_grad():
        rsu_gae(batch)
    assert ("rsu", "advantage") in batch.keys(True)
    assert torch.equal(batch["vehicle", "advantage"], adv)
    assert not torch.equal(batch["rsu", "advantage"].squeeze(-1).expand_as(adv.squeeze(-1)), adv.squeeze(-1))


def test_final_observation_of_a_route_has_features_for_the_critic(departure_rollout):
    """GAE bootstraps from V(next) when a route is truncated: the next features must be real there."""
    b = departure_rollout
    end = b["vehicle", "mask"] & b["next", "vehicle", "done"].squeeze(-1)
    assert end.any()
    ctx = b["next", "vehicle", "features", "context"]
    assert (ctx[end].abs().sum((-1, -2)) > 0).all()
    gone = ~b["vehicle", "mask"]  # steps after departure: no observation, zero features (no planner call)
    assert ctx[gone].abs().sum() == 0


def test_update_reports_masked_diagnostics(setup, departure_rollout):
    algo = _ppo(setup, epochs=2, minibatch_size=10, critic_warmup=0, target_kl=0.0)
    metrics = algo.update(departure_rollout.clone(), iteration=0)
    for key in ("losses/policy", "losses/value", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
                "losses/explained_variance", "losses/grad_norm", "policy/log_std"):
        assert key in metrics, key
    assert metrics["losses/minibatches"] == 4
    assert metrics["losses/approx_kl"] >= 0 and 0 <= metrics["losses/clipfrac"] <= 1
    assert metrics["losses/early_stop"] == 0
    # a tight target KL stops the update as soon as the policy has moved (after at most one step)
    strict = _ppo(setup, epochs=2, minibatch_size=10, critic_warmup=0, target_kl=1e-9).update(
        departure_rollout.clone(), iteration=0)
    assert strict["losses/minibatches"] <= 2 and strict["losses/early_stop"] == 1


def test_registry_builds_by_name_and_rejects_unknown_or_duplicate_names(setup):
    assert "ppo" in ALGORITHMS
    env, split, actor, critic = setup
    ctx = AlgoContext(actor=copy.deepcopy(actor), critic=copy.deepcopy(critic), split=split, reference=None,
                      policy_params=[], init_std=0.1)
    cfg = FinetuneConfig(checkpoint="x")
    assert isinstance(build_algorithm("ppo", cfg, ctx), PPO)
    with pytest.raises(ValueError, match="unknown algo 'a2c'; available: ppo"):
        build_algorithm("a2c", cfg, ctx)
    with pytest.raises(ValueError, match="already registered"):
        register_algorithm("ppo")(PPO)
    with pytest.raises(ValueError, match="algo='a2c'"):
        FinetuneConfig(algo="a2c")


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="frames_per_batch=101 must be divisible by workers=2"):
        FinetuneConfig(frames_per_batch=101, workers=2)
    with pytest.raises(ValueError, match="ppo.anchor"):
        PPOConfig(anchor="l2")
    with pytest.raises(ValueError, match="train_seed_end"):
        FinetuneConfig(train_seed_start=5, train_seed_end=5)


def test_default_discount_makes_the_objective_the_driving_score(setup, departure_rollout):
    """The reward (DS_t - DS_{t-1}) / 100 sums to a route's DS / 100 only undiscounted: with the default gamma
    (and lambda = 1, i.e. Monte Carlo) the value target of a route's first step is exactly its final DS / 100.
    With gamma < 1 the target would also pay for arriving early, which the DS does not."""
    algo = _ppo(setup, lmbda=1.0)
    assert PPOConfig().gamma == 1.0
    batch = departure_rollout.clone()
    with torch.no_grad():
        algo.loss.value_estimator(batch)
    mask = batch["vehicle", "mask"]
    end = mask & batch["next", "vehicle", "done"].squeeze(-1)
    t_end = int(end[:, 0].nonzero()[0])  # vehicle_0's route: steps 0 .. t_end, ended by a deviation
    ds = float(batch["next", "vehicle", "info", "ds"][t_end, 0])
    assert ds > 0  # progress was rewarded over several steps, so a discount would change the sum
    rewards = batch["next", "vehicle", "reward"][: t_end + 1, 0].sum()
    torch.testing.assert_close(rewards, torch.tensor(ds / 100.0), atol=1e-5, rtol=0)
    torch.testing.assert_close(batch["vehicle", "value_target"][0, 0].squeeze(), torch.tensor(ds / 100.0),
                               atol=1e-5, rtol=0)
