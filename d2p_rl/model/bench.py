"""``bench planner``: per-stage planner latency in the paper's format, and training throughput.

The paper's Table "Single-GPU latency (trimmed mean, ms)" splits a forward pass into Perception,
MotionNet, Tokenizer and AR Decoder, with "Planning total" = everything but perception. Stages are timed
by forward hooks on the modules of each kind (``BEVEncoder`` = our "perception", ``MotionNetwork``,
``FlexibleTokenizer``, the planning head); ``other`` is the rest of the forward (uint8 -> float,
occupancy pooling, purification, pose warp, condition embedding), so
planning_total = motion + tokenizer + decoder + other = total - encoder. On CUDA every timer is
synchronised.

Measured per model config: batch-1 latency, latency at batch = ``n_vehicles`` with the RSU stream
encoded once (``Planner.encode_road`` on one message, then ``forward(obs, road=...)``) and, for
comparison, with every vehicle encoding it, and training samples/s (forward + L1 loss + backward + AdamW
step at ``train_batch``; ``train_batch`` / median step time, robust to a busy shared machine).
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from d2p_rl import spaces
from d2p_rl.model.config import load_planner_config
from d2p_rl.model.decoder import ARDecoder, MLPHead
from d2p_rl.model.encoder import BEVEncoder
from d2p_rl.model.motion import MotionNetwork
from d2p_rl.model.planner import Planner, build_planner
from d2p_rl.model.tokenizer import FlexibleTokenizer

STAGES = ("encoder", "motion", "tokenizer", "decoder", "other", "planning_total", "total")
_STAGE_OF: tuple[tuple[type[nn.Module], str], ...] = (
    (BEVEncoder, "encoder"),
    (MotionNetwork, "motion"),
    (FlexibleTokenizer, "tokenizer"),
    (ARDecoder, "decoder"),
    (MLPHead, "decoder"),
)


@dataclass
class BenchPlannerConfig:
    """``configs/bench/planner/<name>.yaml``.

    models: model config names (``configs/model/<name>.yaml``; ``a+b`` merges b onto a).
    batch_sizes: forward batch sizes timed per stage (batch 1 is always timed, as ``batch1_ms``).
    n_vehicles: batch of the shared-RSU measurement (one RSU message, encoded once, n vehicles).
    warmup / iters: untimed / timed forward passes per measurement; trim: fraction of the fastest and of
    the slowest iterations dropped from each stage's mean (the paper's trimmed mean).
    train_batch / train_warmup / train_iters: the training-throughput measurement.
    device: ``auto`` (CUDA when present, else CPU), ``cpu`` or ``cuda[:i]``; threads: CPU threads
    (None: PyTorch's default).
    """

    models: list[str] = field(default_factory=lambda: ["default", "paper"])
    batch_sizes: list[int] = field(default_factory=lambda: [1])
    n_vehicles: int = 3
    warmup: int = 10
    iters: int = 50
    trim: float = 0.1
    train_batch: int = 64
    train_warmup: int = 2
    train_iters: int = 5
    device: str = "auto"
    threads: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.models:
            raise ValueError("BenchPlannerConfig.models is empty; name at least one model config")
        for name in ("n_vehicles", "iters", "train_batch", "train_iters"):
            if getattr(self, name) < 1:
                raise ValueError(f"BenchPlannerConfig.{name} = {getattr(self, name)}; must be >= 1")
        if any(b < 1 for b in self.batch_sizes):
            raise ValueError(f"BenchPlannerConfig.batch_sizes = {self.batch_sizes}; every entry must be >= 1")
        if not 0.0 <= self.trim < 0.5:
            raise ValueError(f"BenchPlannerConfig.trim = {self.trim}; must be in [0, 0.5)")


def random_observation(
    batch: int,
    device: torch.device | str = "cpu",
    generator: torch.Generator | None = None,
    rsu_valid: float = 1.0,
) -> dict[str, torch.Tensor]:
    """A batch of vehicle observations with the env's keys, dtypes and shapes (``d2p_rl.spaces``)."""
    T = spaces.T_HIST
    g = generator
    obs = {
        "bev": torch.randint(
            0, 256, (batch, T, len(spaces.EGO_CHANNELS), *spaces.EGO_GRID.shape), generator=g
        ),
        "rsu_bev": torch.randint(
            0, 256, (batch, T, len(spaces.RSU_CHANNELS), *spaces.RSU_GRID.shape), generator=g
        ),
        "rsu_pose": torch.randn(batch, 3, generator=g) * torch.tensor([10.0, 10.0, math.pi]),
        "rsu_valid": torch.full((batch, 1), float(rsu_valid)),
        "rsu_age": torch.rand(batch, 1, generator=g) * 0.6,
        "target": torch.randn(batch, 2, generator=g) * 10.0,
        "command": torch.eye(3)[torch.randint(0, 3, (batch,), generator=g)],
        "speed": torch.rand(batch, 1, generator=g) * 10.0,
    }
    # the past poses behind the vehicle at its speed, with some drift; the current one is (0, 0, 0)
    back = torch.arange(T - 1, -1, -1, dtype=torch.float32) * spaces.POLICY_DT  # (T,) [s] before now
    drift = torch.randn(batch, T, 3, generator=g) * torch.tensor([0.2, 0.2, 0.05]) * back[:, None]  # (B, T, 3)
    drift[..., 0] -= obs["speed"] * back  # (B, T): driven straight back at its speed
    obs["past_poses"] = drift  # (B, T, 3)
    obs["bev"] = obs["bev"].to(torch.uint8)
    obs["rsu_bev"] = obs["rsu_bev"].to(torch.uint8)
    return {k: v.to(device) for k, v in obs.items()}


def trimmed_mean(values: list[float], trim: float) -> float:
    """Mean after dropping floor(trim * n) of the smallest and of the largest values."""
    v = sorted(values)
    cut = int(len(v) * trim)
    v = v[cut : len(v) - cut] if len(v) > 2 * cut else v
    return sum(v) / len(v)


class StageTimer:
    """Accumulates wall time per stage of one forward pass through hooks on the stage modules."""

    def __init__(self, model: nn.Module, device: torch.device) -> None:
        self.device = device
        self.times: dict[str, float] = defaultdict(float)
        self._start: dict[int, float] = {}
        self._handles = []
        for m in model.modules():
            for cls, stage in _STAGE_OF:
                if isinstance(m, cls):
                    self._handles.append(m.register_forward_pre_hook(self._pre))
                    self._handles.append(m.register_forward_hook(self._post(stage)))

    def sync(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _pre(self, module: nn.Module, args: tuple) -> None:
        self._start[id(module)] = self.sync()

    def _post(self, stage: str) -> Callable:
        def hook(module: nn.Module, args: tuple, out: object) -> None:
            self.times[stage] += self.sync() - self._start.pop(id(module))

        return hook

    @contextmanager
    def measure(self) -> Iterator[dict[str, float]]:
        """Times one pass: yields a dict filled with seconds per stage (and ``total``) on exit."""
        self.times = defaultdict(float)
        result: dict[str, float] = {}
        t0 = self.sync()
        yield result
        total = self.sync() - t0
        result.update({s: self.times.get(s, 0.0) for s in ("encoder", "motion", "tokenizer", "decoder")})
        result["total"] = total
        result["other"] = total - sum(result[s] for s in ("encoder", "motion", "tokenizer", "decoder"))
        result["planning_total"] = total - result["encoder"]

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def _summarise(samples: list[dict[str, float]], trim: float) -> dict[str, float]:
    return {s: 1e3 * trimmed_mean([x[s] for x in samples], trim) for s in STAGES}


@torch.no_grad()
def _latency(
    planner: Planner, timer: StageTimer, run: Callable[[], object], cfg: BenchPlannerConfig
) -> dict[str, float]:
    for _ in range(cfg.warmup):
        run()
    samples = []
    for _ in range(cfg.iters):
        with timer.measure() as r:
            run()
        samples.append(r)
    return _summarise(samples, cfg.trim)


def _train_throughput(
    planner: Planner, cfg: BenchPlannerConfig, device: torch.device, g: torch.Generator
) -> float:
    obs = random_observation(cfg.train_batch, device, g)
    target = torch.randn(cfg.train_batch, planner.cfg.t_future, 2, generator=g).to(device) * 5.0
    opt = torch.optim.AdamW(planner.parameters(), lr=1e-4)
    planner.train()

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        loss = F.l1_loss(planner(obs).waypoints, target)
        loss.backward()
        opt.step()

    for _ in range(cfg.train_warmup):
        step()
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times = []
    for _ in range(cfg.train_iters):
        sync()
        t0 = time.perf_counter()
        step()
        sync()
        times.append(time.perf_counter() - t0)
    return cfg.train_batch / statistics.median(times)


def bench_model(name: str, cfg: BenchPlannerConfig, device: torch.device) -> dict:
    """All measurements of one model config (see the module docstring)."""
    g = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    planner = build_planner(load_planner_config(name)).to(device).eval()
    timer = StageTimer(planner, device)
    result: dict = {"params": sum(p.numel() for p in planner.parameters())}
    latency = {}
    for b in sorted({1, *cfg.batch_sizes}):
        obs = random_observation(b, device, g)
        latency[str(b)] = _latency(planner, timer, lambda obs=obs: planner(obs), cfg)
    result["latency_ms"] = latency
    result["batch1_ms"] = latency["1"]

    n = cfg.n_vehicles
    obs = random_observation(n, device, g)
    message = obs["rsu_bev"][:1]  # one RSU message received by all n vehicles
    shared_obs = {k: v for k, v in obs.items() if k != "rsu_bev"}
    shared_obs["rsu_bev"] = message.expand(n, *message.shape[1:])  # (n, T, C, H, W), one message

    def shared() -> None:
        planner(shared_obs, road=planner.encode_road(message))

    result["shared_road_ms"] = _latency(planner, timer, shared, cfg)
    result["shared_road_ms"]["n_vehicles"] = n
    result["per_vehicle_road_ms"] = _latency(planner, timer, lambda: planner(shared_obs), cfg)
    timer.remove()
    result["train_samples_per_s"] = _train_throughput(planner, cfg, device, g)
    result["train_batch"] = cfg.train_batch
    return result


def format_table(results: dict[str, dict]) -> str:
    """The paper's latency table per model config: stage, ms, % of total at batch 1 and batch n."""
    lines = []
    for name, r in results.items():
        b1, sh, pv = r["batch1_ms"], r["shared_road_ms"], r["per_vehicle_road_ms"]
        n = sh["n_vehicles"]
        lines.append(
            f"== {name}: {r['params'] / 1e6:.2f} M params, {r['train_samples_per_s']:.0f} training samples/s "
            f"(batch {r['train_batch']}) =="
        )
        lines.append(
            f"{'stage':<16}{'batch 1 ms':>11}{'%':>7}{f'{n} veh, RSU once':>18}{'%':>7}"
            f"{f'{n} veh, RSU each':>18}"
        )
        labels = {
            "encoder": "Perception",
            "motion": "MotionNet",
            "tokenizer": "Tokenizer",
            "decoder": "AR Decoder",
        }
        labels.update({"other": "Other", "planning_total": "Planning total", "total": "Total"})
        for s in STAGES:
            lines.append(
                f"{labels[s]:<16}{b1[s]:>11.2f}{100 * b1[s] / b1['total']:>7.1f}"
                f"{sh[s]:>18.2f}{100 * sh[s] / sh['total']:>7.1f}{pv[s]:>18.2f}"
            )
        for b, lat in r["latency_ms"].items():
            if b != "1":
                lines.append(
                    f"batch {b}: total {lat['total']:.2f} ms, planning total {lat['planning_total']:.2f} ms"
                )
    return "\n".join(lines)


def bench_planner(cfg: BenchPlannerConfig, out: Path | None = None) -> dict:
    """Run the benchmark for every model config, print the table, write JSON to ``out`` if given.

    Returns {"device": str, "threads": int, "config": {...}, "models": {name: {params, batch1_ms
    {encoder, motion, tokenizer, decoder, other, planning_total, total}, latency_ms, shared_road_ms,
    per_vehicle_road_ms, train_samples_per_s, train_batch}}}; times in ms (trimmed means).
    """
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    device = (
        torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if cfg.device == "auto"
        else torch.device(cfg.device)
    )
    name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"cpu ({torch.get_num_threads()} threads)"
    )
    models = {m: bench_model(m, cfg, device) for m in cfg.models}
    result = {"device": name, "threads": torch.get_num_threads(), "config": asdict(cfg), "models": models}
    print(f"bench planner on {name}, fp32, trimmed mean over {cfg.iters} iterations (trim {cfg.trim})")
    print(format_table(models))
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2))
    return result
