"""Occupancy maps pooled by max for the layers ``MotionConfig.max_pool`` names, by area for the others."""

import pytest
import torch
import torch.nn.functional as F

from d2p_rl import spaces
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.encoder import Occupancy


def _raster() -> torch.Tensor:
    x = torch.zeros(2, 3, len(spaces.RSU_CHANNELS), 64, 64)  # (B, T, C, H, W)
    x[0, -1, spaces.RSU_CHANNELS.index("vrus"), 5, 6] = 1.0  # one pedestrian pixel
    x[1, 0, spaces.RSU_CHANNELS.index("vehicles"), 8:10, 12:14] = 1.0  # a 2 x 2 car
    x[:, :, spaces.RSU_CHANNELS.index("drivable"), :, :32] = 0.5
    return x


def test_a_max_pooled_layer_keeps_a_small_road_user_whole_and_the_others_stay_area_pooled():
    x = _raster()
    selected = ["drivable", "vehicles", "vrus"]
    area = Occupancy(spaces.RSU_CHANNELS, selected, 4)(x)
    peak = Occupancy(spaces.RSU_CHANNELS, selected, 4, max_pool=["vrus", "vehicles"])(x)
    assert area.shape == peak.shape == (2, 3, 3, 16, 16)
    assert area[0, -1, 2, 1, 1] == 1 / 16 and peak[0, -1, 2, 1, 1] == 1  # the pedestrian's cell
    assert area[1, 0, 1, 2, 3] == 4 / 16 and peak[1, 0, 1, 2, 3] == 1  # the car's cell
    torch.testing.assert_close(peak[:, :, 0], area[:, :, 0])  # drivable: area-pooled in both
    idx = spaces.RSU_CHANNELS.index("vrus")
    ref = F.max_pool2d(x[:, :, idx].reshape(6, 1, 64, 64), 4).reshape(2, 3, 16, 16)
    torch.testing.assert_close(peak[:, :, 2], ref)
    torch.testing.assert_close(Occupancy(spaces.RSU_CHANNELS, selected, 4, max_pool=[])(x), area)


def test_road_max_changes_the_road_stream_only():
    torch.manual_seed(0)
    planner = build_planner(load_planner_config("tiny", "road_max"))
    road_occ = planner.fusion.road_stream.occupancy
    assert road_occ.max_index.tolist() == [spaces.RSU_CHANNELS.index(c) for c in ("vehicles", "vrus")]
    assert planner.fusion.ego.stream.occupancy.max_index.numel() == 0
    assert sum(p.numel() for p in planner.parameters()) == sum(
        p.numel() for p in build_planner(load_planner_config("tiny")).parameters())  # no new weights


def test_bad_max_pool_configs_are_refused():
    with pytest.raises(ValueError, match="MotionConfig.max_pool.*'drivable'.*allowed values"):
        load_planner_config("tiny", overrides=["road_motion.max_pool=[drivable]"])
    with pytest.raises(ValueError, match="max_pool has 'vrus', which is not in occupancy"):
        load_planner_config("tiny", overrides=["road_motion.occupancy=[drivable]", "road_motion.max_pool=[vrus]"])
    with pytest.raises(ValueError, match="names a channel twice"):
        load_planner_config("tiny", overrides=["road_motion.max_pool=[vrus,vrus]"])
