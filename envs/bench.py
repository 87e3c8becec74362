"""``d2p-rl bench env``: steps/s of stock highway-env against ours, side by side, in one run.

Stock: ``intersection-multi-agent-v1`` with the same timing (policy 5 Hz, simulation 15 Hz), three
controlled vehicles with continuous actions, its default Kinematics observation and its own traffic.
Ours: :class:`~d2p_rl.envs.core.V2XParallelEnv` with the same number of vehicles plus the RSU and full
observations (rasters with occlusion, V2X link), driven by the ``route`` policy, with a per-step
breakdown (simulation without regulation, regulation, rasterisation, channel, scoring, the rest).
Both reset whenever their episode ends; resets count in the time. The mean number of road users is
reported for each, so that the traffic can be compared.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401  (registers the stock envs)
import numpy as np
from tqdm import tqdm

from d2p_rl.config import check_range
from d2p_rl.envs.config import ChannelConfig, EnvConfig
from d2p_rl.envs.core import V2XParallelEnv
from d2p_rl.envs.policies import POLICIES
from d2p_rl.envs.regulation import FastRegulatedRoad


@dataclass
class BenchEnvConfig:
    steps: int = 300  # policy steps measured per env
    warmup: int = 10  # policy steps run before timing
    seed: int = 0
    env: EnvConfig = field(default_factory=lambda: EnvConfig(n_vehicles=3, scenario="dense_traffic"))
    channel: ChannelConfig = field(default_factory=lambda: ChannelConfig(latency_ms=200, packet_loss=0.1,
                                                                         pose_noise=0.2))
    stock_initial_vehicles: int = 10  # stock intersection default
    stock_spawn_probability: float = 0.6  # stock intersection default (per policy step)

    def __post_init__(self) -> None:
        check_range("steps", self.steps, 1)
        check_range("warmup", self.warmup, 0)


def _stock_env(cfg: BenchEnvConfig) -> gym.Env:
    return gym.make("intersection-multi-agent-v1", config={
        "controlled_vehicles": cfg.env.n_vehicles,
        "action": {"type": "MultiAgentAction", "action_config": {"type": "ContinuousAction"}},
        "policy_frequency": 5,
        "simulation_frequency": cfg.env.simulation_frequency,
        "initial_vehicle_count": cfg.stock_initial_vehicles,
        "duration": cfg.env.duration,
        "spawn_probability": cfg.stock_spawn_probability,
    })


def bench_stock(cfg: BenchEnvConfig) -> dict:
    env = _stock_env(cfg)
    rng = np.random.default_rng(cfg.seed)
    env.reset(seed=cfg.seed)
    users, t0 = [], 0.0
    for i in tqdm(range(cfg.warmup + cfg.steps), desc="stock", unit="step", leave=False):
        if i == cfg.warmup:
            t0 = time.perf_counter()
        # keep speed and heading: the controlled cars drive on rather than crash at once and reset
        action = tuple(np.zeros(2) for _ in range(cfg.env.n_vehicles))
        _, _, terminated, truncated, _ = env.step(action)
        users.append(len(env.unwrapped.road.vehicles))
        if terminated or truncated:
            env.reset(seed=int(rng.integers(2**31 - 1)))
    elapsed = time.perf_counter() - t0
    return {"steps_per_s": cfg.steps / elapsed, "mean_road_users": float(np.mean(users))}


def bench_ours(cfg: BenchEnvConfig) -> dict:
    env = V2XParallelEnv(cfg.env, cfg.channel)
    policy = POLICIES["route"]()
    regulation = [0.0]
    original = FastRegulatedRoad.enforce_road_rules

    def timed(self):  # time the regulation inside the simulation stage
        t = time.perf_counter()
        original(self)
        regulation[0] += time.perf_counter() - t

    FastRegulatedRoad.enforce_road_rules = timed
    try:
        obs, _ = env.reset(seed=cfg.seed)
        users, t0 = [], 0.0
        for i in tqdm(range(cfg.warmup + cfg.steps), desc="ours", unit="step", leave=False):
            if i == cfg.warmup:
                t0 = time.perf_counter()
                env.timings.clear()
                regulation[0] = 0.0
            obs, _, _, _, _ = env.step(policy.act(env, obs))
            users.append(len(env.world.road.vehicles))
            if not env.agents:
                obs, _ = env.reset()
        elapsed = time.perf_counter() - t0
    finally:
        FastRegulatedRoad.enforce_road_rules = original
    t = dict(env.timings)
    breakdown = {
        "simulation": t.get("simulation", 0.0) - regulation[0],
        "regulation": regulation[0],
        "rasterisation": t.get("rasterisation", 0.0),
        "channel": t.get("channel", 0.0),
        "scoring": t.get("scoring", 0.0),
    }
    breakdown["other"] = max(0.0, elapsed - sum(breakdown.values()))
    ms = {k: 1000.0 * v / cfg.steps for k, v in breakdown.items()}
    return {"steps_per_s": cfg.steps / elapsed, "mean_road_users": float(np.mean(users)), "ms_per_step": ms}


def bench_env(cfg: BenchEnvConfig, out: Path | None = None) -> dict:
    """Measure both envs in this process; print a table; write JSON to ``out`` when given."""
    stock = bench_stock(cfg)
    ours = bench_ours(cfg)
    result = {
        "stock_steps_per_s": stock["steps_per_s"],
        "ours_steps_per_s": ours["steps_per_s"],
        "speedup": ours["steps_per_s"] / stock["steps_per_s"],
        "stock_mean_road_users": stock["mean_road_users"],
        "ours_mean_road_users": ours["mean_road_users"],
        "ours_ms_per_step": ours["ms_per_step"],
        "n_vehicles": cfg.env.n_vehicles,
        "steps": cfg.steps,
    }
    print(f"{'env':<34}{'steps/s':>10}{'road users':>12}")
    print(f"{'stock intersection-multi-agent-v1':<34}{stock['steps_per_s']:>10.1f}{stock['mean_road_users']:>12.1f}")
    label = f"ours ({cfg.env.n_vehicles} vehicles + RSU, full obs)"
    print(f"{label:<34}{ours['steps_per_s']:>10.1f}{ours['mean_road_users']:>12.1f}")
    print(f"speedup: {result['speedup']:.2f}x")
    total = sum(ours["ms_per_step"].values())
    print(f"\n{'our stage':<16}{'ms/step':>10}{'%':>8}")
    for k, v in ours["ms_per_step"].items():
        print(f"{k:<16}{v:>10.2f}{100 * v / total:>8.1f}")
    if out is not None:
        out = Path(out)
        path = out if out.suffix == ".json" else out / "bench_env.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2))
        print(f"\nwrote {path}")
    return result
