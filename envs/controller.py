"""PID waypoint follower shared by every planner (DESIGN section 3), in the style of TCP / CoDriving.

A plan is 10 waypoints 0.2 s apart in the ego frame at planning time. The follower fixes them in the
world when the plan arrives and, at every simulation tick, (1) reads the speed the plan asks for at the
current time along it (progress along the vehicle's heading, so waypoint noise averages out), tracked by a
speed PID on acceleration, and (2) steers towards an aim point on
the plan a speed-dependent distance ahead, with a turn PID on the heading error to that point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from d2p_rl.geometry import frame_to_world, world_to_frame
from d2p_rl.spaces import POLICY_DT

FOLLOWER_VERSION = "2"
"""Version of how a plan becomes motion, recorded in every dataset manifest (``versions["follower"]``): the
same plan drives differently under another version, so data and planners of two versions do not mix.
"1": speed read from waypoint segment lengths; "2": progress along the vehicle's heading (:meth:`desired_speed`)."""


@dataclass
class PIDConfig:
    kp: float
    ki: float
    kd: float
    window: int = 20  # ticks kept for the integral term


@dataclass
class FollowerConfig:
    """Gains and limits of the waypoint follower; units in comments."""

    speed: PIDConfig  # error [m/s] -> acceleration [m/s2]
    turn: PIDConfig  # heading error [rad] -> steering angle [rad]
    max_accel: float = 3.0  # [m/s2]
    max_brake: float = 6.0  # [m/s2]
    max_steer: float = math.radians(45.0)  # [rad]
    stop_speed: float = 0.3  # [m/s] plans asking for less than this brake to a standstill
    aim_min: float = 2.5  # [m] minimum aim distance
    aim_time: float = 0.45  # [s] aim distance grows with speed by this horizon

    @classmethod
    def default(cls) -> FollowerConfig:
        return cls(speed=PIDConfig(kp=2.5, ki=0.2, kd=0.0), turn=PIDConfig(kp=1.4, ki=0.05, kd=0.1))


class PID:
    """A discrete PID with a windowed integral (as TCP's controller)."""

    def __init__(self, cfg: PIDConfig, dt: float) -> None:
        self.cfg, self.dt = cfg, dt
        self.reset()

    def reset(self) -> None:
        self._errors: list[float] = []

    def __call__(self, error: float) -> float:
        self._errors.append(error)
        self._errors = self._errors[-self.cfg.window:]
        integral = sum(self._errors) * self.dt
        deriv = (self._errors[-1] - self._errors[-2]) / self.dt if len(self._errors) >= 2 else 0.0
        return self.cfg.kp * error + self.cfg.ki * integral + self.cfg.kd * deriv


class WaypointFollower:
    """Tracks one vehicle's latest plan at simulation frequency; outputs highway-env actions."""

    def __init__(self, cfg: FollowerConfig, sim_dt: float) -> None:
        self.cfg, self.sim_dt = cfg, sim_dt
        self.speed_pid = PID(cfg.speed, sim_dt)
        self.turn_pid = PID(cfg.turn, sim_dt)
        self._world_path: np.ndarray | None = None
        self._t = 0.0

    def reset(self) -> None:
        self.speed_pid.reset()
        self.turn_pid.reset()
        self._world_path = None

    def set_plan(self, waypoints: np.ndarray, pose: tuple[float, float, float]) -> None:
        """Fix a plan (T_f, 2) given in the ego frame at ``pose`` into world coordinates."""
        path = np.concatenate([np.zeros((1, 2)), np.asarray(waypoints, dtype=np.float64)])
        self._world_path = frame_to_world(path, pose)  # (T_f + 1, 2): the start point, then waypoints
        self._t = 0.0

    def desired_speed(self, heading: float) -> float:
        """Speed the plan asks for at the current time: the mean progress per ``POLICY_DT`` between
        consecutive waypoints around ``t``, measured along the vehicle's current ``heading`` [rad].

        Signed progress rather than segment length: zero-mean noise on the waypoints (a learned planner's
        jitter, PPO's exploration) then averages out, where the length of a noisy segment is biased upwards
        and a noisy stop plan would read as a crawl (|noise| / 0.2 s). A plan pointing backwards asks for
        a negative speed, i.e. a stop. On the expert's smooth plans the two readings agree up to the
        cosine of the small angle between heading and path. The segment from the vehicle to the first
        waypoint is left out, as TCP does, so a lateral offset from the plan does not read as a speed demand.
        """
        wps = self._world_path[1:]
        forward = np.array([math.cos(heading), math.sin(heading)])
        seg = np.diff(wps, axis=0) @ forward / POLICY_DT  # (T_f - 1,) [m/s] progress along the heading
        i = min(int(self._t / POLICY_DT), len(seg) - 1)
        return float(seg[i: i + 2].mean())

    def control(self, pose: tuple[float, float, float], speed: float) -> dict[str, float]:
        """highway-env action ``{"steering" [rad], "acceleration" [m/s2]}`` for the current tick."""
        if self._world_path is None:
            return {"steering": 0.0, "acceleration": -min(self.cfg.max_brake, speed / self.sim_dt)}
        cfg = self.cfg
        v_des = self.desired_speed(pose[2])
        if v_des < cfg.stop_speed:
            accel = -min(cfg.max_brake, max(speed, 0.0) / self.sim_dt)
            self.speed_pid.reset()
        else:
            accel = float(np.clip(self.speed_pid(v_des - speed), -cfg.max_brake, cfg.max_accel))
        local = world_to_frame(self._world_path, pose)  # (T_f + 1, 2) in the current ego frame
        dist = np.linalg.norm(local, axis=1)
        aim_dist = max(cfg.aim_min, cfg.aim_time * max(speed, v_des))
        ahead = np.nonzero((dist >= aim_dist) & (local[:, 0] > 0.0))[0]
        if not len(ahead):  # a short plan: aim at its farthest point still ahead of the vehicle
            ahead = np.nonzero(local[:, 0] > 0.5)[0][::-1]
        if len(ahead) and speed > 0.05:
            aim = local[ahead[0]]
            heading_error = math.atan2(aim[1], aim[0])  # > 0: aim lies to the left
            steer_left = float(np.clip(self.turn_pid(heading_error), -cfg.max_steer, cfg.max_steer))
        else:
            steer_left = 0.0
            self.turn_pid.reset()
        if speed + accel * self.sim_dt < 0.0:  # never reverse
            accel = -max(speed, 0.0) / self.sim_dt
        self._t += self.sim_dt
        # highway-env's positive steering increases the world heading, a turn to the visual right.
        return {"steering": -steer_left, "acceleration": accel}
