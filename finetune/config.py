"""Typed configuration of ``d2p-rl finetune`` (OmegaConf structured dataclasses, validated in ``__post_init__``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from d2p_rl.config import check_choice, check_range
from d2p_rl.envs.config import ChannelConfig, EnvConfig


@dataclass
class PPOConfig:
    """Clipped PPO (torchrl ``ClipPPOLoss`` + GAE) over the vehicle group."""

    epochs: int = 4  # passes over each collected batch
    minibatch_size: int = 64  # [frames] per optimiser step (every frame holds all vehicles)
    clip_epsilon: float = 0.2
    gamma: float = 1.0  # undiscounted: the DS-delta rewards sum to DS / 100 only then; a discount also pays for
    # arriving early, which DS does not (with 0.99 PPO traded crashes for speed: results, session 6)
    lmbda: float = 0.95  # GAE lambda
    lr: float = 1e-5  # planner decoder + routers (Adam); the KL per step grows as (lr / init_std)^2
    std_lr: float = 3e-4  # the waypoint log-std
    critic_lr: float = 1e-3
    entropy_coeff: float = 0.0
    critic_coeff: float = 0.5
    loss_critic_type: str = "l2"
    normalize_advantage: bool = True  # over the live vehicles of the batch
    max_grad_norm: float = 1.0  # clipped separately for the policy and the critic parameters
    target_kl: float = 0.05  # stop an iteration's update at the first minibatch whose approx KL exceeds it (0 = off)
    init_std: float = 0.1  # [m] initial std of every waypoint coordinate. The follower reads a plan's speed as
    # progress along the vehicle's heading, so zero-mean noise averages out (with the older segment-length
    # reading, noise of std s turned a stop plan into a creep of ~8.9 s m/s, which forced s = 0.02 m)
    exploration: str = "held"  # held: noise redrawn every noise_hold steps; iid: fresh noise every policy step.
    # Held-out full DS, same start and config otherwise: held 71.73 -> 81.21 (best of 125 iterations, 60 min), iid
    # 71.73 -> 71.29 at iteration 60 (held there: 74.26); results, session 6
    noise_hold: int = 10  # [policy steps] (10 = 2 s) how long held noise lasts
    bootstrap_truncated: bool = False  # bootstrap V(next) at the 30 s time limit (False: the route's return ends)
    learn_std: bool = True
    anchor: str = "l1"  # penalty toward the imitation policy's waypoints: none, l1 or kl
    anchor_coeff: float = 0.1  # its weight (l1: per metre of mean per-waypoint L1 distance)
    critic_warmup: int = 1  # first iterations train the critic only (the critic starts from scratch)
    critic_hidden: int = 128
    critic_layers: int = 2
    seed: int = 0  # minibatch order

    def __post_init__(self) -> None:
        check_range("ppo.epochs", self.epochs, 1)
        check_range("ppo.seed", self.seed, 0, 2**32 - 1)
        check_range("ppo.minibatch_size", self.minibatch_size, 1)
        check_range("ppo.clip_epsilon", self.clip_epsilon, 0.0, 1.0)
        check_range("ppo.gamma", self.gamma, 0.0, 1.0)
        check_range("ppo.lmbda", self.lmbda, 0.0, 1.0)
        check_range("ppo.lr", self.lr, 0.0)
        check_range("ppo.std_lr", self.std_lr, 0.0)
        check_range("ppo.critic_lr", self.critic_lr, 0.0)
        check_range("ppo.entropy_coeff", self.entropy_coeff, 0.0)
        check_range("ppo.critic_coeff", self.critic_coeff, 0.0)
        check_choice("ppo.loss_critic_type", self.loss_critic_type, ["l1", "l2", "smooth_l1"])
        check_range("ppo.max_grad_norm", self.max_grad_norm, 0.0)
        check_range("ppo.target_kl", self.target_kl, 0.0)
        check_range("ppo.init_std", self.init_std, 0.01, 2.0)
        from d2p_rl.finetune.modules import EXPLORATION

        check_choice("ppo.exploration", self.exploration, sorted(EXPLORATION))
        check_range("ppo.noise_hold", self.noise_hold, 1)
        check_choice("ppo.anchor", self.anchor, ["none", "l1", "kl"])
        check_range("ppo.anchor_coeff", self.anchor_coeff, 0.0)
        check_range("ppo.critic_warmup", self.critic_warmup, 0)
        check_range("ppo.critic_hidden", self.critic_hidden, 1)
        check_range("ppo.critic_layers", self.critic_layers, 1)


@dataclass
class FinetuneConfig:
    """``d2p-rl finetune``: starting checkpoint, training env, collection, algorithm, evaluation, logging.

    Flags of the command (``--algo``, ``--checkpoint``, ``--workers``) override the fields of the same name.
    Training episodes reset with seeds drawn from ``[train_seed_start, train_seed_end)``, which must not
    contain any seed of the evaluation benchmark (held-out routes).
    """

    algo: str = "ppo"  # a name in d2p_rl.finetune.ALGORITHMS
    checkpoint: str = ""  # the imitation planner checkpoint to start from (--checkpoint)
    env: EnvConfig = field(default_factory=lambda: EnvConfig(scenario="any"))
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    train_seed_start: int = 0
    train_seed_end: int = 10000  # exclusive; the default benchmarks use seeds >= 10000
    frames_per_batch: int = 400  # env steps per iteration (all workers together)
    total_frames: int = 40000  # stop after this many env steps (0 = only max_minutes)
    max_minutes: float = 0.0  # stop after this wall time [min] (0 = only total_frames)
    workers: int = 1  # 1: Collector in this process; N > 1: MultiSyncCollector with N spawned workers
    threads: int = 1  # torch intra-op threads of this process (0 = torch's default; the update is small, and on a
    # shared CPU extra threads of this process and of the workers oversubscribe the cores, 10x slower here)
    worker_threads: int = 1  # torch threads of each env (worker) process
    seed: int = 0
    ppo: PPOConfig = field(default_factory=PPOConfig)
    eval_config: str = "default"  # configs/evaluate config of the periodic closed-loop evaluation
    eval_benchmark: str = "default"  # its benchmark ("" = no evaluation; best.pt is then the last)
    eval_workers: int = 2
    eval_every: int = 10  # [iterations] between evaluations (0 = only at the end)
    eval_at_start: bool = True  # evaluate the imitation policy first (the DS to beat)
    checkpoint_every: int = 1  # [iterations] last.pt

    def __post_init__(self) -> None:
        from d2p_rl.finetune.algorithms import ALGORITHMS

        check_choice("algo", self.algo, sorted(ALGORITHMS))
        check_range("train_seed_start", self.train_seed_start, 0)
        check_range("seed", self.seed, 0, 2**32 - 1)  # numpy's seed range
        if self.train_seed_end <= self.train_seed_start:
            raise ValueError(f"train_seed_end={self.train_seed_end} must exceed train_seed_start="
                             f"{self.train_seed_start}")
        check_range("frames_per_batch", self.frames_per_batch, 2)
        check_range("total_frames", self.total_frames, 0)
        check_range("max_minutes", self.max_minutes, 0.0)
        if self.total_frames == 0 and self.max_minutes == 0:
            raise ValueError("total_frames=0 and max_minutes=0: set at least one stopping criterion")
        check_range("workers", self.workers, 1, 64)
        if self.frames_per_batch % self.workers:
            raise ValueError(f"frames_per_batch={self.frames_per_batch} must be divisible by workers="
                             f"{self.workers} (each worker collects an equal share)")
        check_range("threads", self.threads, 0)
        check_range("worker_threads", self.worker_threads, 0)
        check_range("eval_workers", self.eval_workers, 1)
        check_range("eval_every", self.eval_every, 0)
        check_range("checkpoint_every", self.checkpoint_every, 1)
