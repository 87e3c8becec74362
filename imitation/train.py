"""``d2p-rl imitate``: L1 imitation of the expert with trajectory-guided MoE routing (seed paper, Training
Strategy; DESIGN section 5).

One linear loop: data -> model -> K-means maneuver labels -> optimiser -> epochs (train, validate,
checkpoint) -> optional stage 2 (end to end with a smaller learning rate, BEV encoders frozen) ->
expert-specialisation report -> closed-loop evaluation of ``best.pt``.

Determinism and resumption: the sample order of epoch ``e`` is a permutation seeded by ``(seed, e)``
and every global batch is split across DDP ranks the same way, so a run resumed from ``last.pt`` (which
holds weights, optimiser, scheduler, step and RNG state) continues exactly where it stopped.

Several processes: ``torchrun --nproc-per-node N -m d2p_rl imitate ...`` trains with
DistributedDataParallel (gloo on CPU, nccl on CUDA); each rank takes ``batch_size / N`` samples of every
global batch.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from d2p_rl import spaces as S
from d2p_rl.checkpoint import CheckpointError, load_checkpoint, load_state_strict, save_checkpoint
from d2p_rl.config import (
    ConfigError,
    check_choice,
    check_out_dir,
    check_range,
    load_config,
    run_config,
    to_dict,
    to_yaml,
    warn_resume_changes,
)
from d2p_rl.envs.controller import FOLLOWER_VERSION
from d2p_rl.imitation.augment import (
    COUNTERFACTUAL_STREAM,
    EGO_BLACKOUT_STREAM,
    EGO_SHADOW_STREAM,
    RSU_DROPOUT_STREAM,
    SPEED_DROPOUT_STREAM,
    ShadowConfig,
    augment_mask,
    augment_pick,
    black_out,
    erase_kind,
    frame_footprints,
    shadow_regions,
    shows_kind,
    zero_where,
)
from d2p_rl.imitation.dataset import MANIFEST, ConcatExpertDataset, ExpertDataset, split_by_route
from d2p_rl.imitation.ema import WeightAverage
from d2p_rl.imitation.ensemble import EnsembleConfig
from d2p_rl.imitation.losses import (
    ade_fde,
    balance_loss,
    cluster_labels,
    fit_maneuver_clusters,
    keyframes,
    lambda_router,
    multiple_choice_loss,
    occupancy_bce,
    occupancy_counts,
    router_stats,
    router_supervision,
    rsu_critical,
    starts,
    waypoint_l1,
)
from d2p_rl.imitation.policy import DEFAULT_OBSERVATION, format_observation, observation_value
from d2p_rl.model import build_planner
from d2p_rl.model.config import PlannerConfig, load_planner_config
from d2p_rl.model.fusion import rsu_link
from d2p_rl.signals import Interrupted, StopRequest, ignore_stop_signals


@dataclass
class OptimConfig:
    lr: float = 1e-3  # peak learning rate (AdamW)
    weight_decay: float = 0.01
    beta1: float = 0.9
    beta2: float = 0.95
    warmup_steps: int = 50  # linear warm-up, then cosine decay to min_lr_ratio * lr
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0  # max global gradient norm (0 = off)

    def __post_init__(self) -> None:
        check_range("optim.lr", self.lr, 0.0)
        check_range("optim.warmup_steps", self.warmup_steps, 0)
        check_range("optim.min_lr_ratio", self.min_lr_ratio, 0.0, 1.0)
        check_range("optim.grad_clip", self.grad_clip, 0.0)


@dataclass
class LossConfig:
    step_weights: list[float] | None = None  # per-waypoint L1 weights (T_f values) or None = uniform
    # per-scenario L1 weights of the samples, by scenario name (others 1): rare scenes get more of the gradient
    # without more steps; the loss stays a weighted mean (ghost_pedestrian x3 drove worse: results, session 9)
    scenario_weights: dict[str, float] = field(default_factory=dict)
    # L1 weight of the samples where the RSU matters: their contrast_gap (the expert's plan vs the contrast
    # policy's, e.g. expert_ego: `collect` contrast) is >= contrast_threshold and the RSU message is valid
    # (after rsu_dropout). 1 = off; other values need data collected with a contrast policy.
    contrast_weight: float = 1.0
    contrast_threshold: float = 0.5  # [m]
    # L1 weight of the samples where the data's counterfactual kind of road user changes the expert's plan:
    # cf_gap >= contrast_threshold (`collect counterfactual=vrus`), erased or not (counterfactual_rate), so
    # both halves of such a state weigh alike. 1 = off; other values need data collected with a counterfactual.
    counterfactual_weight: float = 1.0
    # L1 weight of the keyframes: samples whose expert plan starts from standstill or comes to a stop
    # (speed now vs the plan's end speed on either side of keyframe_speed; losses.keyframes). 1 = off.
    keyframe_weight: float = 1.0
    keyframe_speed: float = 0.5  # [m/s] below this a vehicle counts as standing still
    # L1 weight of the starts (losses.starts: standing now, the expert's plan ends moving), on top of
    # keyframe_weight: the restarts a copycat planner misses and then stands "blocked" (results, session 31). 1 = off
    start_weight: float = 1.0
    # [m/s] > 0: a plan whose end speed differs from the speed now by at least this much is a keyframe too
    # (braking for a conflict or speeding up after it while moving); 0 = starts and stops only
    keyframe_speed_change: float = 0.0
    # how the weights above combine on a sample that several of them mark: "product" (an RSU-critical stop
    # weighs contrast_weight * keyframe_weight) or "max" (the largest: max(contrast_weight, keyframe_weight))
    weight_combine: str = "product"
    # the L1 target of a sample whose RSU message is invalid (lost in the data, or dropped by rsu_dropout):
    # "expert" (its plan, made with privileged knowledge the planner's input then lacks) or "contrast" (the
    # contrast policy's plan from the same state, e.g. expert_ego: what the ego view alone justifies). With
    # "contrast" an RSU-critical state teaches both halves: brake with the RSU message, go on without it; the
    # contrast weight then applies to both. Needs data collected with `collect contrast=...` since sess. 26.
    # Measured in session 27 (results): at seed 3 it did not help, and with contrast_weight=3 the planner read
    # rsu_valid = 0 as "speed up" (occlusion with the RSU cut 52.44): evaluate with channel.packet_loss=1.0.
    label_without_rsu: str = "expert"
    # weight of the mode-score cross-entropy of a planner with several candidate plans (decoder.n_modes > 1;
    # losses.multiple_choice_loss); unused with one plan
    mode_weight: float = 0.5
    # weight of the auxiliary road-occupancy loss of a model with the head (model.road_aux, `model=[default,
    # road_aux]`): binary cross-entropy of which ego-grid cells hold the RSU's objects, read out of the road
    # tokens, over the samples whose RSU message is valid (after rsu_dropout), occupied and free cells weighing
    # half each per channel (losses.occupancy_bce); unused without the head
    road_aux_weight: float = 1.0
    # weight of the auxiliary ego-occupancy loss of a model with the head (model.ego_aux, `model=[default,
    # d2p_late,ego_aux]`): the same class-balanced cross-entropy, of which ego-grid cells hold the objects of the
    # ego stream's input (newest frame), read out of the ego tokens, over every sample; unused without the head
    ego_aux_weight: float = 1.0
    lambda_router: float = 0.03  # lambda_0 of the annealed router supervision (the paper's 0.03)
    router_anneal_steps: int = 600  # T_anneal [optimiser steps]; 0 = no router supervision
    lambda_moe: float = 0.01  # weight of the Switch load-balance loss
    router_label: str = "soft"  # "soft" (softmax over centre distances) or "hard" (nearest cluster)
    label_temperature: float = 1.0  # of the soft labels, in standardised feature units
    n_clusters: int = 6  # K of the K-means maneuver clusters (the paper's 6)

    def __post_init__(self) -> None:
        check_choice("loss.router_label", self.router_label, ["soft", "hard"])
        check_range("loss.n_clusters", self.n_clusters, 1)
        check_range("loss.lambda_router", self.lambda_router, 0.0)
        check_range("loss.lambda_moe", self.lambda_moe, 0.0)
        for name, w in self.scenario_weights.items():
            check_range(f"loss.scenario_weights.{name}", w, 0.0)
        check_range("loss.contrast_weight", self.contrast_weight, 0.0)
        check_range("loss.contrast_threshold", self.contrast_threshold, 0.0)
        check_range("loss.counterfactual_weight", self.counterfactual_weight, 0.0)
        check_range("loss.keyframe_weight", self.keyframe_weight, 0.0)
        check_range("loss.keyframe_speed", self.keyframe_speed, 0.0)
        check_range("loss.start_weight", self.start_weight, 0.0)
        check_range("loss.keyframe_speed_change", self.keyframe_speed_change, 0.0)
        check_range("loss.mode_weight", self.mode_weight, 0.0)
        check_range("loss.road_aux_weight", self.road_aux_weight, 0.0)
        check_range("loss.ego_aux_weight", self.ego_aux_weight, 0.0)
        check_choice("loss.weight_combine", self.weight_combine, ["product", "max"])
        check_choice("loss.label_without_rsu", self.label_without_rsu, ["expert", "contrast"])
        if self.weight_combine == "max":  # a weight < 1 would be lifted back to 1 by any unmarked term
            weights = {"loss.contrast_weight": self.contrast_weight, "loss.keyframe_weight": self.keyframe_weight,
                       "loss.counterfactual_weight": self.counterfactual_weight, "loss.start_weight": self.start_weight,
                       **{f"loss.scenario_weights.{k}": w for k, w in self.scenario_weights.items()}}
            low = {k: w for k, w in weights.items() if w < 1.0}
            if low:
                raise ConfigError(f"loss.weight_combine=max needs every sample weight >= 1 (it takes the largest "
                                  f"one); {', '.join(f'{k}={w}' for k, w in low.items())} is below 1: use "
                                  "loss.weight_combine=product")


@dataclass
class StageTwoConfig:
    epochs: int = 0  # end-to-end fine-tuning epochs after the main stage (0 = off)
    lr_scale: float = 0.1  # stage-2 peak LR = optim.lr * lr_scale
    freeze_encoders: bool = True  # keep the BEV encoders fixed in stage 2

    def __post_init__(self) -> None:
        check_range("stage2.epochs", self.epochs, 0)
        check_range("stage2.lr_scale", self.lr_scale, 0.0)


@dataclass
class DaggerConfig:
    """DAgger rounds after the main training (Ross et al., 2011): the current ``best.pt`` drives (mixed with the
    expert per segment), the expert labels the states it reaches, and training continues on every dataset so
    far. Behaviour cloning alone never sees the states its own mistakes lead to (approaching a conflict too
    fast); these rounds put them, with the expert's braking labels, into the data."""

    rounds: int = 0  # 0 = plain behaviour cloning
    episodes: int = 80  # per round
    mix: float = 0.3  # probability that the expert drives a vehicle's 2 s segment instead of the planner
    seed: int = 1000  # collection seed of round r: seed + r (the expert dataset's is its own config's)
    epochs: int = 2  # training epochs per round, over the union of the datasets
    # share of the earlier datasets' training samples each epoch of a round trains on, beside all of the newest
    # round's (a fresh seeded draw per epoch, the same on every DDP rank and after --resume). 1 = classic DAgger
    # aggregation (every sample every epoch). 0.25 cut the default recipe's two rounds from 3,496 to 1,520 steps
    # (28.6 min from nothing) but drove 7.7 / 6.6 DS worse on `occlusion` at seeds 0 / 1 (results, session 36)
    replay: float = 1.0
    lr_scale: float = 0.3  # peak LR of a round = optim.lr * lr_scale (warm start from the previous best.pt)
    # the rounds' loss.start_weight (None = the same as behaviour cloning's), to weigh the restarts up only once
    # the planner has learned to see what it must wait for. 4 with route_priority=1: D2P - single on `occlusion`
    # +7.02 / -3.43 at seeds 0 / 1, D2P's own planners crashing into each other (results, session 41); off by default
    start_weight: float | None = None
    # probability per vehicle and episode that the driving planner reads no RSU message while the recorded samples
    # keep it (collect's driver_rsu_dropout): the rounds also collect the mistakes of its ego-only mode. 0 = off
    rsu_dropout: float = 0.0
    ensemble: EnsembleConfig = field(default_factory=lambda: EnsembleConfig(window=1))  # the driving planner's
    # temporal ensembling (d2p_rl.imitation.ensemble); window 1 = its plans as predicted

    def __post_init__(self) -> None:
        check_range("dagger.rounds", self.rounds, 0, 10)
        check_range("dagger.episodes", self.episodes, 1)
        check_range("dagger.mix", self.mix, 0.0, 1.0)
        check_range("dagger.seed", self.seed, 0)
        check_range("dagger.epochs", self.epochs, 1)
        check_range("dagger.replay", self.replay, 0.0, 1.0)
        check_range("dagger.lr_scale", self.lr_scale, 0.0)
        check_range("dagger.rsu_dropout", self.rsu_dropout, 0.0, 1.0)
        if self.start_weight is not None:
            check_range("dagger.start_weight", self.start_weight, 0.0)


@dataclass
class ImitateConfig:
    """``d2p-rl imitate``: what to train on, the model, optimisation and the closing evaluation."""

    model: list[str] = field(default_factory=lambda: ["default"])  # configs/model names or paths, merged in order
    model_overrides: list[str] = field(default_factory=list)  # key=value on the PlannerConfig
    data: str = "default"  # configs/collect config used to collect the dataset when --data is not given
    data_overrides: list[str] = field(default_factory=list)
    # an existing dataset folder to train on (--data DIR sets it); "" = collect `data` into RUN/data. Recorded in
    # RUN/config.yaml, so `--resume RUN` trains on the same dataset without being told it again
    data_dir: str = ""
    # more dataset folders trained together with the main one (--data or the collected one), e.g. a finished
    # run's DAgger rounds (RUN/dagger_1, ...) when fine-tuning its planner on the data it was trained on
    extra_data: list[str] = field(default_factory=list)
    # a planner checkpoint (best.pt / last.pt) whose weights and maneuver clusters the training starts from
    # (fresh optimiser and schedule): fine-tune a trained planner with other data or losses. "" = from scratch
    init: str = ""
    epochs: int = 8
    max_steps: int = 0  # stop after this many optimiser steps in total (0 = run all epochs)
    batch_size: int = 64  # global batch (split across DDP ranks)
    val_fraction: float = 0.15  # of the routes
    val_batches: int = 0  # limit validation to this many batches (0 = the whole split)
    min_future: int = 1  # samples need at least this many valid future waypoints
    seed: int = 0
    num_workers: int = 0  # DataLoader worker processes that load the next batches while the model trains
    in_memory: bool = False  # copy the datasets into RAM (~61 kB per sample) and gather each batch vectorised
    precision: str = "fp32"  # "fp32", "bf16" (autocast of the training forward; the planning head stays fp32) or
    # "auto": bf16 where the hardware has it natively (CUDA bf16, CPU AVX512-BF16 / AMX), else fp32
    rsu_dropout: float = 0.0  # probability that a training sample loses its whole RSU stream (rsu_valid := 0)
    # probability that a training sample whose RSU message stays valid loses the road users and visibility of its
    # own raster inside the RSU's window (imitation/augment.py): the planner must read them from the road stream
    ego_blackout: float = 0.0
    # the region-sized blackout (imitation/augment.py): with probability shadow.p a sample whose RSU message
    # stays valid loses one road user the RSU also sees, and what lies behind it, from its own raster
    shadow: ShadowConfig = field(default_factory=ShadowConfig)
    # probability that a training sample's speed input reads 0 (imitation/augment.py): the planner must also
    # read its motion from the raster history instead of copying its own speed (the inertia problem of
    # speed-conditioned imitation, Codevilla et al. 2019; ChauffeurNet's past-motion dropout). 0 = off
    # (0.5 and 0.2 drove 14-17 DS worse, standing still: results, session 19).
    speed_dropout: float = 0.0
    # probability that a training sample whose rasters draw a road user of the data's counterfactual kind
    # (`collect counterfactual=vrus`) has every one of that kind erased from both streams and is trained on the
    # expert's plan as if they were not there (cf_waypoints; imitation/augment.py): the same speed and route
    # with two labels, so the planner must read those road users (results, session 30). 0 = off
    counterfactual_rate: float = 0.0
    # decay per optimiser step of a moving average of the weights (imitation/ema.py), which validation scores,
    # best.pt stores and the DAgger rounds drive; 0 = off (0.998: a window of ~500 steps)
    ema: float = 0.0
    # validation also plans every sample whose input shows a road user of this kind (ego raster, or the RSU raster
    # of a valid message) with all of that kind erased from both rasters, and reports how far the plan moves:
    # val/response/<kind> (the ego raster shows one) and val/response/<kind>_rsu_only [m], as `d2p-rl probe` does
    # in closed loop. A planner that never learns to brake for pedestrians shows it here within the first epochs
    # (results, session 37: decided by the weight init). "" = off
    val_response: str = "vrus"
    device: str = "auto"  # "auto", "cpu" or "cuda"
    threads: int = 0  # torch intra-op threads (0 = torch's default)
    log_every: int = 10  # [steps] metrics rows
    checkpoint_every: int = 200  # [steps] last.pt between epochs as well
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    stage2: StageTwoConfig = field(default_factory=StageTwoConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    eval_config: str = "default"  # configs/evaluate config for the closing closed-loop evaluation
    eval_benchmark: str = "default"  # its benchmark ("" skips the evaluation)
    eval_workers: int = 2

    def __post_init__(self) -> None:
        check_range("epochs", self.epochs, 1)
        check_range("max_steps", self.max_steps, 0)
        check_range("batch_size", self.batch_size, 1)
        check_range("val_fraction", self.val_fraction, 0.0, 0.9)
        check_range("val_batches", self.val_batches, 0)
        check_range("min_future", self.min_future, 0, S.T_FUTURE)
        check_range("seed", self.seed, 0, 2**32 - 1)
        check_range("threads", self.threads, 0)
        check_range("eval_workers", self.eval_workers, 1)
        check_choice("device", self.device, ["auto", "cpu", "cuda"])
        check_range("num_workers", self.num_workers, 0)
        check_choice("precision", self.precision, ["fp32", "bf16", "auto"])
        check_range("rsu_dropout", self.rsu_dropout, 0.0, 1.0)
        check_range("ego_blackout", self.ego_blackout, 0.0, 1.0)
        check_range("speed_dropout", self.speed_dropout, 0.0, 1.0)
        check_range("counterfactual_rate", self.counterfactual_rate, 0.0, 1.0)
        check_range("ema", self.ema, 0.0, 0.9999)
        check_choice("val_response", self.val_response, ["", "vrus", "vehicles"])
        check_range("log_every", self.log_every, 1)
        check_range("checkpoint_every", self.checkpoint_every, 1)


# --------------------------------------------------------------------------------------------------------
# builders


def planner_config(cfg: ImitateConfig) -> PlannerConfig:
    return load_planner_config(*cfg.model, overrides=cfg.model_overrides)


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` -> ``bf16`` where bf16 matmuls/convs are native (emulated bf16 is slower than fp32), else fp32."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    native = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    return "bf16" if native else "fp32"


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device='cuda' but CUDA is not available; use device=auto or device=cpu")
    return torch.device(name)


@dataclass
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    """Join the torchrun process group when launched by torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """The global batches of an epoch: a permutation seeded by (seed, epoch), last partial batch dropped
    when there is more than one batch."""
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    n_full = n // batch_size
    batches = [perm[i * batch_size:(i + 1) * batch_size] for i in range(n_full)]
    return batches or [perm]


REPLAY_STREAM = 7  # numpy seed stream of the per-epoch replay draw (epoch_train_indices)


def epoch_train_indices(train_idx: np.ndarray, new_start: int, replay: float, seed: int,
                        epoch: int) -> np.ndarray:
    """The training samples of one epoch: every index >= ``new_start`` (the newest dataset) and a draw of
    ``round(replay * n_old)`` of the earlier ones, seeded by (seed, epoch), in index order. ``replay = 1``
    returns ``train_idx`` itself (:attr:`DaggerConfig.replay`)."""
    if replay >= 1.0:
        return train_idx
    old, new = train_idx[train_idx < new_start], train_idx[train_idx >= new_start]
    k = int(round(replay * len(old)))
    pick = np.sort(np.random.default_rng([seed, epoch, REPLAY_STREAM]).choice(len(old), k, replace=False))
    return np.concatenate([old[pick], new])


def lr_lambda(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warm-up then cosine decay to ``min_ratio``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_optimizer(params: list[nn.Parameter], cfg: OptimConfig, lr: float, total_steps: int):
    decay = [p for p in params if p.requires_grad and p.dim() >= 2]
    no_decay = [p for p in params if p.requires_grad and p.dim() < 2]
    # fused: one kernel over all parameters instead of ~10 tensor ops per parameter (CPU and CUDA)
    fused = all(p.device.type in ("cpu", "cuda") for p in decay + no_decay)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=(cfg.beta1, cfg.beta2),
                            fused=fused)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_lambda(s, cfg.warmup_steps, total_steps, cfg.min_lr_ratio))
    return opt, sched


def batch_loader(dataset: ExpertDataset | ConcatExpertDataset, index_batches: list[np.ndarray],
                 num_workers: int) -> Iterable[dict]:
    """The collated batches of ``index_batches``, in order. With ``num_workers`` > 0 a DataLoader loads
    the next ones in worker processes while the model trains (the order, hence the run, is unchanged)."""
    if num_workers == 0 or not index_batches:
        return (dataset.batch(b) for b in index_batches)
    # each "sample" of this loader is one batch of indices, gathered by the same dataset.batch in a worker
    return DataLoader(index_batches, batch_size=None, collate_fn=dataset.batch, num_workers=num_workers,
                      prefetch_factor=2, generator=torch.Generator().manual_seed(0),  # no draw from the global RNG
                      worker_init_fn=ignore_stop_signals)  # Ctrl-C stops the loop, not the workers under it


def _local_draw(n: int, p: float, seed: int, step: int, stream: int, rank_slice: slice,
                draw: Callable[[int, float, int, int, int], np.ndarray] = augment_mask) -> torch.Tensor | None:
    """This rank's part of the (n,) per-sample augmentation draw of global step ``step`` (``augment_mask``: which
    samples it hits; ``augment_pick``: which candidate each hit sample takes), None when off."""
    return torch.from_numpy(draw(n, p, seed, step, stream)[rank_slice]) if p > 0 else None


def _any_rank(flag: bool, device: torch.device) -> bool:
    """``flag`` on any DDP rank (a stop must happen at the same step everywhere); this process's alone without DDP."""
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return flag
    t = torch.tensor([float(flag)], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


class MetricsLog:
    """``metrics.csv`` (columns grow as new keys appear) and TensorBoard scalars."""

    def __init__(self, out: Path, enabled: bool) -> None:
        self.path = out / "metrics.csv"
        self.enabled = enabled
        self.rows: list[dict[str, Any]] = []
        self.columns: list[str] = []
        self.writer = None
        self._rewrite = True  # the first write (and the first after truncate) rewrites the whole file
        if enabled:
            if self.path.is_file():
                with open(self.path, newline="") as f:
                    self.rows = list(csv.DictReader(f))
                self.columns = list(self.rows[0]) if self.rows else []
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(out / "tb"))

    def truncate(self, step: int) -> None:
        """Drop rows logged after ``step`` (a resumed run re-logs them)."""
        self.rows = [r for r in self.rows if int(float(r["step"])) <= step]
        self._rewrite = True

    def log(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        row = {"step": step, **metrics}
        self.rows.append(row)
        self._store(row, step, metrics)

    def amend(self, step: int, metrics: dict[str, float]) -> None:
        """Add ``metrics`` to the row of ``step`` logged last (e.g. an evaluation that came after it; a resumed run
        finishing one), or log them as its row when there is none."""
        row = next((r for r in reversed(self.rows) if int(float(r["step"])) == step), None)
        if row is None:  # (also when disabled: no rows)
            self.log(step, metrics)
            return
        row.update(metrics)
        self._rewrite = True  # an earlier row changed
        self._store(row, step, metrics)

    def _store(self, row: dict[str, Any], step: int, metrics: dict[str, float]) -> None:
        """Write ``row`` (the newest, or an amended one) to the CSV and ``metrics`` to TensorBoard."""
        new = [k for k in row if k not in self.columns]
        self.columns += new
        if new or self._rewrite:  # the header grew or rows changed: rewrite; otherwise append one row
            self._rewrite = False
            with open(self.path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=self.columns)
                w.writeheader()
                w.writerows(self.rows)
        else:
            with open(self.path, "a", newline="") as f:
                csv.DictWriter(f, fieldnames=self.columns).writerow(row)
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


# --------------------------------------------------------------------------------------------------------
# one step, validation


def scenario_weight_table(weights: Mapping[str, float], scenario_names: Sequence[str]) -> torch.Tensor | None:
    """(n_scenarios,) L1 weight per scenario index of the dataset (1 where ``weights`` names none), or None
    when no weight is set; a name the dataset does not hold is an error naming the allowed ones."""
    if not weights:
        return None
    unknown = sorted(set(weights) - set(scenario_names))
    if unknown:
        raise ConfigError(f"loss.scenario_weights names {', '.join(unknown)}, which the dataset does not hold; "
                         f"allowed: {', '.join(scenario_names)}")
    return torch.tensor([float(weights.get(n, 1.0)) for n in scenario_names], dtype=torch.float32)


class Objective(nn.Module):
    """The planner plus the imitation losses, so that DDP wraps one module and one forward."""

    def __init__(self, planner: nn.Module, cfg: LossConfig, centres: torch.Tensor, scale: torch.Tensor,
                 top_k: dict[str, int], precision: str = "fp32", scenario_weight: torch.Tensor | None = None,
                 shadow: ShadowConfig | None = None, counterfactual_kind: str = "") -> None:
        super().__init__()
        self.planner, self.cfg, self.top_k = planner, cfg, top_k
        self.counterfactual_kind = counterfactual_kind  # the data's `collect counterfactual` ("" = none)
        self.shadow = shadow or ShadowConfig()
        self.bf16 = precision == "bf16"
        self.register_buffer("centres", centres)
        self.register_buffer("scale", scale)
        # (n_scenarios,) L1 weight per scenario index (scenario_weight_table) or None: uniform
        self.register_buffer("scenario_weight", scenario_weight, persistent=False)

    def forward(self, batch: dict[str, torch.Tensor], lam_router: float, rsu_drop: torch.Tensor | None = None,
                ego_blackout: torch.Tensor | None = None, speed_drop: torch.Tensor | None = None,
                shadow_pick: torch.Tensor | None = None,
                counterfactual: torch.Tensor | None = None) -> tuple[torch.Tensor, dict, Any]:
        """``rsu_drop`` (B,) bool: samples whose RSU stream is removed (``rsu_valid`` := 0, which masks
        every road token exactly), the RSU-dropout augmentation. ``ego_blackout`` (B,) bool: samples whose own
        raster is made occluded inside the RSU window (:func:`~d2p_rl.imitation.augment.black_out`); only
        those whose RSU message is still valid after ``rsu_drop`` are touched. ``speed_drop`` (B,) bool: samples
        whose ``speed`` input reads 0 (the loss weights still use the true speed). ``shadow_pick`` (B,) float:
        finite for the samples that get an ego shadow (:func:`~d2p_rl.imitation.augment.shadow_regions`, which
        road user it picks), NaN for the others; only samples whose RSU message is still valid are touched.
        ``counterfactual`` (B,) bool: samples drawn for the counterfactual erasure; those whose input shows a
        road user of ``counterfactual_kind`` (in the ego raster, or in the RSU raster of a message still valid after
        ``rsu_drop``) and that have a counterfactual plan lose every one of that kind from
        both streams (:func:`~d2p_rl.imitation.augment.erase_kind`) and train on ``cf_waypoints``."""
        cfg = self.cfg
        obs = {k: batch[k] for k in S.VEHICLE_OBS_KEYS}
        if rsu_drop is not None:
            obs["rsu_valid"] = zero_where(obs["rsu_valid"], rsu_drop)
        # the RSU message the planner gets, once: (B,) valid after rsu_drop, (B, 3) pose zeroed where not; the
        # augmentations below hide or erase pixels only, so they leave it as it is
        rsu_ok, rsu_pose = rsu_link(obs)
        erased = None
        if counterfactual is not None and self.counterfactual_kind:
            kind = self.counterfactual_kind
            # the planner sees the RSU raster only where its message is valid (after rsu_drop): a road user drawn
            # in an invalid message is not in the input, and erasing it would change the label of an unchanged input
            shown = shows_kind(obs["bev"], S.EGO_CHANNELS, kind) | (
                shows_kind(obs["rsu_bev"], S.RSU_CHANNELS, kind) & rsu_ok)  # (B,)
            erased = counterfactual.to(shown.device) & batch["cf_valid"][:, 0] & shown  # (B,)
            obs["bev"] = erase_kind(obs["bev"], S.EGO_CHANNELS, kind, erased)  # (B, T, C, H, W)
            obs["rsu_bev"] = erase_kind(obs["rsu_bev"], S.RSU_CHANNELS, kind, erased)  # (B, T, C', H', W')
        if ego_blackout is not None or shadow_pick is not None:
            # the RSU window in each history frame (drawn at the vehicle's pose of its step): (B, T, H, W)
            window = frame_footprints(rsu_pose, obs["past_poses"])
        if ego_blackout is not None:
            hit = ego_blackout.to(rsu_ok.device) & rsu_ok  # (B,)
            obs["bev"] = black_out(obs["bev"], window & hit[:, None, None, None])
        shadowed = None
        if shadow_pick is not None:
            pick = shadow_pick.to(rsu_ok.device).masked_fill(~rsu_ok, float("nan"))  # (B,)
            region = shadow_regions(obs["bev"], window, pick, self.shadow)  # (B, H, W)
            obs["bev"] = black_out(obs["bev"], region)
            shadowed = region.flatten(1).any(1).float().mean()
        if speed_drop is not None:
            obs["speed"] = zero_where(obs["speed"], speed_drop)
        with torch.autocast(batch["waypoints"].device.type, dtype=torch.bfloat16, enabled=self.bf16):
            out = self.planner(obs)
        target, target_valid = batch["waypoints"], batch["waypoints_valid"]  # (B, T_f, 2), (B, T_f)
        critical = None
        if cfg.contrast_weight != 1.0:
            critical = rsu_critical(batch["contrast_gap"], obs["rsu_valid"], cfg.contrast_threshold)  # (B,)
        if cfg.label_without_rsu == "contrast":
            swap = (obs["rsu_valid"][:, 0] <= 0) & batch["contrast_valid"][:, 0]  # (B,) no RSU, a contrast plan
            target = torch.where(swap[:, None, None], batch["contrast_waypoints"], target)
            target_valid = torch.where(swap[:, None], batch["contrast_valid"], target_valid)
            if critical is not None:  # the other half of an RSU-critical state weighs as much
                critical = critical | (swap & (batch["contrast_gap"] >= cfg.contrast_threshold))
        if erased is not None:  # the erased scene's label; its contrast gap was measured on the scene with them
            target = torch.where(erased[:, None, None], batch["cf_waypoints"], target)
            target_valid = torch.where(erased[:, None], batch["cf_valid"], target_valid)
            if critical is not None:
                critical = critical & ~erased
        factors = [] if self.scenario_weight is None else [self.scenario_weight[batch["scenario"]]]  # (B,) each
        if critical is not None:
            factors.append(torch.where(critical, cfg.contrast_weight, 1.0))
        if cfg.counterfactual_weight != 1.0:  # where that kind of road user changes the plan
            factors.append(torch.where(batch["cf_gap"] >= cfg.contrast_threshold, cfg.counterfactual_weight, 1.0))
        if cfg.keyframe_weight != 1.0:
            key = keyframes(batch["speed"], target, target_valid, cfg.keyframe_speed, S.POLICY_DT,
                            cfg.keyframe_speed_change)  # (B,) of the plan trained on
            factors.append(torch.where(key, cfg.keyframe_weight, 1.0))
        if cfg.start_weight != 1.0:
            start = starts(batch["speed"], target, target_valid, cfg.keyframe_speed, S.POLICY_DT)  # (B,)
            factors.append(torch.where(start, cfg.start_weight, 1.0))
        sample_w = combine_weights(factors, cfg.weight_combine)
        zero = out.waypoints.new_zeros(())
        mode_ce = None
        if out.modes is None:
            l1 = waypoint_l1(out.waypoints, target, target_valid, cfg.step_weights, sample_w)
        else:
            l1, mode_ce, _ = multiple_choice_loss(out.modes, out.mode_logits, target, target_valid,
                                                  cfg.step_weights, sample_w)
        labels = cluster_labels(batch["curvature"], self.centres, self.scale, cfg.router_label == "soft",
                                cfg.label_temperature)
        logits = {name: lg.float() for name, lg in out.router_logits.items()}  # bf16 under autocast
        router = sum((router_supervision(lg, labels) for lg in logits.values()), zero)
        balance = sum((balance_loss(lg, self.top_k[name]) for name, lg in logits.items()), zero)
        n_tok = max(1, len(logits))
        loss = l1 + lam_router * router / n_tok + cfg.lambda_moe * balance / n_tok
        parts = {"train/l1": l1.detach(), "train/router": (router / n_tok).detach(),
                 "train/balance": (balance / n_tok).detach()}
        if mode_ce is not None:
            loss = loss + cfg.mode_weight * mode_ce
            parts["train/mode_ce"] = mode_ce.detach()
        if out.road_occupancy is not None and cfg.road_aux_weight > 0:
            occ_target, valid = self.planner.road_aux.label(obs)  # (B, n, h, w), (B,) after rsu_dropout
            aux = occupancy_bce(out.road_occupancy, occ_target, valid)
            loss = loss + cfg.road_aux_weight * aux
            parts["train/road_aux"] = aux.detach()
        if out.ego_occupancy is not None and cfg.ego_aux_weight > 0:
            occ_target = self.planner.ego_aux_label(out)  # (B, n, h, w) of the input as augmented
            every = torch.ones(occ_target.shape[0], dtype=torch.bool, device=occ_target.device)
            aux = occupancy_bce(out.ego_occupancy, occ_target, every)
            loss = loss + cfg.ego_aux_weight * aux
            parts["train/ego_aux"] = aux.detach()
        if shadowed is not None:
            parts["augment/shadowed"] = shadowed  # share of the batch's samples that got a shadow
        if erased is not None:
            parts["augment/counterfactual"] = erased.float().mean()  # share of the batch trained erased
        return loss, parts, out


def combine_weights(factors: Sequence[torch.Tensor], how: str = "product") -> torch.Tensor | None:
    """Per-sample L1 weights (B,) from the (B,) weights of each term (``LossConfig.weight_combine``): their
    product, or their largest; ``None`` (all ones) without any term."""
    if not factors:
        return None
    stacked = torch.stack(list(factors))  # (n_terms, B)
    return stacked.prod(0) if how == "product" else stacked.amax(0)


@torch.no_grad()
def plan_response(planner: nn.Module, obs: Mapping[str, torch.Tensor], plan: torch.Tensor,
                  kind: str) -> tuple[torch.Tensor, torch.Tensor]:
    """How far ``planner``'s plan ``plan`` (B, T_f, 2) for ``obs`` moves when every road user of ``kind`` is
    erased from both rasters (:func:`~d2p_rl.imitation.augment.erase_kind`), on the samples whose input shows one:
    the ego raster, or the RSU raster of a message that is valid (the planner reads no other).

    Returns the plan change (n,) [m] (mean L2 over the waypoints, as ``d2p-rl probe`` measures in closed loop) and
    (n,) bool whether the ego raster itself shows one (else only the RSU's does). Imitation can fit the expert
    closely while its plans ignore pedestrians entirely (results, sessions 30 and 36); this makes that visible.
    """
    ego = shows_kind(obs["bev"], S.EGO_CHANNELS, kind)  # (B,)
    shown = ego | (shows_kind(obs["rsu_bev"], S.RSU_CHANNELS, kind) & rsu_link(obs)[0])  # (B,)
    if not shown.any():
        return plan.new_zeros(0), ego[:0]
    sub = {k: v[shown] for k, v in obs.items()}  # the samples that show one, (n, ...)
    everything = torch.ones(int(shown.sum()), dtype=torch.bool, device=shown.device)
    sub["bev"] = erase_kind(sub["bev"], S.EGO_CHANNELS, kind, everything)  # (n, T, C, H, W)
    sub["rsu_bev"] = erase_kind(sub["rsu_bev"], S.RSU_CHANNELS, kind, everything)  # (n, T, C', H', W')
    gone = planner(sub).waypoints  # (n, T_f, 2)
    return (plan[shown] - gone).norm(dim=-1).mean(-1), ego[shown]


@torch.no_grad()
def validate(planner: nn.Module, dataset: ExpertDataset, indices: list[int], batch_size: int,
             device: torch.device, max_batches: int = 0, n_experts: int = 6,
             centres: torch.Tensor | None = None, scale: torch.Tensor | None = None,
             critical_threshold: float | None = None, keyframe_speed: float | None = None,
             response_kind: str = "") -> dict[str, Any]:
    """ADE / FDE [m] overall and per scenario, router statistics and the maneuver x expert counts; with
    ``critical_threshold`` (data collected with a contrast policy) also the ADE of the RSU-critical samples
    (``contrast_gap >= critical_threshold``, RSU message valid), ``val/ade/rsu_critical``; with
    ``keyframe_speed`` the ADE of the keyframes (:func:`~d2p_rl.imitation.losses.keyframes`) that start from
    standstill and that come to a stop, ``val/ade/keyframe_start`` / ``val/ade/keyframe_stop``; for a planner
    with the road-occupancy head, its recall and precision per channel on the samples whose RSU message is
    valid, ``val/road_aux/<channel>_recall`` / ``_precision``, and for one with the ego-occupancy head the same on
    every sample, ``val/ego_aux/<channel>_recall`` / ``_precision``; with ``response_kind`` (``vrus`` or ``vehicles``)
    how far the plan moves (mean L2 over the waypoints [m]) when every road user of that kind is erased from both
    rasters (:func:`plan_response`), over the samples whose ego raster shows one, ``val/response/<kind>``, and
    those where only the RSU raster of a valid message does, ``val/response/<kind>_rsu_only``."""
    planner.eval()
    ade_all, fde_all, scen_all, crit_all, key_all, min_ade_all, mode_all = [], [], [], [], [], [], []
    resp_all: list[tuple[torch.Tensor, torch.Tensor]] = []  # (plan change (n,), ego raster shows it (n,))
    idx_by_tok: dict[str, list[torch.Tensor]] = {}
    logit_by_tok: dict[str, list[torch.Tensor]] = {}
    labels_all = []
    occ_counts: dict[str, torch.Tensor] = {}  # head -> (3, n): true positives, predicted, actual cells
    batches = [indices[i:i + batch_size] for i in range(0, len(indices), batch_size)]
    if max_batches:
        batches = batches[:max_batches]
    for b in batches:
        batch = to_device(dataset.batch(b), device)
        obs = {k: batch[k] for k in S.VEHICLE_OBS_KEYS}
        out = planner(obs)
        ade, fde = ade_fde(out.waypoints, batch["waypoints"], batch["waypoints_valid"])
        full = batch["waypoints_valid"].all(-1)
        if response_kind:
            resp_all.append(tuple(t.cpu() for t in plan_response(planner, obs, out.waypoints, response_kind)))
        ade_all.append(ade.cpu())
        fde_all.append(torch.where(full, fde, torch.full_like(fde, float("nan"))).cpu())
        scen_all.append(batch["scenario"].cpu())
        if out.modes is not None:  # several candidate plans: the nearest one's ADE and which one drives
            per_mode = [ade_fde(out.modes[:, k], batch["waypoints"], batch["waypoints_valid"])[0]
                        for k in range(out.modes.shape[1])]
            min_ade_all.append(torch.stack(per_mode, -1).min(-1).values.cpu())
            mode_all.append(F.one_hot(out.mode_logits.argmax(-1), out.modes.shape[1]).cpu())  # (B, K)
        if critical_threshold is not None:
            crit_all.append(rsu_critical(batch["contrast_gap"], batch["rsu_valid"], critical_threshold).cpu())
        if keyframe_speed is not None:
            key = keyframes(batch["speed"], batch["waypoints"], batch["waypoints_valid"], keyframe_speed,
                            S.POLICY_DT)  # (B,)
            start = batch["speed"][:, 0] < keyframe_speed  # (B,) a keyframe of a stopped car is a start
            key_all.append(torch.stack([key & start, key & ~start], dim=-1).cpu())  # (B, 2)
        for name, ix in out.expert_indices.items():
            idx_by_tok.setdefault(name, []).append(ix.cpu())
            logit_by_tok.setdefault(name, []).append(out.router_logits[name].cpu())
        if centres is not None:
            labels_all.append(cluster_labels(batch["curvature"], centres, scale, soft=False).cpu())
        heads = []
        if out.road_occupancy is not None:
            heads.append(("road_aux", out.road_occupancy, *planner.road_aux.label(batch)))
        if out.ego_occupancy is not None:
            target = planner.ego_aux_label(out)
            heads.append(("ego_aux", out.ego_occupancy, target, target.new_ones(target.shape[0], dtype=torch.bool)))
        for name, logits_, target, valid in heads:
            counts = occupancy_counts(logits_, target, valid).cpu()
            occ_counts[name] = counts if name not in occ_counts else occ_counts[name] + counts
    planner.train()
    ade, fde, scen = torch.cat(ade_all), torch.cat(fde_all), torch.cat(scen_all)
    names = dataset.scenario_names
    result: dict[str, Any] = {"val/ade": float(ade.mean()), "val/fde": float(torch.nanmean(fde)),
                              "val/samples": len(ade)}
    for s in torch.unique(scen).tolist():
        m = scen == s
        result[f"val/ade/{names[s]}"] = float(ade[m].mean())
        result[f"val/fde/{names[s]}"] = float(torch.nanmean(fde[m]))
    if min_ade_all:
        result["val/ade_min_modes"] = float(torch.cat(min_ade_all).mean())
        share = torch.cat(mode_all).float().mean(0)  # (K,) share of the samples each mode drives
        result.update({f"val/mode_{k}": float(v) for k, v in enumerate(share)})
    if crit_all:
        crit = torch.cat(crit_all)
        result["val/rsu_critical_samples"] = int(crit.sum())
        if crit.any():
            result["val/ade/rsu_critical"] = float(ade[crit].mean())
    if key_all:
        key = torch.cat(key_all)  # (N, 2): start, stop
        for j, kind in enumerate(("start", "stop")):
            result[f"val/keyframe_{kind}_samples"] = int(key[:, j].sum())
            if key[:, j].any():
                result[f"val/ade/keyframe_{kind}"] = float(ade[key[:, j]].mean())
    if response_kind:
        change = torch.cat([c for c, _ in resp_all])
        ego = torch.cat([e for _, e in resp_all])
        for name, m in ((response_kind, ego), (f"{response_kind}_rsu_only", ~ego)):
            result[f"val/response/{name}_samples"] = int(m.sum())
            if m.any():
                result[f"val/response/{name}"] = float(change[m].mean())
    for name, counts in occ_counts.items():  # recall / precision of the occupied cells at probability 0.5
        for j, ch in enumerate(getattr(planner.cfg, name).channels):
            tp, pred, actual = (float(c) for c in counts[:, j])
            result[f"val/{name}/{ch}_recall"] = tp / actual if actual else float("nan")
            result[f"val/{name}/{ch}_precision"] = tp / pred if pred else float("nan")
    idx = {k: torch.cat(v) for k, v in idx_by_tok.items()}
    logits = {k: torch.cat(v) for k, v in logit_by_tok.items()}
    result.update({k.replace("moe/", "val_moe/"): v for k, v in router_stats(idx, logits).items()})
    if labels_all and idx:
        labels = torch.cat(labels_all)
        result["activation"] = {
            name: [[int((ix[labels == c] == e).sum()) for e in range(n_experts)]
                   for c in range(len(centres))] for name, ix in idx.items()}
    return result


# --------------------------------------------------------------------------------------------------------
# the run


def _default_out() -> Path:
    return Path("runs/imitate") / datetime.now().strftime("%Y%m%d-%H%M%S")


def _resume_hint(run: Path) -> str:
    """How to continue the run in ``run`` after a stop in one of its collections or its closing evaluation."""
    return f"d2p-rl imitate --resume {run}"


def _ensure_data(cfg: ImitateConfig, out: Path, main: bool) -> Path:
    """The main dataset: ``cfg.data_dir``, or ``RUN/data`` collected (or its collection continued) here."""
    if cfg.data_dir:
        return Path(cfg.data_dir)
    root = out / "data"
    if main:
        from d2p_rl.imitation.collect import CollectConfig, collect

        collect(load_config(CollectConfig, "collect", cfg.data, cfg.data_overrides), out=root,
                resume=(root / "manifest.json").is_file(), resume_hint=_resume_hint(out))
    if dist.is_initialized():
        dist.barrier()
    return root


# what a resumed run may change and still reach the state of an uninterrupted one: where it stops, and resources,
# logging and the closing evaluation, none of which changes the weights a step computes (the rest is warned about)
RESUME_MAY_CHANGE = ("max_steps", "device", "threads", "num_workers", "in_memory", "log_every", "checkpoint_every",
                     "eval_config", "eval_benchmark", "eval_workers")


def resumed_config(cfg: ImitateConfig, run: Path) -> ImitateConfig:
    """``cfg`` for continuing ``run``: the run's dataset folder filled in when ``cfg`` names none (a resume trains
    on the data the run started on), and a warning naming every other key that differs from ``RUN/config.yaml``
    (:func:`warn_resume_changes`). A run recorded before ``data_dir`` existed that trained on ``--data`` (so no
    ``RUN/data``) must be told its dataset again: resuming it would otherwise collect the default one."""
    recorded = run_config(run)
    if "data_dir" not in recorded and not cfg.data_dir and not (run / "data" / MANIFEST).is_file():
        raise ConfigError(f"--resume {run}: the run does not record its dataset (started before data_dir existed) "
                          "and collected none into RUN/data; pass the dataset it was trained on with --data DIR")
    if recorded.get("data_dir") and not cfg.data_dir:
        cfg = replace(cfg, data_dir=recorded["data_dir"])
    # a run recorded without data_dir was given its dataset again just above: not a change to warn about
    warn_resume_changes(run, {"data_dir": cfg.data_dir, **recorded}, cfg, RESUME_MAY_CHANGE)
    return cfg


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state()}


def build_checkpoint(planner: nn.Module, mcfg: PlannerConfig, cfg: ImitateConfig, opt, sched, step: int,
                     epoch: int, stage: int, best_ade: float, centres: torch.Tensor, scale: torch.Tensor,
                     scenario_names: list[str], ema: WeightAverage | None = None, averaged: bool = False,
                     observation: dict[str, float | str] | None = None) -> dict:
    """The checkpoint payload. With a weight average ``ema`` it is stored as ``ema``; ``averaged`` puts it in
    ``model`` too (``best.pt``: what drives), otherwise ``model`` holds the live weights (``last.pt``: resumable).
    ``observation`` holds how the training data's rasters were drawn (``imitation.policy.observation_settings``), so
    that every env the planner later drives in draws them the same way."""
    model = ema.module_state() if ema is not None and averaged else planner.state_dict()
    payload = {"model": model, "model_config": to_dict(mcfg), "config": to_dict(cfg),
               "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "step": step, "epoch": epoch,
               "stage": stage, "best_ade": best_ade, "kmeans_centres": centres.cpu(), "kmeans_scale": scale.cpu(),
               "scenario_names": scenario_names, "rng": _rng_state(), "averaged": averaged,
               "observation": dict(observation or DEFAULT_OBSERVATION)}
    if ema is not None:
        payload["ema"] = ema.state_dict()
    return payload


def dataset_observation(parts: Sequence[ExpertDataset]) -> dict[str, float | str]:
    """How the rasters of ``parts`` were drawn (the ``DEFAULT_OBSERVATION`` keys of their collect config's ``env``);
    datasets drawn differently cannot train one planner (the same road user would look two ways)."""
    drawn = {str(d.root): {k: observation_value(k, d.manifest.get("config", {}).get("env", {}).get(k, v))
                           for k, v in DEFAULT_OBSERVATION.items()} for d in parts}
    for key in DEFAULT_OBSERVATION:
        if len({o[key] for o in drawn.values()}) > 1:
            raise ConfigError(f"the datasets draw their rasters with different env.{key} ("
                              + ", ".join(f"{r}: {format_observation(o[key])}" for r, o in drawn.items())
                              + f"); collect them with one value (pass data_overrides=['env.{key}=...'] to imitate "
                              "so that its DAgger rounds match)")
    return next(iter(drawn.values()))


def imitate(cfg: ImitateConfig, out: Path | None = None, data: Path | str | None = None,
            resume: Path | str | None = None) -> dict:
    """Train a planner by imitation; see the module docstring. Returns the run summary.

    With ``dagger.rounds = R > 0`` the main training runs in ``RUN/round_0``; round ``r`` collects
    ``RUN/dagger_r`` with ``round_{r-1}/best.pt`` driving and trains from that checkpoint on every dataset so
    far, the last round in ``RUN`` itself (so ``RUN/best.pt`` is the final planner). ``--resume`` skips
    finished rounds (those with a ``summary.json``) and continues the interrupted one.
    """
    if data is not None:
        cfg = replace(cfg, data_dir=str(data))
    if resume is not None:
        out = Path(resume)
        cfg = resumed_config(cfg, out)
    out = Path(out) if out is not None else _default_out()
    if cfg.data_dir and not (Path(cfg.data_dir) / MANIFEST).is_file():
        raise ConfigError(f"data_dir={cfg.data_dir!r} (--data) is not a dataset folder (no {MANIFEST} there)")
    for i, extra in enumerate(cfg.extra_data):
        if not (Path(extra) / MANIFEST).is_file():
            raise ConfigError(f"extra_data[{i}]={extra!r} is not a dataset folder (no {MANIFEST} there)")
    init: Path | None = Path(cfg.init) if cfg.init else None
    if init is not None and not init.is_file():
        raise ConfigError(f"init={cfg.init!r}: no such checkpoint file (a planner's best.pt or last.pt)")
    check_out_dir(out, "--resume" if resume is not None else "--out")
    check_run_config(cfg)
    main = init_distributed(_device(cfg.device)).main  # joined before collecting: the ranks wait for rank 0
    if main:  # first of all, so that a run killed in its collection resumes with its own config
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.yaml").write_text(to_yaml(cfg))
    t_run = time.perf_counter()
    timing: dict[str, Any] = {}
    with _phase(timing if not cfg.data_dir else {}, "collect_s"):  # recorded only when the data is collected here
        roots = [_ensure_data(cfg, out, main), *(Path(x) for x in cfg.extra_data)]
    rounds = cfg.dagger.rounds
    timing.update({"fit_s": [None] * (rounds + 1), "dagger_collect_s": [None] * rounds})
    if rounds == 0:
        with _phase(timing["fit_s"], 0):
            summary = _fit(cfg, out, roots, resume is not None and (out / "last.pt").is_file(), init=init)
        return _finish(summary, timing, t_run, out, main)
    summary: dict = {}
    for r in range(rounds + 1):
        rdir = out if r == rounds else out / f"round_{r}"
        if r > 0:
            with _phase(timing["dagger_collect_s"], r - 1):
                roots.append(_dagger_data(cfg, out, r, init, main))
        if r < rounds and (rdir / "summary.json").is_file():
            init = rdir / "best.pt"  # a finished round of a resumed run
            continue
        rcfg = cfg if r == 0 else _round_config(cfg)
        with _phase(timing["fit_s"], r):
            summary = _fit(rcfg, rdir, roots, resume is not None and (rdir / "last.pt").is_file(), init=init,
                           final=r == rounds, replay=cfg.dagger.replay if r > 0 else 1.0)
        init = rdir / "best.pt"
    summary["dagger"] = {"rounds": rounds, "datasets": [str(p) for p in roots]}
    return _finish(summary, timing, t_run, out, main)


@contextmanager
def _phase(timing: dict | list, key: str | int) -> Iterator[None]:
    """Record the wall time [s] of the ``with`` body in ``timing[key]`` (not when it raises)."""
    t = time.perf_counter()
    yield
    timing[key] = time.perf_counter() - t


def _finish(summary: dict, timing: dict[str, Any], t_run: float, out: Path, main: bool) -> dict:
    """Add the run's wall-time breakdown to ``summary`` (``timing``: the expert collection ``collect_s`` when this
    call collected it, each training's ``fit_s`` (validation, checkpoints and, for the last, the specialisation report
    and the closing evaluation included; ``eval.wall_s`` is that evaluation alone), each DAgger round's
    ``dagger_collect_s``, ``total_s``; the training of a round a resumed run found finished is ``None``; the time
    of a phase is what this call spent on it, so a resumed run's is only its own part), print it and write
    ``RUN/summary.json``. Issue 5 times the recipe from nothing: this says where the time went."""
    timing["total_s"] = time.perf_counter() - t_run
    summary["timing"] = timing
    if main:
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
        print(timing_line(timing, summary.get("eval", {}).get("wall_s")))
    return summary


def timing_line(timing: Mapping[str, Any], eval_s: float | None = None) -> str:
    """One line: the run's wall time and its phases (``_finish``), e.g. for the console at the end of a run."""
    def sec(x: float | None) -> str:
        return "skipped" if x is None else f"{x:.0f} s"

    parts = [f"collection {sec(timing['collect_s'])}"] if "collect_s" in timing else []
    for r, fit in enumerate(timing["fit_s"]):
        if r > 0:
            parts.append(f"DAgger {r} collection {sec(timing['dagger_collect_s'][r - 1])}")
        name = "training" if len(timing["fit_s"]) == 1 else "behaviour cloning" if r == 0 else f"round {r}"
        parts.append(f"{name} {sec(fit)}")
    if eval_s is not None:
        parts.append(f"closing evaluation {eval_s:.0f} s (in the last)")
    return f"imitate: {timing['total_s'] / 60:.1f} min in all: " + ", ".join(parts)


def _round_config(cfg: ImitateConfig) -> ImitateConfig:
    """A DAgger round's training: ``dagger.epochs`` at ``optim.lr * dagger.lr_scale``, the loss with
    ``dagger.start_weight`` where given, no stage 2."""
    optim = replace(cfg.optim, lr=cfg.optim.lr * cfg.dagger.lr_scale,
                                warmup_steps=min(cfg.optim.warmup_steps, 50))
    loss = cfg.loss if cfg.dagger.start_weight is None else replace(cfg.loss, start_weight=cfg.dagger.start_weight)
    return replace(cfg, epochs=cfg.dagger.epochs, max_steps=0, optim=optim, loss=loss,
                               stage2=StageTwoConfig(epochs=0))


def _dagger_data(cfg: ImitateConfig, out: Path, r: int, driver: Path, main: bool) -> Path:
    """Round ``r``'s dataset: the expert dataset's config, ``driver`` at the wheel, no DART perturbation."""
    root = out / f"dagger_{r}"
    if main:
        from d2p_rl.imitation.collect import CollectConfig, collect

        ccfg = load_config(CollectConfig, "collect", cfg.data, [
            *cfg.data_overrides, f"episodes={cfg.dagger.episodes}", f"seed={cfg.dagger.seed + r}",
            f"driver={driver}", f"driver_mix={cfg.dagger.mix}", "labels=plan", "perturb.prob=0.0",
            f"driver_rsu_dropout={cfg.dagger.rsu_dropout}",
            *(f"driver_ensemble.{k}={v}" for k, v in asdict(cfg.dagger.ensemble).items())])
        collect(ccfg, out=root, resume=(root / "manifest.json").is_file(), resume_hint=_resume_hint(out))
    if dist.is_initialized():
        dist.barrier()
    return root


def _fit(cfg: ImitateConfig, out: Path, roots: list[Path], resume: bool, init: Path | None = None,
         final: bool = True, replay: float = 1.0) -> dict:
    """One training run into ``out`` on the datasets ``roots`` (trained as one); ``init`` warm-starts the
    weights and K-means centres from a checkpoint; ``final`` (``out`` is the run folder, whose config.yaml
    :func:`imitate` wrote) adds the specialisation report and the closed-loop evaluation, otherwise ``out`` is a
    DAgger round's folder and gets the round's config.yaml; ``replay`` < 1 trains each epoch on all of the last
    root's samples and that share of the others' (:func:`epoch_train_indices`)."""
    device = _device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    ddp = init_distributed(device)
    if ddp.world > 1 and cfg.batch_size % ddp.world:
        raise ConfigError(f"batch_size={cfg.batch_size} must be divisible by the {ddp.world} DDP processes")
    if ddp.main:
        out.mkdir(parents=True, exist_ok=True)
        if not final:
            (out / "config.yaml").write_text(to_yaml(cfg))
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)

    # data -------------------------------------------------------------------------------------------
    parts = [ExpertDataset(r, min_future=cfg.min_future) for r in roots]
    dataset = parts[0] if len(parts) == 1 else ConcatExpertDataset(parts)
    if dataset.follower_version != FOLLOWER_VERSION and ddp.main:
        warnings.warn(f"{roots[0]} was collected with follower version {dataset.follower_version}; this code "
                      f"drives with version {FOLLOWER_VERSION}, so the planner learns plans for another follower "
                      "than the one its closed-loop evaluation uses (collect the data again to match)", stacklevel=2)
    if len(dataset) == 0:
        raise ConfigError(f"dataset {', '.join(str(r) for r in roots)} has no usable samples "
                          f"(min_future={cfg.min_future})")
    observation = dataset_observation(parts)
    scenario_weight = scenario_weight_table(cfg.loss.scenario_weights, dataset.scenario_names)
    with_contrast = [bool(d.manifest.get("config", {}).get("contrast")) for d in parts]  # collect contrast=...
    contrast = any(with_contrast)
    if cfg.loss.contrast_weight != 1.0 and not contrast:
        raise ConfigError(f"loss.contrast_weight={cfg.loss.contrast_weight} needs data collected with a "
                          f"contrast policy (collect contrast=expert_ego); {', '.join(str(r) for r in roots)} has "
                          "none (set loss.contrast_weight=1 or collect with contrast)")
    if cfg.loss.label_without_rsu == "contrast":
        lacking = [str(d.root) for d, has in zip(parts, with_contrast)
                   if not has or "contrast_waypoints" not in d.manifest.get("schema", {}).get("frames", {})]
        if lacking:
            raise ConfigError(f"loss.label_without_rsu=contrast needs the contrast policy's plans in every dataset "
                              f"(collect contrast=expert_ego, since session 26); {', '.join(lacking)} lacks them "
                              "(set loss.label_without_rsu=expert or collect again with contrast)")
    critical_threshold = cfg.loss.contrast_threshold if contrast else None  # val/ade/rsu_critical when not None
    kinds = {str(d.root): d.manifest.get("config", {}).get("counterfactual", "") for d in parts}
    # datasets without a counterfactual read cf_valid = 0 and cf_gap = 0 (never erased, never weighted), so they
    # may join one with; two different kinds may not (cf_waypoints would mean two things)
    present = sorted(set(kinds.values()) - {""})
    counterfactual_kind = present[0] if present else ""
    for name, value, neutral in (("counterfactual_rate", cfg.counterfactual_rate, 0.0),
                                 ("loss.counterfactual_weight", cfg.loss.counterfactual_weight, 1.0)):
        if value != neutral and len(present) != 1:
            raise ConfigError(f"{name}={value} needs data collected with one counterfactual kind "
                              f"(collect counterfactual=vrus or vehicles); found "
                              f"{', '.join(f'{r}: {k or None}' for r, k in kinds.items())} (set {name}={neutral:g} "
                              "or collect again with counterfactual)")
    train_idx, val_idx = split_by_route(dataset, cfg.val_fraction, cfg.seed)
    train_idx = np.asarray(train_idx)
    new_start = int(dataset.starts[-2]) if isinstance(dataset, ConcatExpertDataset) else 0
    epoch_size = len(epoch_train_indices(train_idx, new_start, replay, cfg.seed, 0))
    if cfg.in_memory:
        dataset.load_into_memory()

    # model, clusters, optimiser ----------------------------------------------------------------------
    mcfg = planner_config(cfg)  # imitate checked it fits the training options (check_run_config)
    planner = build_planner(mcfg).to(device)
    start_step, start_epoch, stage, best_ade = 0, 0, 1, math.inf
    ckpt = load_checkpoint(out / "last.pt") if resume else None
    if ckpt is not None:
        load_state_strict(planner, ckpt["model"], what=str(out / "last.pt"))
        centres, scale = ckpt["kmeans_centres"], ckpt["kmeans_scale"]
        start_step, start_epoch, stage, best_ade = ckpt["step"], ckpt["epoch"], ckpt["stage"], ckpt["best_ade"]
    elif init is not None:  # `init`, or a DAgger round: the previous round's weights and maneuver clusters
        start = load_checkpoint(init)
        load_state_strict(planner, start["model"], what=str(init))
        centres, scale = start["kmeans_centres"], start["kmeans_scale"]
    else:
        feats = dataset.column("curvature", train_idx).astype(np.float64)
        c, s = fit_maneuver_clusters(feats, cfg.loss.n_clusters, cfg.seed)
        centres, scale = torch.from_numpy(c), torch.from_numpy(s)
    top_k = {"ego": mcfg.ego_tokenizer.ffn.top_k, "road": mcfg.road_tokenizer.ffn.top_k}
    n_experts = max(mcfg.ego_tokenizer.ffn.n_experts, mcfg.road_tokenizer.ffn.n_experts)
    precision = resolve_precision(cfg.precision, device)
    objective = Objective(planner, cfg.loss, centres, scale, top_k, precision, scenario_weight,
                          cfg.shadow, counterfactual_kind if cfg.counterfactual_rate > 0 else "").to(device)
    model: nn.Module = objective
    if ddp.world > 1:
        model = nn.parallel.DistributedDataParallel(objective, device_ids=[device.index] if device.type == "cuda"
                                                    else None, find_unused_parameters=True)

    batches_per_epoch = len(epoch_batches(epoch_size, cfg.batch_size, cfg.seed, 0))
    total_epochs = cfg.epochs + cfg.stage2.epochs
    planned = total_epochs * batches_per_epoch
    total_steps = min(planned, cfg.max_steps) if cfg.max_steps else planned

    def stage_of(epoch: int) -> int:
        return 1 if epoch < cfg.epochs else 2

    def optimizer_for(stage_: int):
        if stage_ == 2 and cfg.stage2.freeze_encoders:
            for p in planner.param_groups()["encoder"]:
                p.requires_grad_(False)
        lr = cfg.optim.lr * (cfg.stage2.lr_scale if stage_ == 2 else 1.0)
        steps = (cfg.epochs if stage_ == 1 else cfg.stage2.epochs) * batches_per_epoch
        return make_optimizer(list(planner.parameters()), cfg.optim, lr, steps)

    ema = WeightAverage(planner, cfg.ema) if cfg.ema > 0 else None
    if ema is not None and ckpt is not None:
        if "ema" not in ckpt:
            raise CheckpointError(f"--resume {out}: ema={cfg.ema} but last.pt holds no weight average (the run "
                                  "was started without ema)")
        ema.load_state_dict(ckpt["ema"])
    stage = stage_of(start_epoch) if ckpt is not None else 1
    opt, sched = optimizer_for(stage)
    if ckpt is not None:
        if ckpt["stage"] == stage:
            opt.load_state_dict(ckpt["optimizer"])
            sched.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        np.random.set_state(ckpt["rng"]["numpy"])

    log = MetricsLog(out, ddp.main)
    log.truncate(start_step)
    local_bs = cfg.batch_size // ddp.world
    step, epoch = start_step, start_epoch
    t_start = time.perf_counter()
    samples_seen = 0

    def save(name: str) -> None:
        if ddp.main:
            save_checkpoint(out / name, build_checkpoint(planner, mcfg, cfg, opt, sched, step, epoch, stage, best_ade,
                                                         centres, scale, dataset.scenario_names, ema,
                                                         averaged=name == "best.pt", observation=observation))

    def validate_keeping_best(into: MetricsLog | None) -> dict:
        """Validate the weights that drive (the moving average, if any), log to ``into``, keep a better best.pt."""
        nonlocal best_ade
        with ema.applied() if ema is not None else nullcontext():
            val = _validate_and_keep_best(planner, dataset, val_idx, cfg, device, n_experts, centres, scale, step,
                                          into, ddp, critical_threshold)
        if val and val["val/ade"] < best_ade:
            best_ade = val["val/ade"]
            save("best.pt")
        return val

    bar = tqdm(total=total_steps, initial=start_step, desc="imitate", unit="step", disable=not ddp.main)
    last_val: dict[str, Any] = {}
    stop = StopRequest().install()  # SIGINT / SIGTERM: finish the step, write last.pt, stop (d2p_rl/signals.py)

    def halt() -> None:
        raise Interrupted(f"stopped by {stop.name or 'another rank'} after step {step}; {out / 'last.pt'} holds it: "
                          "continue the run with --resume")

    try:
        while epoch < total_epochs and step < total_steps:
            if stage_of(epoch) != stage:
                stage = stage_of(epoch)
                opt, sched = optimizer_for(stage)
            epoch_idx = epoch_train_indices(train_idx, new_start, replay, cfg.seed, epoch)
            batches = epoch_batches(len(epoch_idx), cfg.batch_size, cfg.seed, epoch)
            first = max(0, step - epoch * batches_per_epoch)  # > 0 when resuming inside an epoch
            todo = batches[first:first + total_steps - step]
            rank_slice = slice(ddp.rank * local_bs, (ddp.rank + 1) * local_bs) if ddp.world > 1 else slice(None)
            loader = batch_loader(dataset, [epoch_idx[b[rank_slice]] for b in todo], cfg.num_workers)
            for b, cpu_batch in zip(todo, loader):
                batch = to_device(cpu_batch, device)
                lam = lambda_router(step, cfg.loss.lambda_router, cfg.loss.router_anneal_steps)
                drop = _local_draw(len(b), cfg.rsu_dropout, cfg.seed, step, RSU_DROPOUT_STREAM, rank_slice)
                blind = _local_draw(len(b), cfg.ego_blackout, cfg.seed, step, EGO_BLACKOUT_STREAM, rank_slice)
                no_speed = _local_draw(len(b), cfg.speed_dropout, cfg.seed, step, SPEED_DROPOUT_STREAM, rank_slice)
                shade = _local_draw(len(b), cfg.shadow.p, cfg.seed, step, EGO_SHADOW_STREAM, rank_slice, augment_pick)
                erase = _local_draw(len(b), cfg.counterfactual_rate, cfg.seed, step, COUNTERFACTUAL_STREAM, rank_slice)
                loss, parts, pout = model(batch, lam, drop, blind, no_speed, shade, erase)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = (torch.nn.utils.clip_grad_norm_(planner.parameters(), cfg.optim.grad_clip, foreach=True)
                             if cfg.optim.grad_clip > 0 else torch.tensor(0.0))
                opt.step()
                sched.step()
                if ema is not None:
                    ema.update(step)
                step += 1
                samples_seen += len(b)
                sps = samples_seen / max(time.perf_counter() - t_start, 1e-9)
                bar.update()
                bar.set_postfix(loss=f"{loss.item():.3f}", l1=f"{float(parts['train/l1']):.3f}", sps=f"{sps:.0f}")
                if step % cfg.log_every == 0 or step == total_steps:
                    metrics = {k: float(v) for k, v in parts.items()}
                    metrics.update({"train/loss": loss.item(), "train/lr": sched.get_last_lr()[0],
                                    "train/lambda_router": lam, "train/grad_norm": float(grad_norm),
                                    "charts/samples_per_s": sps, "charts/epoch": epoch, "charts/stage": stage})
                    metrics.update(router_stats(pout.expert_indices, pout.router_logits))
                    log.log(step, metrics)
                stopping = _any_rank(stop.pending, device)
                if stopping or step % cfg.checkpoint_every == 0:
                    save("last.pt")
                if stopping:
                    halt()
            if step - epoch * batches_per_epoch >= batches_per_epoch:
                epoch += 1  # the epoch is complete
            if step - (epoch - 1) * batches_per_epoch == batches_per_epoch or step >= total_steps:
                last_val = validate_keeping_best(log)
                save("last.pt")
        if _any_rank(stop.pending, device):  # a signal during the last validation: last.pt is written, stop here
            halt()
        if ddp.main and not last_val and step == start_step > 0:
            # resumed with no step left (stopped in its closing report or evaluation): validate the final weights
            # again (the numbers of the validation that ended the training, logged already) for the summary and
            # the report, and keep them as best.pt if the run was killed before it did
            last_val = validate_keeping_best(None)
    finally:
        stop.restore()
        bar.close()
        log.close()

    summary = {"out": str(out), "steps": step, "epochs": epoch, "train_samples": len(train_idx),
               "epoch_samples": epoch_size,
               "val_samples": len(val_idx), "best_val_ade": best_ade,
               "precision": precision,
               "wall_s": time.perf_counter() - t_start,
               "train_samples_per_s": samples_seen / max(time.perf_counter() - t_start, 1e-9)}
    if ddp.main:
        summary.update({k: v for k, v in last_val.items() if k.startswith("val/")})
        if final and (out / "best.pt").is_file():
            summary["specialisation"] = specialisation_report(out, last_val, n_experts)
        if final and cfg.eval_benchmark and (out / "best.pt").is_file():
            summary["eval"] = closed_loop_eval(cfg, out / "best.pt", out / "eval", _resume_hint(out))
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    if dist.is_initialized():
        dist.barrier()
    return summary


def _validate_and_keep_best(planner, dataset, val_idx, cfg, device, n_experts, centres, scale, step,
                            log: MetricsLog | None, ddp: Dist, critical_threshold: float | None = None) -> dict:
    if not val_idx or not ddp.main:
        return {}
    res = validate(planner, dataset, val_idx, cfg.batch_size, device, cfg.val_batches, n_experts,
                   centres.to(device), scale.to(device), critical_threshold, cfg.loss.keyframe_speed,
                   cfg.val_response)
    if log is not None:  # None: the step's validation is logged already (a resumed run's last)
        log.log(step, {k: v for k, v in res.items() if k != "activation"})
    response = "".join(f", {k.removeprefix('val/response/')} response {v:.3f} m" for k, v in res.items()
                       if k.startswith("val/response/") and not k.endswith("_samples"))
    heads = "".join(f", {k.removeprefix('val/')} {v:.2f}" for k, v in res.items()
                    if k.startswith(("val/road_aux/", "val/ego_aux/")))  # the occupancy heads' recall / precision
    tqdm.write(f"step {step}: val ADE {res['val/ade']:.3f} m, FDE {res['val/fde']:.3f} m{response}{heads}")
    return {**res, "step": step}


def specialisation_report(out: Path, val: dict, n_experts: int) -> dict:
    """Per tokenizer: expert loads on validation, router entropy, collapse check, and the maneuver-cluster
    x top-3-experts table (the paper's expert-activation figure), printed and saved as JSON and PNG."""
    report: dict[str, Any] = {}
    activation = val.get("activation", {})
    for name, counts in activation.items():
        counts_np = np.asarray(counts, dtype=np.float64)  # (K, E)
        load = counts_np.sum(0) / max(counts_np.sum(), 1)
        top3 = [[int(e) for e in np.argsort(-row)[:3]] if row.sum() else [] for row in counts_np]
        report[name] = {"load": load.tolist(), "entropy": val.get(f"val_moe/{name}/entropy"),
                        "collapsed": bool(load.min() < 0.05), "cluster_top3": top3, "counts": counts}
        print(f"[{name} tokenizer] expert load on validation: " + " ".join(f"{x:.2f}" for x in load)
              + f" | entropy {val.get(f'val_moe/{name}/entropy', float('nan')):.3f} nats"
              + (" | COLLAPSED (an expert < 5%)" if load.min() < 0.05 else ""))
        for c, t in enumerate(top3):
            print(f"   maneuver cluster {c}: top-3 experts {t}")
    (out / "expert_activation.json").write_text(json.dumps(report, indent=2))
    if activation:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(activation), figsize=(4.5 * len(activation), 3.6), squeeze=False)
        for ax, (name, counts) in zip(axes[0], activation.items()):
            c = np.asarray(counts, dtype=np.float64)
            frac = c / np.maximum(c.sum(1, keepdims=True), 1)
            ax.imshow(frac, cmap="viridis", aspect="auto")
            for k, row in enumerate(report[name]["cluster_top3"]):
                for e in row:
                    ax.text(e, k, "\u2713", ha="center", va="center", color="white")
            ax.set_title(f"{name} tokenizer: expert activation")
            ax.set_xlabel("expert")
            ax.set_ylabel("maneuver cluster")
            ax.set_xticks(range(n_experts))
        fig.tight_layout()
        fig.savefig(out / "expert_activation.png", dpi=100)
        plt.close(fig)
    return report


def closing_eval_config(cfg: ImitateConfig):  # -> EvalConfig (imported lazily: evaluate imports the env stack)
    """The closing evaluation's config: ``cfg.eval_config`` with ``cfg.eval_benchmark`` and ``cfg.eval_workers``."""
    from d2p_rl.evaluate import EvalConfig

    return load_config(EvalConfig, "evaluate", cfg.eval_config,
                       [f"benchmark={cfg.eval_benchmark}", f"workers={cfg.eval_workers}"])


def check_model_fits(cfg: ImitateConfig, mcfg: PlannerConfig) -> None:
    """The training options that need a part of the model: the ego-hiding augmentations need a road stream, the
    router supervision one maneuver cluster per expert."""
    for name, p in (("ego_blackout", cfg.ego_blackout), ("shadow.p", cfg.shadow.p)):  # they hide from the ego
        if p > 0 and mcfg.fusion == "none":
            raise ConfigError(f"{name}={p} hides road users the road stream would show, but the model "
                              f"({' + '.join(cfg.model)}) has fusion='none' (no road stream); set {name}=0")
    for name in ("ego_tokenizer", "road_tokenizer"):
        ffn = getattr(mcfg, name).ffn
        if ffn.kind == "moe" and ffn.n_experts != cfg.loss.n_clusters and cfg.loss.router_anneal_steps > 0:
            raise ConfigError(f"loss.n_clusters={cfg.loss.n_clusters} must equal {name}.ffn.n_experts="
                              f"{ffn.n_experts}: each maneuver cluster supervises one expert")


def check_run_config(cfg: ImitateConfig) -> None:
    """Resolve, before any work, what the run reads only later: the model configs and overrides (read when the
    training starts, after the data collection), the dataset config when the run collects (or DAgger rounds
    collect) with it, and the closing evaluation's config and benchmark (read after the whole training). A wrong
    name then fails at once with the message naming it, not after half an hour."""
    check_model_fits(cfg, planner_config(cfg))
    if not cfg.data_dir or cfg.dagger.rounds > 0:
        from d2p_rl.imitation.collect import CollectConfig

        load_config(CollectConfig, "collect", cfg.data, cfg.data_overrides)
    if cfg.eval_benchmark:
        from d2p_rl.evaluate import load_benchmark

        load_benchmark(closing_eval_config(cfg).benchmark)


def closed_loop_eval(cfg: ImitateConfig, checkpoint: Path, out: Path, resume_hint: str | None = None) -> dict:
    """Evaluate ``checkpoint`` in closed loop on ``cfg.eval_benchmark``; the summary lands in ``out``.

    SIGINT / SIGTERM stop it after the episodes under way, which ``out/routes.jsonl`` keeps (``resume_hint`` says
    how to go on); called again on the same ``out`` it finishes that evaluation
    (:func:`~d2p_rl.evaluate.evaluate_into`)."""
    from d2p_rl.evaluate import evaluate_into

    with StopRequest() as stop:
        s = evaluate_into(closing_eval_config(cfg), checkpoint, out, f"checkpoint {checkpoint.name}", stop, resume_hint)
    return {k: s[k] for k in ("ds", "rc", "is", "n_routes", "n_failed", "wall_s")}  # wall_s: evaluate's own clock
