"""The auxiliary road-occupancy head (``PlannerConfig.road_aux``): where its target puts an RSU object, that it
reads the road tokens only, what its loss counts, and the refusals."""

import math

import pytest
import torch

from d2p_rl import spaces
from d2p_rl.imitation.losses import occupancy_bce, occupancy_counts
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.bench import random_observation
from d2p_rl.model.fusion import rsu_link


def _planner(*names: str):
    torch.manual_seed(0)
    return build_planner(load_planner_config("tiny", *names))


def _expected_cell(pose: tuple[float, float, float], x_r: float, y_r: float, size: tuple[int, int]) -> tuple:
    """The head cell (row, col) of the RSU-frame point (x_r, y_r) [m] for ``rsu_pose`` = ``pose``, from the
    conventions of d2p_rl.model.warp written out: p_ego = t + R(yaw) p_rsu; row 0 is the far edge x_max."""
    x, y, yaw = pose
    xe = x + math.cos(yaw) * x_r - math.sin(yaw) * y_r
    ye = y + math.sin(yaw) * x_r + math.cos(yaw) * y_r
    g = spaces.EGO_GRID
    row, col = int((g.x_max - xe) / g.res), int((g.y_max - ye) / g.res)
    return row // (g.height // size[0]), col // (g.width // size[1])


@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (8.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2), (-4.0, 6.0, 0.3)])
def test_the_target_puts_an_rsu_pedestrian_in_its_ego_cell(pose):
    planner = _planner("road_aux")
    head = planner.road_aux
    obs = random_observation(1, "cpu", torch.Generator().manual_seed(0))
    rsu = torch.zeros_like(obs["rsu_bev"])
    r, c = 21, 26  # the RSU pixel whose centre is (10.5, 5.5) m in the RSU frame
    g = spaces.RSU_GRID
    x_r, y_r = g.x_max - (r + 0.5) * g.res, g.y_max - (c + 0.5) * g.res
    rsu[0, -1, spaces.RSU_CHANNELS.index("vrus"), r, c] = 255
    rsu[0, 0, spaces.RSU_CHANNELS.index("vehicles"), 3, 3] = 255  # an older frame: not the target's
    target = head.target(rsu, torch.tensor([pose]))
    assert target.shape == (1, 2, *head.size)
    assert target[0, 0].sum() == 0  # vehicles: only the newest frame counts
    assert target[0, 1].sum() == 1 and target[0, 1][_expected_cell(pose, x_r, y_r, head.size)] == 1


def test_the_head_reads_the_road_tokens_only():
    planner = _planner("road_aux").eval()
    obs = random_observation(2, "cpu", torch.Generator().manual_seed(1))
    out = planner(obs)
    assert out.road_occupancy.shape == (2, 2, *planner.road_aux.size)
    other_ego = dict(obs, bev=torch.randint_like(obs["bev"], 0, 256))
    torch.testing.assert_close(planner(other_ego).road_occupancy, out.road_occupancy)  # the ego raster: no
    other_rsu = dict(obs, rsu_bev=torch.randint_like(obs["rsu_bev"], 0, 256))
    assert not torch.allclose(planner(other_rsu).road_occupancy, out.road_occupancy)  # the RSU raster: yes
    planner.zero_grad()
    valid, pose = rsu_link(obs)
    occupancy_bce(out.road_occupancy, planner.road_aux.target(obs["rsu_bev"], pose), valid).backward()
    groups = planner.param_groups()
    assert all(p.grad is not None for p in groups["aux"])
    untouched = groups["decoder"] + list(planner.fusion.ego.parameters())  # (the token cat passes them zeros)
    assert all(p.grad is None or not p.grad.any() for p in untouched)
    assert any(p.grad is not None and p.grad.any() for p in planner.fusion.road_tokenizer.parameters())


def test_without_the_head_nothing_changes():
    planner = _planner()
    assert planner.road_aux is None and planner.param_groups()["aux"] == []
    assert planner(random_observation(1, "cpu", torch.Generator().manual_seed(0))).road_occupancy is None


def test_the_loss_balances_occupied_and_free_cells_and_skips_invalid_samples():
    target = torch.zeros(2, 1, 2, 2)
    target[0, 0, 0, 0] = 1.0  # one occupied cell, three free ones in the valid sample
    logits = torch.zeros(2, 1, 2, 2)
    logits[0, 0, 0, 0] = 2.0
    valid = torch.tensor([True, False])
    expected = 0.5 * math.log1p(math.exp(-2.0)) + 0.5 * math.log(2.0)  # occupied half + free half
    torch.testing.assert_close(occupancy_bce(logits, target, valid), torch.tensor(expected))
    garbage = logits.clone()
    garbage[1] = 50.0  # the invalid sample does not count
    torch.testing.assert_close(occupancy_bce(garbage, target, valid), torch.tensor(expected))
    free_only = torch.zeros_like(target)
    torch.testing.assert_close(occupancy_bce(logits, free_only, valid),  # no occupied cell: the free half alone
                               torch.tensor((math.log1p(math.exp(2.0)) + 3 * math.log(2.0)) / 4))
    assert occupancy_bce(logits, target, torch.tensor([False, False])) == 0
    counts = occupancy_counts(logits, target, valid)  # (3, n): hit, predicted, actual
    assert counts[:, 0].tolist() == [1, 1, 1]


def test_bad_road_aux_configs_are_refused():
    with pytest.raises(ValueError, match="RoadAuxConfig.channels.*'lane_lines'.*allowed values"):
        load_planner_config("tiny", overrides=["road_aux.channels=[lane_lines]"])
    with pytest.raises(ValueError, match="names a channel twice"):
        load_planner_config("tiny", overrides=["road_aux.channels=[vrus,vrus]"])
    with pytest.raises(ValueError, match="road_aux reads the road tokens; fusion = 'none'"):
        load_planner_config("tiny", "single", "road_aux")
