"""The ghost-pedestrian scenario: a car parked at the kerb hides a pedestrian from the vehicle behind it,
but not from the RSU; the parked car stays put and off the lanes; IDM traffic and the ego-view expert
handle a pedestrian next to a car correctly."""

import numpy as np

from d2p_rl import spaces as S
from d2p_rl.envs import SCENARIOS, parallel_env
from d2p_rl.envs.expert import seen_objects
from d2p_rl.envs.policies import POLICIES
from d2p_rl.envs.scenarios import GHOST_START, PARKED_LENGTH, PARKED_OFFSET, ghost_crossing, rotation
from d2p_rl.envs.world import LANE_WIDTH, BackgroundVehicle, ParkedVehicle, Pedestrian


def _canonical(xy: np.ndarray, approach: int) -> np.ndarray:
    """World -> the approach-0 geometry the scenario is written in."""
    return np.asarray(xy) @ rotation(approach)


def test_every_vehicle_gets_a_parked_car_on_its_kerb_and_pedestrians_start_in_its_shadow():
    for seed in range(12):
        spec = SCENARIOS["ghost_pedestrian"](np.random.default_rng(seed), 3)
        assert len(spec.parked) == len(spec.egos) == 3
        assert len(spec.vrus) <= 3 and all(v.kind == "pedestrian" for v in spec.vrus)
        for ego, car in zip(spec.egos, spec.parked):
            x, y = _canonical(car.position, ego.approach)
            assert abs(x - PARKED_OFFSET) < 1e-9 and x - 1.0 > LANE_WIDTH  # its body is off the lane
            assert 14.0 <= y - PARKED_LENGTH / 2 <= 24.0  # front bumper 14-24 m before the centre
        for vru in spec.vrus:
            start = min((_canonical(vru.path[0], e.approach) for e in spec.egos),
                        key=lambda p: abs(p[0] - GHOST_START))
            assert abs(start[0] - GHOST_START) < 1e-9  # between the parked car and the building


def _ghost(clear_scene, ego_behind: float):
    """vehicle_0 on approach 0, ``ego_behind`` m behind a car parked at the kerb, a pedestrian waiting just in
    front of the car at its starting point; no other traffic."""
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing", traffic_scale=0.0)
    env.reset(seed=2)  # this seed puts vehicle_0 on approach 0
    world, ego = env.world, env.vehicles["vehicle_0"].ego
    clear_scene(env)
    y_car = 20.0
    car = world.add_parked(np.array([PARKED_OFFSET, y_car]), -np.pi / 2)
    ego.position, ego.heading = np.array([2.0, y_car + ego_behind]), -np.pi / 2
    y_cross = ghost_crossing(y_car)
    ped = world.add_vru("pedestrian", np.array([[GHOST_START, y_cross], [-GHOST_START, y_cross]]), speed=0.0)
    env._perceive(np.ones((S.RSU_MASK_GRID,) * 2), first=False)
    return env, car, ped


def test_parked_car_hides_the_pedestrian_from_the_ego_but_not_from_the_rsu(clear_scene):
    for behind in (8.0, 15.0, 25.0):
        env, car, ped = _ghost(clear_scene, behind)
        ego_frame, rsu_frame = env.vehicles["vehicle_0"].history[-1], env.rsu_history[-1]
        assert not ego_frame[S.EGO_CHANNELS.index("vrus")].any(), behind
        assert ego_frame[S.EGO_CHANNELS.index("vehicles")].any(), behind  # the parked car itself is seen
        assert rsu_frame[S.RSU_CHANNELS.index("vrus")].any(), behind
        seen = seen_objects(env, "vehicle_0")
        assert car in seen and ped not in seen, behind  # not "seen" through the car's neighbouring pixels


def test_the_pedestrian_is_revealed_once_it_steps_into_the_lane(clear_scene):
    env, car, ped = _ghost(clear_scene, 12.0)
    ped.s = GHOST_START - LANE_WIDTH + 0.5  # 0.5 m into the lane
    ped.step(0.0)
    env._perceive(np.ones((S.RSU_MASK_GRID,) * 2), first=False)
    assert ped in seen_objects(env, "vehicle_0")


def test_parked_cars_never_move_and_background_traffic_passes_them():
    env = parallel_env(n_vehicles=3, scenario="ghost_pedestrian")
    obs, _ = env.reset(seed=1)
    parked = [v for v in env.world.road.vehicles if isinstance(v, ParkedVehicle)]
    assert len(parked) == 3
    start = [p.position.copy() for p in parked]
    policy = POLICIES["expert"]()
    for _ in range(60):
        if not env.agents:
            break
        obs, *_ = env.step(policy.act(env, obs))
    assert all(np.array_equal(p.position, s) and p.speed == 0.0 for p, s in zip(parked, start))
    for v in env.world.road.vehicles:
        if isinstance(v, BackgroundVehicle):
            front, _ = env.world.road.neighbour_vehicles(v, v.lane_index)
            assert not isinstance(front, ParkedVehicle)  # a kerbside car is nobody's leader


def test_idm_car_ignores_a_pedestrian_beside_it_but_stops_for_one_ahead():
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing", traffic_scale=0.0)
    env.reset(seed=2)
    world = env.world
    car = world.add_background(0, 2, 40.0, 6.0, min_gap=0.0)
    lane = car.lane
    s, _ = lane.local_coordinates(car.position)
    free = car.acceleration(car, None, None)
    beside = Pedestrian(world.road, np.array([lane.position(s + 1.0, 1.5), lane.position(s + 1.0, -5.0)]), 0.0)
    ahead = Pedestrian(world.road, np.array([lane.position(s + 6.0, 1.5), lane.position(s + 6.0, -5.0)]), 0.0)
    assert car.acceleration(car, beside, None) == free
    assert car.acceleration(car, ahead, None) < -1.0
