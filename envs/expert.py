"""The privileged expert that drives the connected vehicles for data collection (DESIGN section 3).

It sees the true state and intent of every road user (no occlusion, no noise) and plans like the
rule-based autopilot of carla_garage:

1. **Path**: its own route ahead, with a speed limit from curvature (``v <= sqrt(a_lat / kappa)``).
2. **Leaders**: anything on its path ahead is followed with IDM.
3. **Conflicts**: every other moving road user is extrapolated at its current speed along its intended
   path (a car's route, a VRU's path) for ``horizon`` seconds; where that forecast comes within a
   radius of the own path, the expert compares the time windows in which both would occupy the
   conflict zone. If they overlap within ``time_gap`` it yields: a virtual stopped leader
   ``stop_margin`` before the conflict point. Once it can no longer stop before a car's zone it
   commits. ``forecast: velocity`` (``expert_cv``) extrapolates every road user along its current velocity
   instead, which the rasters' ``vx`` / ``vy`` layers show: labels that depend only on what a planner can
   observe (no routes, no intents), at 1.6 DS less on ``default`` (results, session 17).
   Between connected vehicles the one with the lower lane priority (then the higher index) yields, so
   two experts never wait for each other; but one that can no longer stop before the zone (it did not
   yield: a learned planner at its wheel) is yielded to like any other car, so that DAgger labels teach
   the right of way's holder to avoid a crash rather than to insist on its priority.
   ``ignore`` plans as if the named kinds of road user (``vrus``, ``vehicles``) were not there: the label of a
   counterfactual state with them erased from the rasters, which teaches a planner that they matter.

It outputs the same 10 waypoints (0.2 s apart, ego frame) as any planner and drives through the env's
PID follower, so its score is what a planner can reach.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle

from d2p_rl import spaces as S
from d2p_rl.config import check_choice
from d2p_rl.envs.world import EgoVehicle, VulnerableRoadUser, box_distance, pose_of
from d2p_rl.geometry import frame_to_world, world_to_frame


@dataclass
class ExpertConfig:
    cruise_speed: float = 8.0  # [m/s]
    max_lat_acc: float = 2.5  # [m/s2] sets the speed limit in turns
    comfort_decel: float = 3.0  # [m/s2] IDM comfortable deceleration
    max_accel: float = 2.0  # [m/s2] IDM maximum acceleration
    max_decel: float = 6.0  # [m/s2] the hardest the follower can brake (commit test)
    time_headway: float = 1.2  # [s] IDM
    min_gap: float = 2.5  # [m] IDM jam distance
    lookahead: float = 45.0  # [m] of own path examined
    path_step: float = 1.0  # [m] path sampling
    horizon: float = 4.0  # [s] constant-velocity forecast of others
    forecast_dt: float = 0.2  # [s]
    time_gap: float = 1.0  # [s] required separation of time windows at a conflict
    radius_vehicle: float = 3.0  # [m] a car closer than this to the path is in conflict
    radius_vru: float = 2.5  # [m]
    stop_margin: float = 2.0  # [m] stop this far before a conflict zone (front bumper)
    moving_speed: float = 0.3  # [m/s] slower objects are not forecast, only followed
    lateral_margin: float = 0.5  # [m] clearance kept between the own body and another's footprint
    same_direction: float = 0.7  # cosine above which a road user moves along our path (followed, not yielded to)
    # how conflicts are forecast (a name in FORECASTS): "route" along each road user's intended path
    # (privileged), "velocity" along its current velocity (observable)
    forecast: str = "route"
    # kinds of road user (names in ROAD_USER_KINDS) planned as if they were not there: the counterfactual
    # label of a state with them erased from the rasters (`collect counterfactual=...`)
    ignore: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        check_choice("expert.forecast", self.forecast, list(FORECASTS))
        for i, kind in enumerate(self.ignore):
            check_choice(f"expert.ignore[{i}]", kind, list(ROAD_USER_KINDS))


def is_vru(o) -> bool:
    """A cyclist or pedestrian: drawn in the rasters' ``vrus`` layer."""
    return isinstance(o, VulnerableRoadUser)


def is_vehicle(o) -> bool:
    """Any other road user (moving, parked, connected): drawn in the ``vehicles`` layer."""
    return not isinstance(o, VulnerableRoadUser)


ROAD_USER_KINDS = {"vrus": is_vru, "vehicles": is_vehicle}
"""Road-user kind -> membership test; each name is also the raster layer the kind is drawn in
(``spaces.EGO_CHANNELS`` / ``spaces.RSU_CHANNELS``), so erasing the layer erases exactly that kind."""


def route_forecast(env, o, times: np.ndarray, ego_name: str | None) -> np.ndarray:
    """(H, 2) where ``o`` will be at ``times`` [s] at its current speed along its intended path (privileged:
    the route of a car, the path of a VRU, the route of connected vehicle ``ego_name``)."""
    speed = max(float(o.speed), 0.0)
    if isinstance(o, VulnerableRoadUser):
        return np.array([o._pose_at(min(o.s + speed * t, o.path_length))[0] for t in times])
    if ego_name is not None:
        w = env.vehicles[ego_name]
        return w.route.points_at(w.score.position_s + speed * times)
    if isinstance(o, ControlledVehicle) and o.route:
        return np.array(o.predict_trajectory_constant_speed(times)[0])
    return velocity_forecast(env, o, times, ego_name)  # no known path: straight on


def velocity_forecast(env, o, times: np.ndarray, ego_name: str | None) -> np.ndarray:
    """(H, 2) where ``o`` will be at ``times`` [s] moving on at its current velocity: what its position and
    velocity (the rasters' ``vx`` / ``vy``) say, without its route or intent."""
    return o.position + times[:, None] * o.velocity


FORECASTS = {"route": route_forecast, "velocity": velocity_forecast}
"""``ExpertConfig.forecast`` -> f(env, road user, times (H,), connected-vehicle name or None) -> (H, 2)."""


def idm_accel(v: float, v0: float, gap: float, dv: float, cfg: ExpertConfig) -> float:
    """IDM acceleration for speed ``v``, desired speed ``v0``, bumper gap and approach rate ``dv``."""
    free = 1.0 - (v / max(v0, 1e-3)) ** 4
    if gap is None:
        return cfg.max_accel * free
    s_star = cfg.min_gap + max(0.0, v * cfg.time_headway + v * dv / (2 * np.sqrt(cfg.max_accel * cfg.comfort_decel)))
    return cfg.max_accel * (free - (s_star / max(gap, 0.1)) ** 2)


def travel_time(distance: float, v: float, accel: float, v_max: float) -> float:
    """[s] to cover ``distance`` from speed ``v`` accelerating at ``accel`` up to ``v_max``."""
    if distance <= 0.0:
        return 0.0
    v = min(max(v, 0.0), v_max)
    d_acc = (v_max**2 - v**2) / (2 * accel)
    if distance <= d_acc:
        return (-v + np.sqrt(v * v + 2 * accel * distance)) / accel
    return (v_max - v) / accel + (distance - d_acc) / v_max


class ExpertPolicy:
    """Privileged rule-based driver; see the module docstring."""

    def __init__(self, cfg: ExpertConfig | None = None) -> None:
        self.cfg = cfg or ExpertConfig()

    def reset(self, env) -> None:
        pass

    def act(self, env, observations: dict) -> dict[str, np.ndarray]:
        return {a: self.plan(env, a) for a in env.agents if a in env.vehicles}

    # ------------------------------------------------------------------------------------------------------
    def _path(self, route, s0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg = self.cfg
        sig = np.arange(s0, min(s0 + cfg.lookahead, route.length) + 1e-6, cfg.path_step)
        if len(sig) < 3:
            sig = np.linspace(s0, route.length + 2 * cfg.path_step, 3)
        pts = route.points_at(sig)
        d = np.diff(pts, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        kappa = np.abs(np.gradient(heading, cfg.path_step)) if len(heading) > 1 else np.zeros(1)
        kappa = np.concatenate([kappa, kappa[-1:]])
        v_curve = np.sqrt(cfg.max_lat_acc / np.maximum(kappa, 1e-4))
        return sig, pts, np.minimum(cfg.cruise_speed, v_curve)

    def plan(self, env, agent: str) -> np.ndarray:
        cfg = self.cfg
        me = env.vehicles[agent]
        ego = me.ego
        v = max(float(ego.speed), 0.0)
        s0 = me.score.position_s
        sig, pts, v_ref = self._path(me.route, s0)
        # the speed allowed now: every curve ahead reachable with comfortable braking
        v0 = float(np.min(np.sqrt(v_ref**2 + 2 * cfg.comfort_decel * np.maximum(sig - s0 - 3.0, 0.0))))
        others = self._others(env, agent)  # once per plan: leaders and conflicts examine the same road users
        if cfg.ignore:
            ignored = [ROAD_USER_KINDS[k] for k in cfg.ignore]
            others = [o for o in others if not any(test(o) for test in ignored)]
        leaders = self._leaders(me, sig, pts, others)
        leaders += self._conflicts(env, agent, me, sig, pts, v, others)
        # roll IDM forward over the plan horizon; leaders keep their speed along the path
        s, speed, arcs = s0, v, []
        t = 0.0
        for _ in range(S.T_FUTURE):
            gaps = [(ls + lv * t - s - l_half, lv) for ls, lv, l_half in leaders]
            gap, lead_v = min(gaps, key=lambda g: g[0]) if gaps else (None, 0.0)
            a = idm_accel(speed, v0, gap, speed - lead_v, cfg)
            a = min(max(float(a), -cfg.max_decel), cfg.max_accel)  # np.clip on a scalar costs ~10x more
            new_speed = max(0.0, speed + a * S.POLICY_DT)
            s += 0.5 * (speed + new_speed) * S.POLICY_DT
            speed = new_speed
            t += S.POLICY_DT
            arcs.append(s)
        return world_to_frame(me.route.points_at(arcs), pose_of(ego)).astype(np.float32)

    def _others(self, env, agent: str) -> list:
        """The road users ``agent`` plans around: all of them (privileged); subclasses may restrict it."""
        ego = env.vehicles[agent].ego
        return [o for o in env.world.road.vehicles if o is not ego]

    def _leaders(self, me, sig, pts, others: list) -> list[tuple[float, float, float]]:
        """Objects on the own path ahead: (arclength of their centre, speed along path, bumper offset)."""
        ego, cfg = me.ego, self.cfg
        out = []
        for o in others:
            d = box_distance(pts, o)  # (K,) from the path to the object's footprint
            k = int(np.argmin(d))
            if d[k] > ego.WIDTH / 2 + cfg.lateral_margin or self._behind(ego, o):
                continue
            tangent = pts[min(k + 1, len(pts) - 1)] - pts[max(k - 1, 0)]
            tangent = tangent / max(np.linalg.norm(tangent), 1e-6)
            v_along = max(0.0, float(np.dot(o.velocity, tangent)))
            out.append((float(sig[k]), v_along, (ego.LENGTH + o.LENGTH) / 2))
        return out

    @staticmethod
    def _behind(ego, o) -> bool:
        heading = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        return float(np.dot(o.position - ego.position, heading)) < 0.0

    def _priority(self, env, agent: str) -> tuple[int, int]:
        v = env.vehicles[agent]
        lane = env.world.road.network.get_lane(v.route.junction_lane)
        return lane.priority, -env.vehicle_agents.index(agent)

    def _conflicts(self, env, agent, me, sig, pts, v, others: list) -> list[tuple[float, float, float]]:
        """Virtual stops before conflict zones that another road user will occupy when we would."""
        cfg = self.cfg
        ego = me.ego
        times = np.arange(0.0, cfg.horizon + 1e-9, cfg.forecast_dt)
        ego_names = {id(w.ego): name for name, w in env.vehicles.items()}
        my_priority = self._priority(env, agent)
        stops = []
        for o in others:
            if o.crashed or o.speed < cfg.moving_speed or self._behind(ego, o):
                continue
            name = ego_names.get(id(o))
            if name is not None and name not in env.agents:
                continue
            yields_to_us = name is not None and self._priority(env, name) < my_priority
            radius = cfg.radius_vru if isinstance(o, VulnerableRoadUser) else cfg.radius_vehicle
            forecast = FORECASTS[cfg.forecast](env, o, times, ego_names.get(id(o)))  # (H, 2)
            dist = np.linalg.norm(pts[:, None, :] - forecast[None, :, :], axis=-1)  # (K, H)
            hit = dist < radius
            if not hit.any():
                continue
            rows = np.nonzero(hit.any(axis=1))[0]
            cols = np.nonzero(hit.any(axis=0))[0]
            k = rows[0]
            tangent = pts[min(k + 1, len(pts) - 1)] - pts[max(k - 1, 0)]
            on_path = dist[:, 0].min() < radius
            aligned = np.dot(o.velocity, tangent) > cfg.same_direction * o.speed * np.linalg.norm(tangent)
            if on_path and aligned:
                continue  # already on our path, moving along it: a leader to follow, not a stream to yield to
            s_in, s_out = float(sig[rows[0]]), float(sig[rows[-1]])
            t_in, t_out = float(times[cols[0]]), float(times[cols[-1]])
            if yields_to_us and o.speed * t_in > o.speed**2 / (2 * cfg.max_decel):
                continue  # a connected vehicle with lower priority that can still stop yields to us
            front = s_in - me.score.position_s - ego.LENGTH / 2
            if front < v * v / (2 * cfg.max_decel) and not isinstance(o, (VulnerableRoadUser, EgoVehicle)):
                continue  # too late to stop before the zone: commit and clear it
            t_me_in = travel_time(front, v, cfg.max_accel, cfg.cruise_speed)
            t_me_out = travel_time(s_out - me.score.position_s + ego.LENGTH, v, cfg.max_accel, cfg.cruise_speed)
            if t_me_in < t_out + cfg.time_gap and t_in < t_me_out + cfg.time_gap:
                stops.append((s_in - cfg.stop_margin, 0.0, ego.LENGTH / 2))
        return stops


_VEHICLE_LAYER = S.EGO_CHANNELS.index("vehicles")
_VRU_LAYER = S.EGO_CHANNELS.index("vrus")
_EGO_CELLS = S.EGO_GRID.cell_centres()  # (H, W, 2) frame coordinates of the ego raster's pixel centres


def seen_objects(env, agent: str) -> list:
    """The road users drawn in ``agent``'s current ego raster (line of sight and view window applied).

    An object counts as seen when a set pixel of its own layer (``vrus`` for cyclists and pedestrians,
    ``vehicles`` otherwise) lies on its footprint (within one pixel): a car half hidden by a building
    corner is seen by its visible half. Reading each kind from its own layer keeps a pedestrian standing
    next to a parked car from being "seen" through the car's pixels; two touching objects of one kind may
    still lend each other pixels, which in the scenes of this env is rare.
    """
    me = env.vehicles[agent]
    frame = me.history[-1]  # (C, H, W) current frame
    pose = pose_of(me.ego)
    points = {}
    for layer in (_VEHICLE_LAYER, _VRU_LAYER):
        occupied = frame[layer] > 0  # (H, W)
        points[layer] = frame_to_world(_EGO_CELLS[occupied], pose) if occupied.any() else None  # (n, 2)
    seen = []
    for o in env.world.road.vehicles:
        p = points[_VRU_LAYER if isinstance(o, VulnerableRoadUser) else _VEHICLE_LAYER]
        if o is not me.ego and p is not None and box_distance(p, o).min() <= S.EGO_GRID.res:
            seen.append(o)
    return seen


class EgoViewExpert(ExpertPolicy):
    """The expert restricted to what each vehicle's own raster shows now: the same planner, but a road
    user it cannot see (behind a building, outside the 48 x 48 m window) does not exist for it.

    It measures what seeing beyond the own raster is worth on a benchmark: DS(``expert``) -
    DS(``expert_ego``) is what the hidden road users cost a driver as good as the expert. It is an
    estimate, not a bound: a more cautious ego-only driver can do better, and the RSU does not show
    everything the privileged expert knows (intents, exact speeds). It remembers nothing between steps
    and never labels data; it is a diagnostic of benchmarks (is the RSU needed here?), not a teacher.
    """

    def _others(self, env, agent: str) -> list:
        return seen_objects(env, agent)
