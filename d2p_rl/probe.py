"""``d2p-rl probe``: does a trained planner react to the road users the RSU shows before the ego sees them?

The seed paper's case for the RSU is the occluded hazard: a pedestrian behind a parked car that the roadside view
shows first. A planner can score well on the occlusion benchmark without reading it (caution learned at every parked
car does as well, results, sessions 24-33), so DS alone cannot say whether the RSU's view is used. This probe asks the
planner directly. The planner drives the benchmark's routes as ``evaluate --checkpoint`` drives them; at every step
and for every connected vehicle it plans a second time from the same observation with the road users of one kind
(``kind``: the raster layer of ``envs.expert.ROAD_USER_KINDS``) erased, and records how far the plan moves:

- ``rsu_only``: steps where the received RSU frames show such a road user and the vehicle's own newest frame shows
  none; the users are erased from the RSU rasters (what only the RSU could have told the planner);
- ``ego_sees``: steps where the vehicle's own newest frame shows one; erased from both rasters.

Erasing sets the kind's layer to 0 and the velocity layers (``vx``, ``vy``) to 0 on the same pixels, so the erased
observation is what the rasterizer would draw without them (the occlusion they cast aside). Per case it reports the
mean, median and largest plan change (mean L2 over the waypoints [m]), the share of steps where it exceeds
``threshold``, and ``reach``: how much farther the last waypoint lies with the road users shown than erased [m]
(negative: the planner brakes for them). A planner without the RSU stream (``single``) scores exactly 0 on
``rsu_only`` (tests/test_probe.py checks it).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from d2p_rl import spaces as S
from d2p_rl.config import ConfigError, check_choice, check_out_dir, check_range, to_yaml
from d2p_rl.envs.config import ChannelConfig, EnvConfig
from d2p_rl.envs.expert import ROAD_USER_KINDS
from d2p_rl.envs.scenarios import SCENARIOS
from d2p_rl.imitation.ensemble import EnsembleConfig

CASES = ("rsu_only", "ego_sees")


@dataclass
class ProbeConfig:
    """``d2p-rl probe --checkpoint CKPT``: which routes to drive and which road users to erase."""

    benchmark: str = "occlusion"  # a name in configs/eval/ or a YAML path: its routes, env and channel settings
    scenarios: list[str] = field(default_factory=lambda: ["ghost_pedestrian", "vru_emerging"])
    routes: int = 6  # the first this many routes of each scenario in the benchmark
    kind: str = "vrus"  # road users erased: a name in envs.expert.ROAD_USER_KINDS (its raster layer)
    threshold: float = 0.1  # [m] a plan change above this counts as a response
    env: EnvConfig = field(default_factory=EnvConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)  # how the planner drives (as evaluate)

    def __post_init__(self) -> None:
        if not self.scenarios:
            raise ConfigError("scenarios is empty; choose from: " + ", ".join(SCENARIOS))
        for s in self.scenarios:
            check_choice("scenarios", s, list(SCENARIOS))
        check_range("routes", self.routes, 1)
        check_choice("kind", self.kind, list(ROAD_USER_KINDS))
        check_range("threshold", self.threshold, 0.0)


def erase_layer(raster: np.ndarray, channels: tuple[str, ...], kind: str) -> np.ndarray:
    """``raster`` (T, C, H, W) with the ``kind`` layer and the velocity layers on its pixels set to 0 (a copy)."""
    out = raster.copy()
    shown = out[:, channels.index(kind)] > 0  # (T, H, W)
    for name in (kind, "vx", "vy"):
        out[:, channels.index(name)][shown] = 0
    return out


def _stats(changes: list[float], reach: list[float], threshold: float) -> dict[str, float | int]:
    if not changes:
        return {"steps": 0}
    d, r = np.asarray(changes), np.asarray(reach)
    return {"steps": len(d), "change_mean": float(d.mean()), "change_median": float(np.median(d)),
            "change_max": float(d.max()), "responds": float((d > threshold).mean()), "reach_mean": float(r.mean()),
            "reach_min": float(r.min())}


def probe(cfg: ProbeConfig, out: Path | None = None, checkpoint: str | None = None) -> dict:
    """Drive ``cfg``'s routes with ``checkpoint`` and measure its plans' response to erasing ``cfg.kind``; writes
    ``summary.json`` (per case, overall and per scenario) and ``config.yaml`` to ``out`` and prints a table."""
    from d2p_rl.envs import parallel_env
    from d2p_rl.evaluate import load_benchmark, resolve_env
    from d2p_rl.imitation.policy import CheckpointPolicyFactory, batch_observations, drawn_for

    if not checkpoint:
        raise ConfigError("probe needs --checkpoint: the planner checkpoint (.pt) to probe")
    check_out_dir(out)
    factory = CheckpointPolicyFactory(checkpoint, cfg.ensemble)
    cfg = replace(cfg, env=drawn_for(cfg.env, factory.observation, f"probe: {checkpoint}"))  # as evaluate does
    bench = load_benchmark(cfg.benchmark)
    env_kw, channel = resolve_env(cfg, bench)
    routes = []
    for s in cfg.scenarios:
        mine = [r for r in bench.routes if r.scenario == s][:cfg.routes]
        if not mine:
            raise ConfigError(f"scenarios: benchmark {cfg.benchmark!r} has no {s} route; it has "
                              + ", ".join(sorted({r.scenario for r in bench.routes})))
        routes += mine
    policy = factory()
    planner = policy.planner
    ego_layer, rsu_layer = S.EGO_CHANNELS.index(cfg.kind), S.RSU_CHANNELS.index(cfg.kind)

    @torch.no_grad()
    def plan(o: dict) -> np.ndarray:
        return planner(batch_observations({"v": o}, ["v"])).waypoints[0].float().cpu().numpy()  # (T_f, 2)

    rows: dict[tuple[str, str], tuple[list[float], list[float]]] = {}
    t0 = time.perf_counter()
    for route in tqdm(routes, desc="probe", unit="route"):
        env = parallel_env(channel=channel, **{**env_kw, "scenario": route.scenario})
        obs, _ = env.reset(seed=route.seed)
        policy.reset(env)
        while env.agents:
            for a in [a for a in env.agents if a in env.vehicles and a in obs]:
                o = obs[a]
                ego_sees = bool((o["bev"][-1, ego_layer] > 0).any())
                rsu_shows = bool(o["rsu_valid"][0] > 0 and (o["rsu_bev"][:, rsu_layer] > 0).any())
                if not (ego_sees or rsu_shows):
                    continue
                erased = {**o, "rsu_bev": erase_layer(o["rsu_bev"], S.RSU_CHANNELS, cfg.kind)}
                if ego_sees:
                    erased["bev"] = erase_layer(o["bev"], S.EGO_CHANNELS, cfg.kind)
                shown, gone = plan(o), plan(erased)
                changes, reach = rows.setdefault((route.scenario, "ego_sees" if ego_sees else "rsu_only"), ([], []))
                changes.append(float(np.linalg.norm(shown - gone, axis=1).mean()))
                reach.append(float(np.linalg.norm(shown[-1]) - np.linalg.norm(gone[-1])))
            obs, *_ = env.step(policy.act(env, obs))
    summary: dict = {"checkpoint": str(checkpoint), "kind": cfg.kind, "benchmark": cfg.benchmark,
                     "routes": len(routes), "seconds": time.perf_counter() - t0, "threshold": cfg.threshold}
    for case in CASES:
        pooled = [rows.get((s, case), ([], [])) for s in cfg.scenarios]
        summary[case] = {"all": _stats(sum((c for c, _ in pooled), []), sum((r for _, r in pooled), []),
                                       cfg.threshold),
                         **{s: _stats(*rows.get((s, case), ([], [])), cfg.threshold) for s in cfg.scenarios}}
    print_table(summary)
    out = Path(out) if out is not None else Path("runs/probe") / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(to_yaml(cfg))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {out / 'summary.json'}")
    return summary


def print_table(summary: dict) -> None:
    print(f"{'case':10s} {'scenario':18s} {'steps':>6s} {'mean m':>7s} {'median':>7s} {'max':>7s} "
          f"{'> ' + format(summary['threshold'], 'g') + ' m':>8s} {'reach m':>8s}")
    for case in CASES:
        for name, st in summary[case].items():
            if not st["steps"]:
                print(f"{case:10s} {name:18s} {0:6d}")
                continue
            print(f"{case:10s} {name:18s} {st['steps']:6d} {st['change_mean']:7.3f} {st['change_median']:7.3f} "
                  f"{st['change_max']:7.3f} {100 * st['responds']:7.1f}% {st['reach_mean']:+8.3f}")
