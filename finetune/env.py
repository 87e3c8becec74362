"""The torchrl training env: the V2X PettingZoo env, wrapped, seeded on a training range, with planner features.

``PettingZooWrapper(use_mask=True, done_on_any=False)`` groups the agents into ``vehicle`` and ``rsu``
(torchrl groups by the prefix before the last ``_``), writes ``("vehicle", "mask")`` (False once a
vehicle's route ended: it left ``env.agents`` and its actions are ignored) and resets only when every
agent is done. Transforms: :class:`~d2p_rl.finetune.features.PlannerFeatures` (frozen planner features,
raw rasters dropped), ``RewardSum`` (per-vehicle episode return) and, for ``ppo.exploration = held``,
:class:`HeldNoise` (the exploration noise the actor adds, redrawn every ``noise_hold`` steps).

Seeds: every training episode is ``reset(seed=s)`` with ``s`` drawn from ``[seed_start, seed_end)`` by a
generator keyed on (run seed, worker, resume round), the same way a benchmark route is ``reset(seed=route
.seed)``. The range must be disjoint from the evaluation benchmark's seeds (``configs/eval/default`` uses
seeds >= 10000); :func:`check_disjoint_seeds` enforces it at start-up.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, RewardSum, Transform, TransformedEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from d2p_rl import spaces as S
from d2p_rl.config import check_range, merge_config
from d2p_rl.finetune.features import GROUP, PlannerFeatures, PlannerSplit, freeze_for_finetuning
from d2p_rl.finetune.modules import NOISE_KEY
from d2p_rl.model import build_planner
from d2p_rl.model.config import PlannerConfig
from d2p_rl.runtime import worker_init


class SeededPettingZooWrapper(PettingZooWrapper):
    """``PettingZooWrapper`` that resets every episode with an explicit seed from a training seed range."""

    def __init__(self, env: Any = None, *, seed_range: tuple[int, int], stream: tuple[int, ...], **kwargs: Any):
        lo, hi = seed_range
        if hi <= lo:
            raise ValueError(f"empty training seed range [{lo}, {hi})")
        self._seed_range = (int(lo), int(hi))
        self._seed_rng = np.random.default_rng(list(stream))
        self.episode_seeds: list[int] = []
        super().__init__(env, **kwargs)

    def _reset_parallel(self, **kwargs: Any):
        if kwargs.get("seed") is None:
            kwargs["seed"] = int(self._seed_rng.integers(*self._seed_range))
        self.episode_seeds.append(int(kwargs["seed"]))
        return self._env.reset(**kwargs)


class HeldNoise(Transform):
    """Writes ``("vehicle", "noise")``: standard-normal (n_vehicles, T_f, 2) noise, redrawn at every reset and
    every ``hold`` steps, for :class:`~d2p_rl.finetune.modules.HeldNoiseNormal` (temporally correlated
    exploration; see :mod:`d2p_rl.finetune.modules`). Its generator is seeded per worker stream."""

    def __init__(self, hold: int, seed: int) -> None:
        super().__init__(in_keys=[], out_keys=[NOISE_KEY])
        check_range("noise_hold", hold, 1)
        self.hold = hold
        self.generator = torch.Generator().manual_seed(seed)
        self._noise = torch.zeros(0)  # drawn at every reset (torchrl resets before the first step)
        self._age = 0

    def _draw(self, n: int) -> torch.Tensor:
        self._noise = torch.randn(n, S.T_FUTURE, 2, generator=self.generator)  # (n_vehicles, T_f, 2)
        self._age = 0
        return self._noise

    def _reset(self, tensordict, tensordict_reset):
        n = tensordict_reset.get((GROUP, "mask")).shape[-1]
        tensordict_reset.set(NOISE_KEY, self._draw(n).clone())
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        self._age += 1
        n = next_tensordict.get((GROUP, "mask")).shape[-1]
        noise = self._draw(n) if self._age >= self.hold else self._noise
        next_tensordict.set(NOISE_KEY, noise.clone())
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        group = observation_spec[GROUP]
        group["noise"] = Unbounded(shape=(group.shape[0], S.T_FUTURE, 2), dtype=torch.float32)
        return observation_spec


def noise_seed(seed: int, worker: int, round: int) -> int:
    """The exploration-noise seed of one worker's stream (distinct from its episode-seed stream)."""
    return int(np.random.SeedSequence([seed, worker, round, 1]).generate_state(1)[0])


class EnvFactory:
    """Picklable env constructor for collector workers (spawned processes).

    Holds the planner config and its frozen weights, so that each worker builds the same feature
    extractor without reading files; ``worker`` and ``round`` select the episode-seed stream.
    """

    def __init__(self, env: dict, channel: dict, model_config: dict, model_state: dict[str, torch.Tensor],
                 seed_range: tuple[int, int], seed: int, worker: int = 0, round: int = 0,
                 threads: int = 1, noise_hold: int = 0) -> None:
        self.env, self.channel = dict(env), dict(channel)
        self.model_config, self.model_state = model_config, model_state
        self.seed_range, self.seed, self.worker, self.round = tuple(seed_range), seed, worker, round
        self.threads = threads
        self.noise_hold = noise_hold  # [policy steps] > 0 adds HeldNoise

    def __call__(self) -> TransformedEnv:
        from d2p_rl.envs import parallel_env

        worker_init(self.threads)  # in a collector worker process too
        planner = build_planner(merge_config(PlannerConfig, self.model_config, origin="finetune env: model_config"))
        planner.load_state_dict(self.model_state)
        planner.eval()
        freeze_for_finetuning(planner)
        for p in planner.parameters():
            p.requires_grad_(False)
        base = parallel_env(channel=self.channel, **self.env)
        wrapped = SeededPettingZooWrapper(base, use_mask=True, done_on_any=False, seed_range=self.seed_range,
                                          stream=(self.seed, self.worker, self.round))
        transforms = [PlannerFeatures(PlannerSplit(planner)),
                      RewardSum(in_keys=[(GROUP, "reward")], out_keys=[(GROUP, "episode_reward")])]
        if self.noise_hold:
            transforms.append(HeldNoise(self.noise_hold, noise_seed(self.seed, self.worker, self.round)))
        return TransformedEnv(wrapped, Compose(*transforms))


def benchmark_seeds(benchmark: str, episodes: int = 1) -> set[int]:
    """Every seed a closed-loop evaluation of ``benchmark`` resets with (repetitions included)."""
    from d2p_rl.evaluate import SEED_STRIDE, load_benchmark

    bench = load_benchmark(benchmark)
    return {r.seed + e * SEED_STRIDE for r in bench.routes for e in range(episodes)}


def check_disjoint_seeds(seed_range: tuple[int, int], benchmark: str, episodes: int = 1) -> None:
    """Raise when a training episode could reuse a held-out evaluation route's seed."""
    lo, hi = seed_range
    clash = sorted(s for s in benchmark_seeds(benchmark, episodes) if lo <= s < hi)
    if clash:
        raise ValueError(f"train_seeds [{lo}, {hi}) overlap the seeds of eval benchmark {benchmark!r} "
                         f"(e.g. {clash[:5]}); choose a training range disjoint from the held-out routes")
