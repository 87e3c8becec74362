"""The same seed reproduces a whole episode; different seeds differ."""

import hashlib

import numpy as np

from d2p_rl.envs import POLICIES, parallel_env


def _episode(seed, scenario="any", n=3, latency=200):
    env = parallel_env(n_vehicles=n, scenario=scenario, channel={"latency_ms": latency, "packet_loss": 0.2,
                                                                 "pose_noise": 0.4})
    obs, infos = env.reset(seed=seed)
    policy = POLICIES["route"]()
    digest = hashlib.sha256()
    trace = []

    def add(obs, infos, rewards=None):
        for a in sorted(obs):
            for k in sorted(obs[a]):
                digest.update(np.ascontiguousarray(obs[a][k]).tobytes())
        trace.append((sorted(infos.items()), sorted((rewards or {}).items())))

    add(obs, infos)
    while env.agents:
        obs, rewards, _, _, infos = env.step(policy.act(env, obs))
        add(obs, infos, rewards)
    return digest.hexdigest(), trace


def test_same_seed_same_episode():
    a = _episode(11)
    b = _episode(11)
    assert a[0] == b[0]
    assert a[1] == b[1]


def test_different_seeds_differ():
    assert _episode(11)[0] != _episode(12)[0]


def test_reset_without_seed_continues_the_seeded_stream():
    env = parallel_env(n_vehicles=1)
    env.reset(seed=7)
    s1 = env.episode_seed
    env.reset()
    s2 = env.episode_seed
    env.reset(seed=7)
    assert env.episode_seed == s1
    env.reset()
    assert env.episode_seed == s2
