"""``late.self_box`` (overlay ``late_self``): the late merge drops the RSU's drawing of the receiving vehicle."""

import numpy as np
import pytest
import torch

from d2p_rl import spaces
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.bench import random_observation
from d2p_rl.model.config import LateFusionConfig
from d2p_rl.model.fusion import rsu_link, self_box_mask

VEHICLES = spaces.EGO_CHANNELS.index("vehicles")


def _merge(*names: str):
    torch.manual_seed(0)
    return build_planner(load_planner_config("tiny", *names)).fusion.merge


def _pixel(grid, x: float, y: float) -> tuple[int, int]:
    """The (row, col) of the pixel of ``grid`` that holds frame point (x, y) [m]."""
    row, col = np.floor(grid.to_pixel((x, y)) + 0.5).astype(int)
    return int(row), int(col)


@pytest.mark.parametrize("fusion", ["d2p_late", "late_fusion"])
def test_the_rsus_drawing_of_the_ego_is_dropped_and_nothing_else(fusion):
    """RSU frame = ego frame (identity pose): the RSU's car on the ego (x = -1.5 m) is merged without the box and
    dropped with it; its car ahead (x = 11.5 m) and the ego's own pixel inside the box are kept either way."""
    plain, clear = _merge(fusion), _merge(fusion, "late_self")
    obs = random_observation(1, "cpu", torch.Generator().manual_seed(0), rsu_valid=1.0)
    obs["bev"], obs["rsu_bev"] = torch.zeros_like(obs["bev"]), torch.zeros_like(obs["rsu_bev"])
    obs["rsu_pose"] = torch.zeros_like(obs["rsu_pose"])
    rsu_vehicles = spaces.RSU_CHANNELS.index("vehicles")
    for x, y in ((-1.5, 0.5), (11.5, 1.5)):
        obs["rsu_bev"][0, :, rsu_vehicles][(slice(None), *_pixel(spaces.RSU_GRID, x, y))] = 255
    own = _pixel(spaces.EGO_GRID, -6.0, 0.0)
    obs["bev"][0, :, VEHICLES][(slice(None), *own)] = 255
    valid, pose = rsu_link(obs)
    box = clear.self_mask  # (H, W): the overlay's box
    assert box is not None and box[own] and not box[_pixel(spaces.EGO_GRID, 11.5, 1.5)]
    age = obs["rsu_age"].reshape(-1)
    with_self = plain(obs["bev"], plain.encode(obs["rsu_bev"]), valid, pose, age)[0, -1, VEHICLES] > 0.5  # (H, W)
    without = clear(obs["bev"], clear.encode(obs["rsu_bev"]), valid, pose, age)[0, -1, VEHICLES] > 0.5
    assert (with_self & box).sum() > 1  # the drawing of the ego, and the ego's own pixel
    assert (without & box).nonzero().tolist() == [list(own)]
    assert torch.equal(with_self & ~box, without & ~box) and (without & ~box).any()  # the car ahead


def test_without_a_box_nothing_is_dropped_and_bad_boxes_are_refused():
    assert self_box_mask([]) is None and _merge("d2p_late").self_mask is None
    for box in ([1.0, 2.0], [3.0, -7.5, 1.5], [-7.5, 3.0, 0.0]):
        with pytest.raises(ValueError, match="self_box"):
            LateFusionConfig(self_box=box)
