"""The PID waypoint follower tracks straight and turning plans within stated tolerances."""

import math

import numpy as np

from d2p_rl import spaces as S
from d2p_rl.envs.controller import FollowerConfig, WaypointFollower
from d2p_rl.envs.world import EgoVehicle, V2XWorld
from d2p_rl.geometry import world_to_frame


def _drive(plan_fn, seconds, speed0, heading0=0.0):
    world = V2XWorld(config={"simulation_frequency": 15})
    world.reset_world(0)
    ego = EgoVehicle(world.road, np.array([0.0, 200.0]), heading=heading0, speed=speed0)  # far from roads
    world.road.vehicles.append(ego)
    follower = WaypointFollower(FollowerConfig.default(), world.sim_dt)
    traj = []
    for _ in range(int(round(seconds / S.POLICY_DT))):
        pose = (float(ego.position[0]), float(ego.position[1]), float(ego.heading))
        follower.set_plan(plan_fn(pose), pose)
        for _ in range(3):
            p = (float(ego.position[0]), float(ego.position[1]), float(ego.heading))
            ego.act(follower.control(p, ego.speed))
            world.road.step(world.sim_dt)
            traj.append((ego.position.copy(), ego.speed))
    return traj


def test_straight_plan_reaches_planned_speed_and_stays_on_line():
    v = 8.0
    traj = _drive(lambda pose: np.stack([np.arange(1, 11) * 0.2 * v, np.zeros(10)], 1), 4.0, speed0=4.0)
    positions = np.array([p for p, _ in traj])
    speeds = np.array([s for _, s in traj])
    assert abs(speeds[-15:].mean() - v) < 0.3  # [m/s] after 3 s
    assert np.abs(positions[:, 1] - 200.0).max() < 0.05  # [m] lateral


def test_stop_plan_brakes_to_standstill_without_reversing():
    traj = _drive(lambda pose: np.zeros((10, 2)), 3.0, speed0=8.0)
    speeds = np.array([s for _, s in traj])
    assert speeds.min() >= 0.0 and speeds[-1] < 0.05


def test_turning_plan_tracks_a_circle():
    radius, v = 12.0, 6.0
    centre = np.array([0.0, 200.0 + radius])  # on the heading-0 vehicle's visual right: world +y

    def plan(pose):
        # the circle ahead of the vehicle's projection onto it, in its frame
        ang0 = math.atan2(pose[1] - centre[1], pose[0] - centre[0])
        angs = ang0 + np.arange(1, 11) * 0.2 * v / radius
        pts = centre + radius * np.stack([np.cos(angs), np.sin(angs)], 1)
        return world_to_frame(pts, pose)

    traj = _drive(plan, 5.0, speed0=v)
    positions = np.array([p for p, _ in traj])
    err = np.abs(np.linalg.norm(positions - centre, axis=1) - radius)
    assert err[15:].max() < 0.5  # [m] radial error once settled
    swept = math.atan2(positions[-1, 1] - centre[1], positions[-1, 0] - centre[0]) - math.atan2(-radius, 0)
    assert swept > 1.5  # it actually turned (rad)


def test_noisy_stop_plan_does_not_creep():
    """Zero-mean waypoint noise (a learned planner's jitter, PPO's exploration) must not read as a speed: the
    follower measures progress along the heading, so a stop plan with 0.2 m of noise per coordinate stays put
    (the length of noisy segments would read ~1.8 m/s and creep)."""
    rng = np.random.default_rng(0)
    traj = _drive(lambda pose: rng.normal(0.0, 0.2, (10, 2)), 6.0, speed0=0.0)
    positions = np.array([p for p, _ in traj])
    assert np.linalg.norm(positions[-1] - positions[0]) < 1.0  # [m] over 6 s


def test_noisy_straight_plan_keeps_its_mean_speed():
    v = 6.0
    rng = np.random.default_rng(1)
    traj = _drive(lambda pose: np.stack([np.arange(1, 11) * 0.2 * v, np.zeros(10)], 1) + rng.normal(0.0, 0.2, (10, 2)),
                  6.0, speed0=v)
    speeds = np.array([s for _, s in traj])
    assert abs(speeds[15:].mean() - v) < 0.5  # [m/s]
