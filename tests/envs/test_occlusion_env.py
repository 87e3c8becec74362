"""Occlusion inside the env: the building hides a cyclist from the ego but not from the RSU."""

import numpy as np
import pytest

from d2p_rl import spaces as S
from d2p_rl.envs import parallel_env
from d2p_rl.envs.core import RSU_POSE
from d2p_rl.geometry import world_to_frame


def _scene(clear_scene, buildings: bool):
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing", buildings=buildings, traffic_scale=0.0)
    env.reset(seed=0)
    world = env.world
    clear_scene(env)
    ego = env.vehicles["vehicle_0"].ego
    ego.position = np.array([2.0, 40.0])  # approach 0, 40 m south of the centre, driving screen-up
    ego.heading = -np.pi / 2
    # behind the south-east building [7.5, 39.5]^2 as seen from the ego; in the RSU's line of sight
    world.add_vru("cyclist", np.array([[25.0, 6.0], [24.0, 6.0]]), speed=0.0)
    env._perceive(np.ones((S.RSU_MASK_GRID,) * 2), first=False)
    ego_frame = env.vehicles["vehicle_0"].history[-1]
    rsu_frame = env.rsu_history[-1]
    return ego_frame, rsu_frame


def test_cyclist_behind_building_hidden_from_ego_seen_by_rsu(clear_scene):
    ego_frame, rsu_frame = _scene(clear_scene, buildings=True)
    assert not ego_frame[S.EGO_CHANNELS.index("vrus")].any()
    assert rsu_frame[S.RSU_CHANNELS.index("vrus")].any()


def test_cyclist_visible_to_ego_without_buildings(clear_scene):
    ego_frame, _ = _scene(clear_scene, buildings=False)
    assert ego_frame[S.EGO_CHANNELS.index("vrus")].any()


def test_buildings_stay_off_every_lane():
    env = parallel_env(n_vehicles=1)
    margin = 1.0  # [m] sidewalk left between a lane edge and a building
    for lane, width in zip(env.static_map.lanes, env.static_map.lane_widths):
        for b in env.buildings:
            lo, hi = b.min(axis=0), b.max(axis=0)
            nearest = np.clip(lane, lo, hi)
            d = np.linalg.norm(lane - nearest, axis=1)
            assert d.min() > width / 2 + margin


def test_rsu_pose_in_ego_frame_is_consistent():
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing")
    obs, _ = env.reset(seed=1)
    ego = env.vehicles["vehicle_0"].ego
    x, y, _ = obs["vehicle_0"]["rsu_pose"]
    # the RSU sits at the centre, so its distance equals the ego's distance to the centre
    assert abs(np.hypot(x, y) - np.linalg.norm(ego.position - np.array(RSU_POSE[:2]))) < 1e-3
    assert x > 0  # ahead: the ego approaches the intersection


def test_give_way_lines_mark_the_minor_approaches_only():
    """Right of way is on the map: a double line across the end of each lower-priority approach lane, none
    across the major road's; the RSU raster (fixed in the world) shows them where the lanes end."""
    from d2p_rl.envs.raster import GIVE_WAY_OFFSETS, give_way_lines

    env = parallel_env(scenario="dense_traffic", n_vehicles=1)
    env.reset(seed=0)
    net = env.world.road.network
    approaches = {(f, t): lanes[0] for f, tos in net.graph.items() for t, lanes in tos.items() if t.startswith("ir")}
    minor = [lane for lane in approaches.values() if lane.priority < max(la.priority for la in approaches.values())]
    assert len(approaches) == 4 and len(minor) == 2
    lines = give_way_lines(net)
    assert len(lines) == len(minor) * len(GIVE_WAY_OFFSETS)
    for line in lines:
        owner = [lane for lane in minor if any(abs(lane.local_coordinates(line.mean(0))[0] - (lane.length - b)) < 1e-6
                                               for b in GIVE_WAY_OFFSETS)]
        assert len(owner) == 1
        lane = owner[0]
        across = line[1] - line[0]
        assert abs(np.dot(across, lane.direction)) < 1e-6  # perpendicular to the lane
        assert np.linalg.norm(across) == pytest.approx(lane.width_at(lane.length))
    # in the RSU raster: painted at the minor lanes' ends, not at the major lanes' ends
    obs, _ = env.reset(seed=0)
    channel = obs["rsu_0"]["bev"][-1][S.RSU_CHANNELS.index("lane_lines")]
    grid = S.RSU_GRID

    def painted_at(lane, back: float) -> bool:
        x, y = lane.position(lane.length - back, 0.0)
        i, j = np.rint(grid.to_pixel(world_to_frame(np.array([x, y]), RSU_POSE))).astype(int)
        return bool(channel[i, j] > 0)  # the lane centre: no other line passes there

    for lane in approaches.values():
        assert painted_at(lane, 1.0) == (lane in minor)
