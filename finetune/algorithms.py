"""On-policy algorithms behind ``d2p-rl finetune --algo NAME``: a registry and PPO.

The training loop (:func:`d2p_rl.finetune.train.finetune`) only knows :class:`OnPolicyAlgorithm`: it
builds the algorithm from :data:`ALGORITHMS` with an :class:`AlgoContext` (actor, critic, the planner
split, the frozen reference split), hands it every collected batch (``update``) and checkpoints it
(``state_dict`` / ``load_state_dict``). A new on-policy algorithm is a subclass registered with
:func:`register_algorithm` plus its config dataclass as a field of ``FinetuneConfig`` named by
``config_field``; the loop does not change.

PPO (:class:`PPO`) uses torchrl's ``ClipPPOLoss`` with the vehicle group's keys (``advantage``,
``value_target``, ``action_log_prob``, ``state_value`` under ``"vehicle"``) and ``loss_mask_key =
("vehicle", "mask")``, so steps of vehicles whose route already ended (the env ignores their actions)
contribute nothing to the policy, value or entropy terms; GAE (torchrl, per group keys) computes the
advantages; an optional anchor keeps the waypoints near the imitation policy's (``anchor = "l1"``: mean
per-waypoint L1 distance in metres, or ``"kl"``: KL(pi || N(ref, init_std)) per vehicle).
Diagnostics (approx KL, clip fraction, entropy, explained variance) are masked the same way; torchrl's
own ``kl_approx`` / ``clip_fraction`` / ``explained_variance`` outputs average over departed agents too.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from d2p_rl.finetune.features import GROUP, PlannerSplit
from d2p_rl.finetune.modules import ACTION_KEY, LOG_PROB_KEY, VALUE_KEY, waypoint_net

ADVANTAGE_KEY = (GROUP, "advantage")
VALUE_TARGET_KEY = (GROUP, "value_target")
MASK_KEY = (GROUP, "mask")
REF_LOC_KEY = (GROUP, "ref_loc")


@dataclass
class AlgoContext:
    """What an algorithm is built from.

    - ``actor``: the vehicle ``ProbabilisticActor`` (the collector runs it, with the scripted RSU).
    - ``critic``: the vehicle value network (``("vehicle", "state_value")``).
    - ``split``: the planner split whose head the actor runs (trainable: decoder + routers).
    - ``reference``: a frozen copy of the imitation planner's split (anchor target), or None.
    - ``policy_params``: the trainable planner parameters (decoder + routers), requires_grad True.
    - ``init_std``: the initial waypoint std [m] (the anchor's reference std).
    """

    actor: ProbabilisticActor
    critic: TensorDictModule
    split: PlannerSplit
    reference: PlannerSplit | None
    policy_params: list[nn.Parameter]
    init_std: float


class OnPolicyAlgorithm(ABC):
    """Interface of an algorithm for the fine-tuning loop (see the module docstring)."""

    name: ClassVar[str]
    config_field: ClassVar[str]

    def __init__(self, cfg: Any, ctx: AlgoContext) -> None:
        self.cfg, self.ctx = cfg, ctx

    @abstractmethod
    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, float]:
        """Learn from one collected batch (shape [..., T], time last); return namespaced scalar metrics."""

    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume (optimiser state, critic, log-std, reference weights)."""

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Every parameter the optimiser updates (planner decoder + routers, log-std, critic)."""
        net = waypoint_net(self.ctx.actor)
        extra = [net.log_std] if net.log_std.requires_grad else []
        return [*self.ctx.policy_params, *extra, *self.ctx.critic.parameters()]


ALGORITHMS: dict[str, type[OnPolicyAlgorithm]] = {}
"""``--algo`` name -> algorithm class."""


def register_algorithm(name: str) -> Callable[[type[OnPolicyAlgorithm]], type[OnPolicyAlgorithm]]:
    """Class decorator adding an algorithm to :data:`ALGORITHMS` under ``name``."""

    def deco(cls: type[OnPolicyAlgorithm]) -> type[OnPolicyAlgorithm]:
        if name in ALGORITHMS:
            raise ValueError(f"algorithm {name!r} is already registered")
        cls.name = name
        ALGORITHMS[name] = cls
        return cls

    return deco


def build_algorithm(name: str, cfg: Any, ctx: AlgoContext) -> OnPolicyAlgorithm:
    """Instantiate the algorithm ``name`` with its config section ``cfg.<config_field>``."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algo {name!r}; available: {', '.join(sorted(ALGORITHMS))}")
    cls = ALGORITHMS[name]
    return cls(getattr(cfg, cls.config_field), ctx)


# --------------------------------------------------------------------------------------------------------
# masked statistics


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over the True entries of ``mask`` (broadcast on x's trailing singleton dims)."""
    while mask.ndim < x.ndim:
        mask = mask.unsqueeze(-1)
    m = mask.expand_as(x).to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def masked_standardize(x: torch.Tensor, mask: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(x - mean) / std over the masked entries; masked-out entries become 0."""
    mean = masked_mean(x, mask)
    std = masked_mean((x - mean) ** 2, mask).sqrt()
    m = mask
    while m.ndim < x.ndim:
        m = m.unsqueeze(-1)
    return torch.where(m, (x - mean) / (std + eps), torch.zeros_like(x))


def explained_variance(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    """1 - Var(target - pred) / Var(target) over the masked entries (CleanRL's diagnostic); nan if Var = 0."""
    t, p = target[mask.bool()], pred[mask.bool()]
    var = t.var(unbiased=False) if t.numel() else torch.tensor(0.0)
    if var <= 0:
        return float("nan")
    return float(1.0 - (t - p).var(unbiased=False) / var)


def anchor_loss(kind: str, loc: torch.Tensor, scale: torch.Tensor, ref_loc: torch.Tensor, ref_std: float,
                mask: torch.Tensor) -> torch.Tensor:
    """Penalty toward the imitation waypoints, averaged over live vehicles (``mask``).

    ``l1``: mean over waypoints of |dx| + |dy| [m]. ``kl``: KL(N(loc, scale) || N(ref_loc, ref_std)) summed
    over the 20 coordinates [nats]. ``none``: 0.
    """
    if kind == "none":
        return loc.new_zeros(())
    if kind == "l1":
        per_agent = (loc - ref_loc).abs().sum(-1).mean(-1)  # (..., n)
    elif kind == "kl":
        var, ref_var = scale ** 2, ref_std ** 2
        kl = torch.log(ref_std / scale) + (var + (loc - ref_loc) ** 2) / (2 * ref_var) - 0.5
        per_agent = kl.sum((-1, -2))
    else:
        raise ValueError(f"anchor {kind!r}; choose one of: none, l1, kl")
    return masked_mean(per_agent, mask)


# --------------------------------------------------------------------------------------------------------
# PPO


@register_algorithm("ppo")
class PPO(OnPolicyAlgorithm):
    """Clipped PPO over the vehicle group (torchrl ``ClipPPOLoss`` + GAE); see the module docstring."""

    config_field = "ppo"

    def __init__(self, cfg: Any, ctx: AlgoContext) -> None:
        super().__init__(cfg, ctx)
        self.loss = ClipPPOLoss(
            actor_network=ctx.actor,
            critic_network=ctx.critic,
            clip_epsilon=cfg.clip_epsilon,
            entropy_bonus=True,
            entropy_coeff=cfg.entropy_coeff,
            critic_coeff=cfg.critic_coeff,
            loss_critic_type=cfg.loss_critic_type,
            normalize_advantage=False,  # done here, over live vehicles only
            functional=False,  # the optimiser updates the planner's own parameters
        )
        self.loss.set_keys(
            reward=(GROUP, "reward"),
            action=ACTION_KEY,
            sample_log_prob=LOG_PROB_KEY,
            value=VALUE_KEY,
            done=(GROUP, "done"),
            # A route's score is final when it ends, the time limit included: by default a truncated route is
            # terminal for the value too (its return is over; the critic sees the elapsed time).
            terminated=(GROUP, "terminated") if cfg.bootstrap_truncated else (GROUP, "done"),
            advantage=ADVANTAGE_KEY,
            value_target=VALUE_TARGET_KEY,
        )
        self.loss.loss_mask_key = MASK_KEY
        self.loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.lmbda)
        net = waypoint_net(ctx.actor)
        groups = [{"params": ctx.policy_params, "lr": cfg.lr, "name": "policy"}]
        if net.log_std.requires_grad:
            groups.append({"params": [net.log_std], "lr": cfg.std_lr, "name": "log_std"})
        groups.append({"params": list(ctx.critic.parameters()), "lr": cfg.critic_lr, "name": "critic"})
        self.optimizer = torch.optim.Adam(groups, eps=1e-5)
        self.generator = torch.Generator().manual_seed(cfg.seed)

    # -- helpers ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """GAE with the vehicle group's keys (writes ``state_value``, ``advantage``, ``value_target`` under
        ``"vehicle"``) and the reference waypoints for the anchor; returns the batch flattened to [N]."""
        self.loss.value_estimator(batch)
        if self.ctx.reference is not None and self.cfg.anchor != "none":
            feats = batch.get((GROUP, "features"))
            ref = self.ctx.reference.head_from(dict(feats.items()))
            batch.set(REF_LOC_KEY, ref.waypoints)
        return batch.reshape(-1)

    def _policy_terms(self, sub: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The anchor loss (with grad) and masked PPO diagnostics of a minibatch."""
        mask = sub.get(MASK_KEY)
        dist = self.ctx.actor.get_dist(sub)
        new_lp = dist.log_prob(sub.get(ACTION_KEY))  # (M, n)
        with torch.no_grad():
            log_ratio = new_lp - sub.get(LOG_PROB_KEY)
            ratio = log_ratio.exp()
            stats = {
                "approx_kl": masked_mean((ratio - 1) - log_ratio, mask),
                "clipfrac": masked_mean(((ratio - 1).abs() > self.cfg.clip_epsilon).float(), mask),
                "entropy": masked_mean(dist.entropy(), mask),
            }
        if self.ctx.reference is None or self.cfg.anchor == "none":
            return new_lp.new_zeros(()), stats
        base = dist.base_dist
        anchor = anchor_loss(self.cfg.anchor, base.loc, base.scale, sub.get(REF_LOC_KEY), self.ctx.init_std, mask)
        return anchor, stats

    # -- the update -------------------------------------------------------------------------------------
    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, float]:
        cfg = self.cfg
        data = self.prepare(batch)
        mask = data.get(MASK_KEY)
        values_before = data.get(VALUE_KEY).clone()
        data.set(ADVANTAGE_KEY, masked_standardize(data.get(ADVANTAGE_KEY), mask) if cfg.normalize_advantage
                 else data.get(ADVANTAGE_KEY))
        warmup = iteration < cfg.critic_warmup
        policy_params = [p for g in self.optimizer.param_groups if g["name"] != "critic" for p in g["params"]]
        critic_params = list(self.ctx.critic.parameters())
        sums: dict[str, float] = {}
        n_mb = 0
        N = data.shape[0]
        mb = min(cfg.minibatch_size, N)
        stopped_early = 0.0
        for _ in range(cfg.epochs):
            perm = torch.randperm(N, generator=self.generator)
            for start in range(0, N - mb + 1, mb):
                sub = data[perm[start:start + mb]]
                if not sub.get(MASK_KEY).any():
                    continue
                out = self.loss(sub)
                anchor, stats = self._policy_terms(sub)
                policy_loss = out["loss_objective"] + out["loss_entropy"] + cfg.anchor_coeff * anchor
                loss = out["loss_critic"] + (0.0 if warmup else policy_loss)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                gn_pi = torch.nn.utils.clip_grad_norm_(policy_params, cfg.max_grad_norm)
                gn_v = torch.nn.utils.clip_grad_norm_(critic_params, cfg.max_grad_norm)
                if warmup:
                    for p in policy_params:
                        p.grad = None
                self.optimizer.step()
                parts = {"policy": out["loss_objective"], "value": out["loss_critic"], "anchor": anchor,
                         "grad_norm": gn_pi, "critic_grad_norm": gn_v, **stats}
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                n_mb += 1
                if cfg.target_kl > 0 and not warmup and float(stats["approx_kl"]) > cfg.target_kl:
                    stopped_early = 1.0  # the policy left the trust region: no more steps on this batch
                    break
            if stopped_early:
                break
        metrics = {f"losses/{k}": v / max(n_mb, 1) for k, v in sums.items()}
        metrics["losses/grad_norm"] = metrics.pop("losses/grad_norm", 0.0)
        metrics["losses/explained_variance"] = explained_variance(values_before, data.get(VALUE_TARGET_KEY), mask)
        metrics["losses/early_stop"] = stopped_early
        metrics["losses/critic_warmup"] = float(warmup)
        metrics["losses/minibatches"] = float(n_mb)
        log_std = waypoint_net(self.ctx.actor).log_std.detach()
        metrics["policy/log_std"] = float(log_std.mean())
        metrics["policy/std_m"] = float(log_std.exp().mean())
        for k in ("losses/policy", "losses/value", "losses/entropy", "losses/approx_kl", "losses/clipfrac"):
            metrics.setdefault(k, math.nan)
        return metrics

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "critic": self.ctx.critic.state_dict(),
                "log_std": waypoint_net(self.ctx.actor).log_std.detach().clone(),
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.ctx.critic.load_state_dict(state["critic"])
        with torch.no_grad():
            waypoint_net(self.ctx.actor).log_std.copy_(state["log_std"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
