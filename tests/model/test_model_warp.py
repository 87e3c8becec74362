"""Pose warp of RSU-frame maps into the ego grid, checked against d2p_rl.geometry's conventions."""

import math

import numpy as np
import pytest
import torch

from d2p_rl import geometry, spaces
from d2p_rl.model.warp import PoseWarp

EGO, RSU = spaces.EGO_GRID, spaces.RSU_GRID


def _scene(ego_cell: tuple[int, int], rsu_cell: tuple[int, int], yaw: float):
    """World poses of ego and RSU such that RSU pixel ``rsu_cell`` and ego pixel ``ego_cell`` see the
    same world point; returns (rsu_pose in the ego frame as the env computes it, world point)."""
    ego_world = (105.0, -42.0, 0.7)  # highway-env world pose (x, y, heading)
    p_ego = EGO.cell_centres()[ego_cell]  # (x, y) in the ego frame
    p_rsu = RSU.cell_centres()[rsu_cell]
    c, s = math.cos(yaw), math.sin(yaw)
    t = p_ego - np.array([c * p_rsu[0] - s * p_rsu[1], s * p_rsu[0] + c * p_rsu[1]])  # p_ego = t + R p_rsu
    rsu_xy = geometry.frame_to_world(t, ego_world)
    rsu_world = (float(rsu_xy[0]), float(rsu_xy[1]), ego_world[2] - yaw)  # frame yaw is counter-clockwise
    pose = geometry.relative_pose(rsu_world, ego_world)  # what the env sends as rsu_pose
    point = geometry.frame_to_world(p_rsu, rsu_world)
    # the scene is consistent with the shared conventions
    np.testing.assert_allclose(geometry.world_to_frame(point, ego_world), p_ego, atol=1e-9)
    np.testing.assert_allclose(EGO.to_pixel(geometry.world_to_frame(point, ego_world)), ego_cell, atol=1e-9)
    np.testing.assert_allclose(RSU.to_pixel(geometry.world_to_frame(point, rsu_world)), rsu_cell, atol=1e-9)
    return torch.tensor(pose, dtype=torch.float32)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -2.3, math.pi])
@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_one_hot_moves_to_expected_ego_cell(yaw: float, mode: str):
    ego_cell, rsu_cell = (20, 41), (30, 13)
    pose = _scene(ego_cell, rsu_cell, yaw)
    x = torch.zeros(1, 1, *RSU.shape)
    x[0, 0, rsu_cell[0], rsu_cell[1]] = 1.0
    y = PoseWarp(RSU, EGO, mode)(x, pose[None], EGO.shape)  # (1, 1, 64, 64)
    assert y.shape == (1, 1, *EGO.shape)
    flat = int(y.flatten().argmax())
    assert divmod(flat, EGO.shape[1]) == ego_cell
    assert y[0, 0, ego_cell[0], ego_cell[1]] == pytest.approx(1.0, abs=1e-4)


def test_coarse_feature_maps_use_the_same_metric_window():
    # a 4x-downsampled RSU map warped to a 4x-downsampled ego map: cells of 4 m and 3 m
    pose = torch.tensor([[0.0, 0.0, 0.0]])  # RSU frame = ego frame
    x = torch.zeros(1, 1, 16, 16)
    # RSU cell (r, c) at 4 m: centre x = 32 - 4 (r + 0.5); pick x = 18, y = 6 -> r = 3, c = 6
    x[0, 0, 3, 6] = 1.0
    y = PoseWarp(RSU, EGO, "nearest")(x, pose, (16, 16))
    # ego cell at 3 m: row = (36 - 18) / 3 - 0.5 = 5.5 -> cells 5 and 6 both sample inside the 4 m RSU cell
    rows, cols = y[0, 0].nonzero(as_tuple=True)
    xs = EGO.x_max - (rows.double() + 0.5) * 3.0
    ys = EGO.y_max - (cols.double() + 0.5) * 3.0
    assert len(rows) > 0
    assert ((xs - 18).abs() <= 2).all() and (
        (ys - 6).abs() <= 2
    ).all()  # all inside the RSU cell [16, 20] x [4, 8]


def test_shared_message_equals_per_vehicle_copies_and_outside_is_zero():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, *RSU.shape, generator=g)
    pose = torch.tensor([[10.0, -4.0, 0.5], [-30.0, 20.0, -1.0], [200.0, 0.0, 0.0]])
    warp = PoseWarp(RSU, EGO)
    shared = warp(x, pose, EGO.shape)
    copies = warp(x.expand(3, -1, -1, -1).clone(), pose, EGO.shape)
    torch.testing.assert_close(shared, copies)
    assert (shared[2] == 0).all()  # RSU 200 m ahead: its window does not reach the ego grid
