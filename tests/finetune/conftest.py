"""Fixtures of the fine-tuning tests: a tiny planner checkpoint, its env, and a rollout in which one vehicle's
route ends early (it veers off its route) while the other drives on."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from d2p_rl.checkpoint import save_checkpoint
from d2p_rl.config import to_dict
from d2p_rl.finetune.env import EnvFactory
from d2p_rl.finetune.features import PlannerSplit, freeze_for_finetuning
from d2p_rl.finetune.modules import build_actor, build_critic, build_policy
from d2p_rl.model import build_planner, load_planner_config


def tiny_planner(seed: int = 0):
    cfg = load_planner_config("tiny", overrides=[f"seed={seed}"])
    return build_planner(cfg).eval(), cfg


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A planner checkpoint shaped like an imitation one (``model`` + ``model_config``)."""
    planner, cfg = tiny_planner()
    path = tmp_path_factory.mktemp("imitation") / "best.pt"
    save_checkpoint(path, {"model": planner.state_dict(), "model_config": to_dict(cfg)})
    return path


@pytest.fixture(scope="session")
def tiny_bench(tmp_path_factory):
    """A one-route held-out benchmark of 2 s (seed 10000, outside the training range)."""
    path = tmp_path_factory.mktemp("bench") / "bench.yaml"
    path.write_text("routes:\n- {scenario: occluded_crossing, seed: 10000}\nenv: {n_vehicles: 1, duration: 2.0}\n")
    return path


class VeerFirst(TensorDictModuleBase):
    """The policy, except that vehicle_0 steers hard left: it leaves its route within a few steps."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, td):
        td = self.policy(td)
        action = td.get(("vehicle", "action")).clone()
        i = torch.arange(1, 11, dtype=torch.float32)
        action[0] = torch.stack([1.5 * i, 2.0 * i], -1)
        td.set(("vehicle", "action"), action)
        return td


@pytest.fixture(scope="module")
def setup():
    """(env, split, actor, critic) on a fresh tiny planner, decoder + routers trainable."""
    planner, cfg = tiny_planner()
    factory = EnvFactory({"n_vehicles": 2, "duration": 3.0, "scenario": "occluded_crossing"}, {}, to_dict(cfg),
                         planner.state_dict(), (0, 100), seed=0)
    env = factory()
    freeze_for_finetuning(planner)
    split = PlannerSplit(planner)
    torch.manual_seed(0)
    return env, split, build_actor(split, 0.1), build_critic(split)


@pytest.fixture(scope="module")
def departure_rollout(setup):
    """20 steps: vehicle_0 departs after 4 steps (route deviation), vehicle_1 keeps driving to the 3 s time
    limit (truncated), then a new episode starts."""
    env, split, actor, critic = setup
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        batch = env.rollout(20, policy=VeerFirst(build_policy(actor)), break_when_any_done=False)
    mask = batch.get(("vehicle", "mask"))
    assert (~mask[:, 0]).sum() >= 5, "vehicle_0 should have left early"
    assert mask[~mask[:, 0], 1].sum() >= 5, "vehicle_1 should drive on while vehicle_0 is gone"
    assert batch["next", "vehicle", "truncated"].any(), "a route should reach the time limit"
    return batch
