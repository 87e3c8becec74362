"""Occlusion inside the env: the building hides a cyclist from the ego but not from the RSU."""

import numpy as np

from d2p_rl import spaces as S
from d2p_rl.envs import parallel_env
from d2p_rl.envs.core import RSU_POSE


def _scene(buildings: bool):
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing", buildings=buildings, traffic_scale=0.0)
    env.reset(seed=0)
    world = env.world
    for v in [v for v in world.road.vehicles if v is not env.vehicles["vehicle_0"].ego]:
        world.remove(v)
    env._pending_cars, env._pending_vrus = [], []
    ego = env.vehicles["vehicle_0"].ego
    ego.position = np.array([2.0, 40.0])  # approach 0, 40 m south of the centre, driving screen-up
    ego.heading = -np.pi / 2
    # behind the south-east building [7.5, 39.5]^2 as seen from the ego; in the RSU's line of sight
    world.add_vru("cyclist", np.array([[25.0, 6.0], [24.0, 6.0]]), speed=0.0)
    env._perceive(np.ones((S.RSU_MASK_GRID,) * 2), first=False)
    ego_frame = env.vehicles["vehicle_0"].history[-1]
    rsu_frame = env.rsu_history[-1]
    return ego_frame, rsu_frame


def test_cyclist_behind_building_hidden_from_ego_seen_by_rsu():
    ego_frame, rsu_frame = _scene(buildings=True)
    assert not ego_frame[S.EGO_CHANNELS.index("vrus")].any()
    assert rsu_frame[S.RSU_CHANNELS.index("vrus")].any()


def test_cyclist_visible_to_ego_without_buildings():
    ego_frame, _ = _scene(buildings=False)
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
