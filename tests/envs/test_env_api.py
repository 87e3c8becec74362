"""PettingZoo and torchrl API contracts of the V2X env."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from d2p_rl import spaces as S
from d2p_rl.envs import POLICIES, SCENARIOS, parallel_env


@pytest.mark.parametrize("n", [1, 2, 4])
def test_parallel_api(n):
    env = parallel_env(n_vehicles=n, scenario="dense_traffic")
    parallel_api_test(env, num_cycles=40)
    assert env.possible_agents == [f"vehicle_{i}" for i in range(n)] + ["rsu_0"]


def test_spaces_match_contract():
    env = parallel_env(n_vehicles=2)
    obs, infos = env.reset(seed=3)
    o = obs["vehicle_0"]
    assert o["bev"].shape == (S.T_HIST, len(S.EGO_CHANNELS), *S.EGO_GRID.shape) and o["bev"].dtype == np.uint8
    assert o["rsu_bev"].shape == (S.T_HIST, len(S.RSU_CHANNELS), *S.RSU_GRID.shape)
    assert obs["rsu_0"]["bev"].shape == (S.T_HIST, len(S.RSU_CHANNELS), *S.RSU_GRID.shape)
    for a in env.agents:
        assert env.observation_space(a).contains(obs[a]), a
    assert env.action_space("vehicle_0").shape == (S.T_FUTURE, 2)
    assert env.action_space("rsu_0").shape == (S.RSU_MASK_GRID, S.RSU_MASK_GRID)
    # flat numeric infos with identical keys for every agent, at reset and at every step
    keys = set(infos["vehicle_0"])
    assert {"ds", "rc", "is", "collisions_vehicle", "collisions_vru", "collisions_static", "comm_rate",
            "comm_bytes"} <= keys
    for _ in range(3):
        obs, _, _, _, infos = env.step(POLICIES["route"]().act(env, obs))
        for a, info in infos.items():
            assert set(info) == keys, a
            assert all(isinstance(v, float) for v in info.values()), a


def test_scenarios_registry_and_target():
    assert list(SCENARIOS) == ["occluded_crossing", "unprotected_left", "vru_emerging", "right_turn_vru",
                               "dense_traffic", "ghost_pedestrian"]  # datasets store the index: append only
    for name in SCENARIOS:
        env = parallel_env(n_vehicles=1, scenario=name)
        obs, _ = env.reset(seed=0)
        target = obs["vehicle_0"]["target"]
        assert abs(np.linalg.norm(target) - env.config.target_distance) < 1.5, name
        assert target[0] > 5.0, name  # ahead of the vehicle
        assert obs["vehicle_0"]["command"].sum() == 1.0


def test_departed_agents_leave_and_rsu_ends_last():
    env = parallel_env(n_vehicles=3, scenario="dense_traffic")
    obs, _ = env.reset(seed=5)
    policy = POLICIES["route"]()
    departed_at = {}
    step = 0
    while env.agents:
        # actions for departed agents are sent too: the env must ignore them
        actions = {a: np.zeros((S.T_FUTURE, 2), np.float32) for a in env.possible_agents[:-1]}
        actions.update(policy.act(env, obs))
        obs, rew, term, trunc, infos = env.step(actions)
        step += 1
        for a in term:
            if term[a] or trunc[a]:
                departed_at[a] = step
                assert a not in env.agents
    assert "rsu_0" in departed_at
    assert departed_at["rsu_0"] == max(departed_at.values())
    assert len({departed_at[a] for a in env.vehicle_agents}) > 1  # vehicles finished at different times


def test_torchrl_wrapper_specs_and_masked_rollout():
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PettingZooWrapper(parallel_env(n_vehicles=2, scenario="dense_traffic", duration=6.0),
                            use_mask=True, done_on_any=False)
    assert set(env.group_map) == {"vehicle", "rsu"}
    check_env_specs(env, seed=0)
    td = env.rollout(40, break_when_any_done=False)
    mask = td["vehicle", "mask"]  # (T, n_vehicles)
    assert mask.shape[-1] == 2
    assert td["next", "vehicle", "info", "ds"].shape[-1] == 2
