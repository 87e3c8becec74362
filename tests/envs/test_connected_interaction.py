"""Two connected vehicles at the intersection: the expert's right of way and the collision diagnostic.

The expert's rule: the vehicle on the lower-priority lane yields; the holder of the right of way drives on
unless the other can no longer stop before the conflict zone (a learned planner that did not yield), where
it brakes instead of insisting on its priority. Collisions whose partner is another connected vehicle are
counted in ``collisions_connected``."""

import numpy as np
import pytest

from d2p_rl import spaces as S
from d2p_rl.envs import parallel_env
from d2p_rl.envs.expert import ExpertConfig, ExpertPolicy
from d2p_rl.envs.policies import POLICIES


def _place(v, s: float, speed: float) -> None:
    """Put connected vehicle ``v`` at arclength ``s`` of its route, along it, at ``speed``."""
    r = v.route
    p, q = r.point_at(s), r.point_at(s + 0.5)
    v.ego.position, v.ego.heading, v.ego.speed = p, float(np.arctan2(q[1] - p[1], q[0] - p[0])), speed
    v.score.position_s = v.score.progress = s


def _crossing(r0, r1) -> tuple[float, float]:
    """Arclengths of the closest approach of two routes (where they cross)."""
    d = np.linalg.norm(r0.polyline[:, None] - r1.polyline[None], axis=-1)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    return float(r0.cumlen[i]), float(r1.cumlen[j])


def _scene(clear_scene, minor_front: float, minor_speed: float):
    """vehicle_0 on a minor approach, vehicle_1 on the major road 14 m before their crossing at 7 m/s;
    vehicle_0's front bumper ``minor_front`` m before the conflict zone."""
    env = parallel_env(n_vehicles=2, scenario="occluded_crossing", traffic_scale=0.0)
    env.reset(seed=2)  # vehicle_0: approach 0 (a vertical, minor road), vehicle_1: approach 1; both straight
    clear_scene(env)
    minor, major = env.vehicles["vehicle_0"], env.vehicles["vehicle_1"]
    assert minor.route.maneuver == major.route.maneuver == "straight"
    s0, s1 = _crossing(minor.route, major.route)
    _place(major, s1 - 14.0, 7.0)
    radius = ExpertConfig().radius_vehicle
    _place(minor, s0 - radius - minor.ego.LENGTH / 2 - minor_front, minor_speed)
    return env


def _travel(plan: np.ndarray) -> float:
    return float(np.linalg.norm(plan[-1]))


@pytest.mark.parametrize("minor_front, minor_speed, major_yields", [
    (0.5, 8.0, True),     # 5.3 m needed to stop from 8 m/s at 6 m/s2: committed, the major car brakes
    (25.0, 6.0, False),   # far enough to stop: it yields, the major car drives on
    (4.0, 2.0, False),    # slow and close: still stops in time
])
def test_right_of_way_holder_yields_only_to_a_car_that_cannot_stop(clear_scene, minor_front, minor_speed,
                                                                  major_yields):
    env = _scene(clear_scene, minor_front, minor_speed)
    free = _travel(ExpertPolicy().plan(_scene(clear_scene, 200.0, 0.0), "vehicle_1"))  # nobody about
    travel = _travel(ExpertPolicy().plan(env, "vehicle_1"))
    assert (travel < 0.6 * free) is major_yields, (travel, free)
    if minor_front < 10.0:  # the minor car, close to the zone, brakes for the major one (in time or not)
        assert _travel(ExpertPolicy().plan(env, "vehicle_0")) < minor_speed * 2.0 - 1.0


def test_a_crash_between_connected_vehicles_is_counted_for_both(clear_scene):
    env = parallel_env(n_vehicles=2, scenario="occluded_crossing", traffic_scale=0.0)
    obs, _ = env.reset(seed=2)
    clear_scene(env)
    a, b = env.vehicles["vehicle_0"].ego, env.vehicles["vehicle_1"].ego
    b.position = a.position + 3.0 * np.array([np.cos(a.heading), np.sin(a.heading)])  # across a's bonnet
    b.heading = a.heading + np.pi / 2
    policy = POLICIES["expert"]()
    policy.reset(env)
    infos = {}
    while env.agents and not any(v.score.done for v in env.vehicles.values()):
        obs, _, _, _, infos = env.step(policy.act(env, obs))
    for v in env.vehicles.values():
        assert v.score.status == "crashed"
        assert v.score.count("collision_vehicle") == 1 and v.score.connected_collisions == 1
    assert infos["rsu_0"]["collisions_connected"] == 2.0


def test_hitting_a_parked_car_is_a_vehicle_collision_but_not_a_connected_one(clear_scene):
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing", traffic_scale=0.0)
    obs, _ = env.reset(seed=2)
    clear_scene(env)
    ego = env.vehicles["vehicle_0"].ego
    env.world.add_parked(ego.position + 3.0 * np.array([np.cos(ego.heading), np.sin(ego.heading)]), ego.heading)
    policy = POLICIES["expert"]()
    policy.reset(env)
    while env.agents and not env.vehicles["vehicle_0"].score.done:
        obs, _, _, _, infos = env.step(policy.act(env, obs))
    score = env.vehicles["vehicle_0"].score
    assert score.status == "crashed" and score.count("collision_vehicle") == 1
    assert score.connected_collisions == 0


@pytest.mark.parametrize("ped_speed, lead", [(2.0, 0.6), (1.0, 1.0)])
def test_a_pedestrian_grazed_as_it_clears_the_lane_is_a_vru_collision(clear_scene, ped_speed, lead):
    """The bonnet clips a pedestrian who has nearly crossed: highway-env's ``impact`` (bodies that will
    intersect within the tick) crashes the car, and the pedestrian is crashed in the same tick, so the
    collision is scored against a VRU (it was scored a vehicle collision with no partner before)."""
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing", traffic_scale=0.0)
    env.reset(seed=2)
    clear_scene(env)
    v = env.vehicles["vehicle_0"]
    _place(v, 10.0, 8.0)
    ahead, h = v.route.point_at(22.0), v.ego.heading
    left = np.array([-np.sin(h), np.cos(h)])
    t_centre = (12.0 - v.ego.LENGTH / 2) / 8.0 - lead  # [s] the pedestrian is on the lane centre `lead` s early
    ped = env.world.add_vru("pedestrian", np.stack([ahead + left * ped_speed * t_centre, ahead - left * 6.0]),
                            speed=ped_speed)
    t = (np.arange(S.T_FUTURE) + 1) * S.POLICY_DT
    plan = np.stack([8.0 * t, np.zeros_like(t)], axis=1).astype(np.float32)  # straight on at 8 m/s
    while env.agents and not v.score.done:
        env.step({"vehicle_0": plan})
    assert v.score.status == "crashed" and v.score.infractions == ["collision_vru"]
    assert v.score.connected_collisions == 0
    assert ped.crashed  # and so stops (VulnerableRoadUser.step)
