"""Imitation losses: schedule, Switch balance values, router supervision, K-means labels."""

import math

import numpy as np
import pytest
import torch

from d2p_rl.imitation.losses import (
    ade_fde,
    balance_loss,
    cluster_labels,
    fit_maneuver_clusters,
    lambda_router,
    router_stats,
    router_supervision,
    waypoint_l1,
)


def test_lambda_router_schedule():
    assert lambda_router(0, 0.03, 100) == pytest.approx(0.03)
    assert lambda_router(50, 0.03, 100) == pytest.approx(0.015)
    assert lambda_router(100, 0.03, 100) == 0.0
    assert lambda_router(500, 0.03, 100) == 0.0
    assert lambda_router(3, 0.03, 0) == 0.0


def test_balance_is_one_for_uniform_routing():
    torch.manual_seed(0)
    E, k = 6, 3
    # every expert chosen equally often with uniform probabilities: rotate top-k sets over tokens
    logits = torch.zeros(E, E)
    for t in range(E):
        logits[t, [(t + j) % E for j in range(k)]] = 1e-4  # tie-break selection, probabilities ~uniform
    assert balance_loss(logits, k).item() == pytest.approx(1.0, abs=1e-3)


def test_balance_is_e_over_k_when_collapsed_on_k_equal_experts():
    E, k = 6, 3
    logits = torch.full((50, E), -1e9)
    logits[:, :k] = 0.0  # the same k experts for every token, equal gates
    assert balance_loss(logits, k).item() == pytest.approx(E / k)


def test_router_supervision_hard_and_soft_agree_on_one_hot():
    logits = torch.randn(4, 5, 6)
    labels = torch.tensor([0, 3, 5, 1])
    soft = torch.nn.functional.one_hot(labels, 6).float()
    assert router_supervision(logits, labels).item() == pytest.approx(router_supervision(logits, soft).item())
    perfect = torch.full((4, 5, 6), -50.0)
    perfect[torch.arange(4), :, labels] = 50.0
    assert router_supervision(perfect, labels).item() < 1e-6


def test_waypoint_l1_mask_and_weights():
    pred = torch.zeros(2, 10, 2)
    target = torch.ones(2, 10, 2)
    assert waypoint_l1(pred, target).item() == pytest.approx(1.0)
    mask = torch.zeros(2, 10)
    mask[:, 0] = 1
    target[:, 1:] = 100.0
    assert waypoint_l1(pred, target, mask).item() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="step_weights"):
        waypoint_l1(pred, target, step_weights=[1.0] * 3)


def test_waypoint_l1_sample_weights_give_the_weighted_mean_over_samples():
    pred = torch.zeros(3, 10, 2)
    target = torch.stack([torch.full((10, 2), v) for v in (1.0, 2.0, 4.0)])  # per-sample L1 1, 2, 4
    w = torch.tensor([1.0, 3.0, 0.0])
    assert waypoint_l1(pred, target, sample_weights=w).item() == pytest.approx((1 * 1 + 3 * 2) / 4)
    assert waypoint_l1(pred, target, sample_weights=torch.ones(3)).item() == pytest.approx(
        waypoint_l1(pred, target).item())
    mask = torch.ones(3, 10)
    mask[1, 5:] = 0  # sample 1 has half its waypoints: its weight counts per valid waypoint
    expected = (1 * 1 * 10 + 3 * 2 * 5) / (10 + 3 * 5)
    assert waypoint_l1(pred, target, mask, sample_weights=w).item() == pytest.approx(expected)


def test_kmeans_clusters_separate_maneuvers():
    rng = np.random.default_rng(0)
    feats = np.concatenate([rng.normal(c, 0.01, size=(40, 2)) for c in ([-0.1, 2.0], [0, 0], [0.1, 5.0])])
    centres, scale = fit_maneuver_clusters(feats, 3, seed=0)
    labels = cluster_labels(torch.tensor(feats, dtype=torch.float32), torch.tensor(centres),
                            torch.tensor(scale), soft=False)
    groups = [set(labels[i * 40:(i + 1) * 40].tolist()) for i in range(3)]
    assert all(len(g) == 1 for g in groups) and len(set.union(*groups)) == 3
    soft = cluster_labels(torch.tensor(feats, dtype=torch.float32), torch.tensor(centres), torch.tensor(scale),
                          soft=True)
    assert torch.allclose(soft.sum(-1), torch.ones(len(feats)))


def test_router_stats_load_and_entropy():
    idx = {"ego": torch.tensor([[[0, 1, 2]], [[3, 4, 5]]])}
    logits = {"ego": torch.zeros(2, 1, 6)}
    s = router_stats(idx, logits)
    assert all(s[f"moe/ego/load_{i}"] == pytest.approx(1 / 6) for i in range(6))
    assert s["moe/ego/entropy"] == pytest.approx(math.log(6))
    assert s["moe/ego/cv"] == pytest.approx(0.0, abs=1e-6)


def test_ade_fde():
    pred = torch.zeros(1, 10, 2)
    target = torch.zeros(1, 10, 2)
    target[0, :, 0] = torch.arange(1, 11, dtype=torch.float32)
    ade, fde = ade_fde(pred, target)
    assert ade.item() == pytest.approx(5.5) and fde.item() == pytest.approx(10.0)
