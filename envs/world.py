"""The simulated world: highway-env's 4-way intersection with corner buildings, IDM traffic and VRUs.

``V2XWorld`` subclasses highway-env's ``IntersectionEnv`` to keep its road network, vehicle kinematics,
IDM traffic and right-of-way regulation, but is driven by :class:`d2p_rl.envs.core.V2XParallelEnv`
rather than through gymnasium's ``step``: highway-env's own observation and reward are never computed.
Cyclists and pedestrians (highway-env has none) are :class:`VulnerableRoadUser` objects that walk or
ride a polyline at constant speed and collide like any vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from d2p_rl.envs.regulation import FastRegulatedRoad

LANE_WIDTH = AbstractLane.DEFAULT_WIDTH  # [m]
ACCESS_LENGTH = 100.0  # [m] length of highway-env's approach and exit lanes
OUTER_DISTANCE = 11.0  # [m] from the centre to where approach lanes end (right-turn radius + half a lane)

# Lane priorities of highway-env's intersection: horizontal roads (approaches 1 and 3) have right of way.
MANEUVERS = ("left", "straight", "right")


def exit_for(approach: int, maneuver: str) -> int:
    """Exit road index reached from ``approach`` by ``maneuver`` in highway-env's intersection."""
    offset = {"left": 1, "straight": 2, "right": -1}[maneuver]
    return (approach + offset) % 4


def maneuver_for(approach: int, exit_road: int) -> str:
    """Inverse of :func:`exit_for`."""
    return {1: "left", 2: "straight", 3: "right"}[(exit_road - approach) % 4]


class BackgroundVehicle(IDMVehicle):
    """highway-env's IDM traffic with the intersection env's parameters, without mutating IDMVehicle.

    ``IntersectionEnv._make_vehicles`` sets these on the IDMVehicle class itself; a subclass keeps the
    same behaviour while leaving the global class alone.
    """

    DISTANCE_WANTED = 7.0  # [m] jam distance
    COMFORT_ACC_MAX = 6.0  # [m/s2]
    COMFORT_ACC_MIN = -3.0  # [m/s2]

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        """IDM, except that a cyclist or pedestrian beside the car (behind its front bumper) is no leader:
        stock IDM brakes for it at a negative gap and parks the car on the crossing, where the VRU then
        waits for the car for ever."""
        if (ego_vehicle is self and isinstance(front_vehicle, VulnerableRoadUser)
                and self.lane_distance_to(front_vehicle) < self.LENGTH / 2):
            front_vehicle = None
        return super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)

    def step(self, dt: float) -> None:
        """highway-env's IDM brakes through zero and reverses into followers when a leader stops close
        ahead; a car brakes to a standstill instead."""
        if not self.crashed:
            self.action["acceleration"] = max(float(self.action["acceleration"]), -max(self.speed, 0.0) / dt)
        super().step(dt)


class EgoVehicle(Vehicle):
    """A connected automated vehicle: highway-env's kinematic bicycle, steered by our waypoint follower."""


def _take_impact(obj: Vehicle) -> None:
    """highway-env's collision rule for a road user with its own ``step``: an ``impact`` (set by
    ``handle_collisions`` when two bodies will intersect within the tick) means a crash, as in
    ``Vehicle.step``. Without it the other party of such a collision was crashed one tick late or never,
    so the ego's crash found no partner (scored a vehicle collision instead of a VRU one)."""
    if obj.impact is not None:
        obj.crashed = True
    obj.impact = None


class VulnerableRoadUser(Vehicle):
    """A cyclist or pedestrian moving along a polyline at constant speed; it stops when it collides."""

    KIND = "vru"

    def __init__(self, road, path: np.ndarray, speed: float, s0: float = 0.0) -> None:
        self.path = np.asarray(path, dtype=np.float64)
        seg = np.diff(self.path, axis=0)
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self._seg_heading = np.arctan2(seg[:, 1], seg[:, 0])
        self.s = float(s0)
        position, heading = self._pose_at(self.s)
        super().__init__(road, position, heading, speed, predition_type="zero_steering")

    @property
    def path_length(self) -> float:
        return float(self._cum[-1])

    @property
    def finished(self) -> bool:
        return self.s >= self.path_length

    def _pose_at(self, s: float) -> tuple[np.ndarray, float]:
        i = int(np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._seg_len) - 1))
        frac = (s - self._cum[i]) / max(self._seg_len[i], 1e-9)
        return self.path[i] + frac * (self.path[i + 1] - self.path[i]), float(self._seg_heading[i])

    def act(self, action: dict | str | None = None) -> None:
        """VRUs follow their path; they take no actions."""

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """Positions and headings along the own path at constant speed (what the regulation asks for);
        closed form, instead of highway-env's deep copy of the whole road."""
        poses = [self._pose_at(min(self.s + self.speed * t, self.path_length)) for t in times]
        return [p for p, _ in poses], [h for _, h in poses]

    def _blocked(self, lookahead: float) -> bool:
        """A vehicle body stands on the path just ahead: the VRU waits rather than walk into it."""
        ahead, _ = self._pose_at(min(self.s + lookahead, self.path_length))
        for v in self.road.vehicles:
            if v is self or isinstance(v, VulnerableRoadUser):
                continue
            if np.linalg.norm(v.position - ahead) < v.diagonal / 2 + 0.3 and box_distance(ahead, v) < 0.3:
                return True
        return False

    def step(self, dt: float) -> None:
        if self.crashed:
            self.speed = 0.0
        if not self._blocked(self.LENGTH / 2 + 0.5):
            self.s += self.speed * dt
        pos, self.heading = self._pose_at(min(self.s, self.path_length))
        self.position = pos + (self.impact if self.impact is not None else 0.0)
        _take_impact(self)
        self.on_state_update()


def pose_of(vehicle: Vehicle) -> tuple[float, float, float]:
    """(x [m], y [m], heading [rad]) of a highway-env vehicle: the frame its observations and plans are in."""
    return float(vehicle.position[0]), float(vehicle.position[1]), float(vehicle.heading)


def box_distance(point: np.ndarray, obj) -> float:
    """[m] from ``point`` to the rectangle of a highway-env road object (0 inside)."""
    c, s = np.cos(obj.heading), np.sin(obj.heading)
    d = np.asarray(point, dtype=np.float64) - obj.position
    x, y = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    return np.hypot(np.maximum(np.abs(x) - obj.LENGTH / 2, 0.0), np.maximum(np.abs(y) - obj.WIDTH / 2, 0.0))


class Pedestrian(VulnerableRoadUser):
    KIND = "pedestrian"
    LENGTH = 0.6  # [m]
    WIDTH = 0.6  # [m]


class Cyclist(VulnerableRoadUser):
    KIND = "cyclist"
    LENGTH = 1.8  # [m]
    WIDTH = 0.7  # [m]


VRU_CLASSES: dict[str, type[VulnerableRoadUser]] = {"pedestrian": Pedestrian, "cyclist": Cyclist}


class ParkedVehicle(Vehicle):
    """A car parked at the kerb: it never moves, blocks the line of sight of vehicle-mounted sensors like
    any car (the RSU, mounted high, sees over it) and can be hit. It stands off the lanes, so IDM traffic
    does not follow it and the expert does not treat it as a leader."""

    def act(self, action: dict | str | None = None) -> None:
        """Parked: no actions."""

    def step(self, dt: float) -> None:
        self.speed = 0.0
        _take_impact(self)
        self.on_state_update()

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """It stays where it is (closed form, for the regulation's conflict checks)."""
        return [self.position.copy() for _ in times], [self.heading for _ in times]


@dataclass
class Route:
    """A vehicle's route: its lanes, a dense centre polyline and the maneuver at the intersection."""

    approach: int
    exit: int
    maneuver: str
    lane_indices: list[tuple[str, str, int]]
    polyline: np.ndarray  # (K, 2) world coordinates, ~0.5 m apart
    cumlen: np.ndarray  # (K,) arclength [m]
    turn_end: float  # [m] arclength where the intersection connector ends (the command becomes straight)

    @property
    def length(self) -> float:
        return float(self.cumlen[-1])

    @property
    def junction_lane(self) -> tuple[str, str, int]:
        """The lane through the intersection (``ir<a> -> il<e>``): its priority says who yields."""
        return self.lane_indices[1]

    def point_at(self, s: float) -> np.ndarray:
        """World point at arclength ``s`` (clamped to the route): :meth:`points_at` of one value. The hot
        callers (the expert's path, forecasts and plan rollout) pass all their arclengths at once."""
        return self.points_at(np.array([s], dtype=np.float64))[0]

    def points_at(self, s: np.ndarray) -> np.ndarray:
        """World points at the arclengths ``s`` (N,) -> (N, 2), each clamped to the route."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)  # (N,)
        i = np.clip(np.searchsorted(self.cumlen, s, side="right") - 1, 0, len(self.cumlen) - 2)  # (N,)
        seg = self.cumlen[i + 1] - self.cumlen[i]  # (N,)
        frac = (s - self.cumlen[i]) / np.maximum(seg, 1e-9)  # (N,)
        return self.polyline[i] + frac[:, None] * (self.polyline[i + 1] - self.polyline[i])  # (N, 2)


def build_route(network, approach: int, exit_road: int, start_s: float, exit_length: float,
                step: float = 0.5) -> Route:
    """Route from ``start_s`` on approach ``approach`` through the intersection to ``exit_length`` m
    into exit road ``exit_road``."""
    lanes = [(f"o{approach}", f"ir{approach}", 0), (f"ir{approach}", f"il{exit_road}", 0),
             (f"il{exit_road}", f"o{exit_road}", 0)]
    spans = [(start_s, network.get_lane(lanes[0]).length), (0.0, network.get_lane(lanes[1]).length),
             (0.0, exit_length)]
    pts = []
    turn_end = 0.0
    for k, (idx, (a, b)) in enumerate(zip(lanes, spans)):
        lane = network.get_lane(idx)
        n = max(2, int(np.ceil((b - a) / step)) + 1)
        s = np.linspace(a, b, n)
        p = np.array([lane.position(si, 0.0) for si in s])
        pts.append(p if k == 0 else p[1:])
        if k == 1:
            turn_end = (spans[0][1] - spans[0][0]) + (b - a)
    poly = np.concatenate(pts)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    return Route(approach, exit_road, maneuver_for(approach, exit_road), lanes, poly, cum, turn_end)


def corner_buildings(setback: float, size: float) -> list[np.ndarray]:
    """Four square buildings, one per corner, inner corners at (+-setback, +-setback) (world coords)."""
    out = []
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            a, b = setback, setback + size
            out.append(np.array([[sx * a, sy * a], [sx * b, sy * a], [sx * b, sy * b], [sx * a, sy * b]]))
    return out


class V2XWorld(IntersectionEnv):
    """highway-env's intersection, populated by a scenario and stepped by the multi-agent env."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "observation": {"type": "MultiAgentObservation", "observation_config": {"type": "Kinematics"}},
            "action": {"type": "MultiAgentAction", "action_config": {"type": "ContinuousAction"}},
            "controlled_vehicles": 0,
            "initial_vehicle_count": 0,
            "spawn_probability": 0.0,
            "policy_frequency": 5,  # [Hz]
            "simulation_frequency": 15,  # [Hz]
            "other_vehicles_type": "d2p_rl.envs.world.BackgroundVehicle",
            # IDM sees leaders on the next/previous lane of its route, so cars do not rear-end a vehicle
            # that has just entered the intersection connector (stock leaves this off).
            "neighbour_vehicles_connected_lanes": True,
        })
        return config

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[None, dict]:
        """gymnasium's reset (called once by highway-env's constructor): an empty road, no observation."""
        self.reset_world(0 if seed is None else seed)
        return None, {}

    def _make_road(self) -> None:
        super()._make_road()
        self.road = FastRegulatedRoad(network=self.road.network, np_random=self.np_random,
                                      record_history=False,
                                      neighbour_vehicles_connected_lanes=self.road.neighbour_vehicles_connected_lanes)

    # --- population -------------------------------------------------------------------------------------
    def reset_world(self, seed: int) -> None:
        """Fresh road and an empty scene, with highway-env's randomness seeded by ``seed``."""
        self.np_random = np.random.default_rng(seed)
        self.time = 0.0
        self.steps = 0
        self._make_road()
        self.controlled_vehicles = []
        self.vrus: list[VulnerableRoadUser] = []
        self._crash_time: dict[int, float] = {}

    def add_ego(self, route: Route, speed: float) -> EgoVehicle:
        lane = self.road.network.get_lane(route.lane_indices[0])
        s0 = float(lane.local_coordinates(route.polyline[0])[0])
        ego = EgoVehicle(self.road, lane.position(s0, 0.0), heading=lane.heading_at(s0), speed=speed)
        self.road.vehicles.append(ego)
        self.controlled_vehicles.append(ego)
        return ego

    def add_background(self, approach: int, exit_road: int, longitudinal: float, speed: float,
                       min_gap: float = 15.0) -> BackgroundVehicle | None:
        """An IDM car on approach ``approach`` heading to ``exit_road``; None when too close to another."""
        vehicle = BackgroundVehicle.make_on_lane(self.road, (f"o{approach}", f"ir{approach}", 0),
                                                 longitudinal=longitudinal, speed=speed)
        for v in self.road.vehicles:
            if np.linalg.norm(v.position - vehicle.position) < min_gap:
                return None
        vehicle.plan_route_to(f"o{exit_road}")
        vehicle.randomize_behavior()
        self.road.vehicles.append(vehicle)
        return vehicle

    def add_vru(self, kind: str, path: np.ndarray, speed: float, s0: float = 0.0) -> VulnerableRoadUser:
        vru = VRU_CLASSES[kind](self.road, path, speed, s0)
        self.road.vehicles.append(vru)
        self.vrus.append(vru)
        return vru

    def add_parked(self, position: np.ndarray, heading: float) -> ParkedVehicle:
        car = ParkedVehicle(self.road, np.asarray(position, dtype=np.float64), heading=float(heading), speed=0.0)
        self.road.vehicles.append(car)
        return car

    def release(self, ego: EgoVehicle) -> None:
        """A connected vehicle whose route ended leaves the scene; a wreck stays until it is cleared."""
        if ego in self.controlled_vehicles:
            self.controlled_vehicles.remove(ego)
        if not ego.crashed:
            self.remove(ego)

    def remove(self, vehicle: Vehicle) -> None:
        if vehicle in self.road.vehicles:
            self.road.vehicles.remove(vehicle)

    # --- dynamics ------------------------------------------------------------------------------------------
    @property
    def sim_dt(self) -> float:
        return 1.0 / self.config["simulation_frequency"]

    def sim_step(self) -> None:
        """One simulation tick: every entity acts, the road integrates and resolves collisions."""
        self.road.act()
        self.road.step(self.sim_dt)
        self.time += self.sim_dt

    def housekeeping(self, crashed_ttl: float) -> None:
        """Once per policy step: drop background cars that left, finished VRUs and old wrecks."""
        self._clear_vehicles()
        for vru in [v for v in self.vrus if v.finished]:
            self.remove(vru)
            self.vrus.remove(vru)
        for v in list(self.road.vehicles):
            if v.crashed and v not in self.controlled_vehicles:
                t0 = self._crash_time.setdefault(id(v), self.time)
                if self.time - t0 >= crashed_ttl:
                    self.remove(v)
                    if v in self.vrus:
                        self.vrus.remove(v)

    def _clear_vehicles(self) -> None:
        keep = []
        for v in self.road.vehicles:
            if isinstance(v, BackgroundVehicle):
                leaving = ("il" in v.lane_index[0] and "o" in v.lane_index[1]
                           and v.lane.local_coordinates(v.position)[0] >= v.lane.length - 4 * v.LENGTH)
                if leaving or v.route is None:
                    continue
            keep.append(v)
        self.road.vehicles = keep
