"""Imitation losses and router statistics (the seed paper's Training Strategy section).

L = L_waypoint + lambda_router(t) * L_router + lambda_moe * L_balance, where

- ``L_waypoint`` is the (optionally per-step weighted) L1 between predicted and expert waypoints;
- ``L_router`` is trajectory-guided supervision: the K-means maneuver cluster of the sample's future
  path (fitted on curvature features of the training split) is the label of every token's router
  (hard: cross-entropy; soft: cross-entropy against a softmax over distances to the centres);
- ``L_balance`` is the Switch Transformer load-balance loss ``E * sum_i f_i * P_i`` with ``f_i`` the
  fraction of top-k assignments that go to expert ``i`` and ``P_i`` its mean gate probability: 1 for
  uniform routing, ``E / k`` when every token goes to the same ``k`` experts with equal gates;
- ``lambda_router(t) = lambda_0 * max(0, 1 - t / T_anneal)`` (curriculum annealing, lambda_0 = 0.03).

Router logits come from the planner (``PlannerOutput.router_logits``), so all of this lives outside
the MoE layer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F


def lambda_router(step: int, lambda_0: float, t_anneal: int) -> float:
    """``lambda_0 * max(0, 1 - step / t_anneal)``; ``t_anneal = 0`` switches supervision off."""
    if t_anneal <= 0:
        return 0.0
    return lambda_0 * max(0.0, 1.0 - step / t_anneal)


def _waypoint_weights(pred: torch.Tensor, mask: torch.Tensor | None,
                      step_weights: Sequence[float] | None) -> torch.Tensor:
    """(B, T) L1 weight of every waypoint of ``pred`` (B, ..., T, 2): valid (``mask`` (B, T)) times its step
    weight (``step_weights`` (T,), uniform when None)."""
    B, T = pred.shape[0], pred.shape[-2]
    w = pred.new_ones(T) if step_weights is None else pred.new_tensor(list(step_weights))
    if w.numel() != T:
        raise ValueError(f"loss.step_weights has {w.numel()} entries; the plan has {T} waypoints")
    m = pred.new_ones(B, T) if mask is None else mask.to(pred.dtype)
    return m * w  # (B, T)


def waypoint_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
                step_weights: Sequence[float] | None = None,
                sample_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Weighted mean L1 over (x, y) of valid waypoints; ``pred``/``target`` (B, T_f, 2), ``mask`` (B, T_f),
    ``step_weights`` (T_f,) per waypoint, ``sample_weights`` (B,) per sample (e.g. by scenario)."""
    err = (pred - target).abs().sum(-1)  # (B, T)
    weight = _waypoint_weights(pred, mask, step_weights)  # (B, T)
    if sample_weights is not None:
        weight = weight * sample_weights.to(pred.dtype)[:, None]  # (B, T)
    return (err * weight).sum() / weight.sum().clamp_min(1e-6) / 2.0


def multiple_choice_loss(modes: torch.Tensor, logits: torch.Tensor, target: torch.Tensor,
                         mask: torch.Tensor | None = None, step_weights: Sequence[float] | None = None,
                         sample_weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor,
                                                                              torch.Tensor]:
    """Winner-takes-all imitation of K candidate plans (multiple-choice learning; MultiPath, Chai et al. 2019).

    ``modes`` (B, K, T_f, 2), ``logits`` (B, K), ``target`` (B, T_f, 2), ``mask`` (B, T_f). Every sample's
    best mode is the one nearest the label (mean L1 over its valid, step-weighted waypoints); only that one is
    regressed, so each mode keeps one way of acting (go, yield) instead of their average, and the scores learn
    to pick it (cross-entropy against the best mode). Returns the :func:`waypoint_l1` of the best modes, the
    ``sample_weights``-weighted mean cross-entropy and the best mode indices (B,).
    """
    B = modes.shape[0]
    err = (modes - target[:, None]).abs().sum(-1)  # (B, K, T)
    weight = _waypoint_weights(modes, mask, step_weights)[:, None]  # (B, 1, T)
    per_mode = (err * weight).sum(-1) / weight.sum(-1).clamp_min(1e-6)  # (B, K)
    best = per_mode.detach().argmin(-1)  # (B,)
    chosen = modes[torch.arange(B, device=modes.device), best]  # (B, T, 2)
    l1 = waypoint_l1(chosen, target, mask, step_weights, sample_weights)
    ce = F.cross_entropy(logits.float(), best, reduction="none")  # (B,)
    sw = ce.new_ones(B) if sample_weights is None else sample_weights.to(ce.dtype)
    return l1, (ce * sw).sum() / sw.sum().clamp_min(1e-6), best


def rsu_critical(contrast_gap: torch.Tensor, rsu_valid: torch.Tensor, threshold: float) -> torch.Tensor:
    """(B,) bool: the samples where the RSU matters, i.e. the contrast policy's plan is at least ``threshold``
    [m] from the label (``contrast_gap`` (B,)) and the RSU message is valid (``rsu_valid`` (B, 1))."""
    return (contrast_gap >= threshold) & (rsu_valid[:, 0] > 0)


def plan_end_speed(waypoints: torch.Tensor, dt: float) -> torch.Tensor:
    """(B,) [m/s] the speed at the end of plans ``waypoints`` (B, T, 2) whose points are ``dt`` [s] apart: the
    last step's length / dt."""
    return (waypoints[:, -1] - waypoints[:, -2]).norm(dim=-1) / dt


def keyframes(speed: torch.Tensor, waypoints: torch.Tensor, valid: torch.Tensor, still_speed: float,
              dt: float, speed_change: float = 0.0) -> torch.Tensor:
    """(B,) bool: the samples where the expert's plan changes the vehicle's motion state, i.e. it starts from
    standstill (``speed`` (B, 1) < ``still_speed`` [m/s], plan ending at >= ``still_speed``) or comes to a stop
    (moving now, plan ending below it). The plan's end speed is its last step ``|w_T - w_{T-1}| / dt``; samples
    with a missing waypoint (``valid`` (B, T) not all set) are never keyframes. ``speed_change`` [m/s] > 0
    also counts the plans whose end speed differs from the speed now by at least that much (braking for or
    speeding up after a conflict without stopping or starting).

    These are the frames a planner that copies its own motion (the copycat problem of imitation from
    observation histories, Wen et al. 2020; keyframe weighting, Wen et al. 2021) gets wrong: standing still
    is the best guess for a stopped car, keeping its speed for a moving one, until the expert decides otherwise.
    """
    end_speed = plan_end_speed(waypoints, dt)  # (B,)
    moving_now = speed[:, 0] >= still_speed  # (B,)
    moving_end = end_speed >= still_speed  # (B,)
    change = moving_now != moving_end  # (B,)
    if speed_change > 0:
        change = change | ((end_speed - speed[:, 0]).abs() >= speed_change)
    return valid.all(-1) & change


def starts(speed: torch.Tensor, waypoints: torch.Tensor, valid: torch.Tensor, still_speed: float,
           dt: float) -> torch.Tensor:
    """(B,) bool: the keyframes (:func:`keyframes`) that start from standstill: ``speed`` (B, 1) below
    ``still_speed`` [m/s] and the plan's end speed at or above it, every waypoint valid.

    A planner that stands reads "stand" from its speed input and its unchanging raster history; the expert
    goes on only a tenth of the standing samples (results, session 31), so under L1 (the conditional median) the
    restart is outvoted wherever the planner cannot tell it from a wait, and it stays put: the inertia problem
    of behaviour cloning (Codevilla et al., 2019)."""
    return valid.all(-1) & (speed[:, 0] < still_speed) & (plan_end_speed(waypoints, dt) >= still_speed)


def occupancy_bce(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Auxiliary road-occupancy loss: class-balanced binary cross-entropy (Xie & Tu, HED, 2015) of ``logits``
    (B, n, h, w) against ``target`` (same shape, 0 / 1) over the cells of the samples with ``valid`` (B,) set
    (a sample without an RSU message has nothing to read out). Per channel the occupied and the free cells
    weigh half each, so a layer as sparse as the pedestrians' (under 1 % of the cells) is not learned as
    "always free"; a channel with no occupied (or no free) cell in the batch counts its other half alone.
    The mean over channels; 0 when no sample is valid."""
    per_cell = F.binary_cross_entropy_with_logits(logits.float(), target.float(), reduction="none")  # (B, n, h, w)
    m = valid.to(per_cell.dtype)[:, None, None, None]  # (B, 1, 1, 1)
    occupied = (target > 0.5).to(per_cell.dtype)  # (B, n, h, w)
    halves, present = [], []
    for w in (occupied * m, (1.0 - occupied) * m):  # occupied cells, free cells
        count = w.sum((0, 2, 3))  # (n,)
        halves.append((per_cell * w).sum((0, 2, 3)) / count.clamp_min(1.0))  # (n,)
        present.append(count > 0)
    halves_, present_ = torch.stack(halves), torch.stack(present).to(per_cell.dtype)  # (2, n) each
    per_channel = (halves_ * present_).sum(0) / present_.sum(0).clamp_min(1.0)  # (n,)
    has = present_.amax(0)  # (n,) 1 where the channel has any valid cell
    return (per_channel * has).sum() / has.sum().clamp_min(1.0)


def occupancy_counts(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(3, n) counts over the samples with ``valid`` (B,) set, per channel of ``logits`` / ``target`` (B, n, h,
    w): cells predicted and actually occupied, predicted occupied (logit > 0), actually occupied."""
    pred = (logits > 0) & valid[:, None, None, None]  # (B, n, h, w)
    actual = (target > 0.5) & valid[:, None, None, None]  # (B, n, h, w)
    return torch.stack([(pred & actual).sum((0, 2, 3)), pred.sum((0, 2, 3)), actual.sum((0, 2, 3))])  # (3, n)


def balance_loss(logits: torch.Tensor, top_k: int) -> torch.Tensor:
    """Switch-style load balance over the tokens of ``logits`` (..., E)."""
    E = logits.shape[-1]
    flat = logits.reshape(-1, E)  # (N, E)
    probs = flat.softmax(-1)
    chosen = flat.topk(top_k, dim=-1).indices  # (N, k)
    f = F.one_hot(chosen, E).sum(1).float().mean(0) / top_k  # (E,) fraction of assignments
    P = probs.mean(0)  # (E,)
    return E * (f * P).sum()


def router_supervision(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of every token's router (B, k, E) against per-sample labels: (B,) cluster indices
    (hard) or (B, E) distributions (soft)."""
    B, k, E = logits.shape
    logp = logits.log_softmax(-1)  # (B, k, E)
    target = F.one_hot(labels.long(), E).to(logp.dtype) if labels.dim() == 1 else labels.to(logp.dtype)
    return -(target[:, None, :] * logp).sum(-1).mean()


def cluster_labels(features: torch.Tensor, centres: torch.Tensor, scale: torch.Tensor, soft: bool,
                   temperature: float = 1.0) -> torch.Tensor:
    """Maneuver labels from curvature features (B, F) and K-means centres (K, F) in standardised units."""
    z = features / scale  # (B, F)
    d2 = ((z[:, None, :] - centres[None]) ** 2).sum(-1)  # (B, K)
    return (-d2 / temperature).softmax(-1) if soft else d2.argmin(-1)


def fit_maneuver_clusters(features: np.ndarray, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """K-means (scikit-learn) on standardised curvature features; returns (centres (K, F), scale (F,))."""
    from sklearn.cluster import KMeans

    if len(features) < k:
        raise ValueError(f"loss.n_clusters={k} needs at least {k} training samples, got {len(features)}")
    scale = features.std(axis=0) + 1e-6
    km = KMeans(n_clusters=k, n_init=10, random_state=seed).fit(features / scale)
    return km.cluster_centers_.astype(np.float32), scale.astype(np.float32)


def router_stats(expert_indices: Mapping[str, torch.Tensor],
                 router_logits: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """Per tokenizer: load of each expert (fraction of top-k assignments), router entropy (nats, of the
    mean gate distribution and per token) and coefficient of variation of the load."""
    out: dict[str, float] = {}
    router_logits = {k: v.detach() for k, v in router_logits.items()}
    for name, idx in expert_indices.items():
        n_experts = router_logits[name].shape[-1]
        load = torch.bincount(idx.reshape(-1), minlength=n_experts).float()
        load = load / load.sum().clamp_min(1)
        probs = router_logits[name].reshape(-1, n_experts).softmax(-1)
        mean_p = probs.mean(0)
        for i in range(n_experts):
            out[f"moe/{name}/load_{i}"] = float(load[i])
        out[f"moe/{name}/entropy"] = float(-(mean_p * mean_p.clamp_min(1e-12).log()).sum())
        out[f"moe/{name}/token_entropy"] = float(-(probs * probs.clamp_min(1e-12).log()).sum(-1).mean())
        out[f"moe/{name}/cv"] = float(load.std(unbiased=False) / load.mean().clamp_min(1e-12))
        out[f"moe/{name}/max_entropy"] = math.log(n_experts)
    return out


def ade_fde(pred: torch.Tensor, target: torch.Tensor,
            mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample ADE (mean L2 over valid waypoints) and FDE (L2 at the last waypoint) [m]."""
    d = (pred - target).norm(dim=-1)  # (B, T)
    if mask is None:
        return d.mean(-1), d[:, -1]
    m = mask.to(d.dtype)
    return (d * m).sum(-1) / m.sum(-1).clamp_min(1), d[:, -1]
