"""The scenario suite: each scenario is a deterministic function of a seed (DESIGN section 3).

A scenario places the connected vehicles on their routes, schedules the challenger that makes the
scene hard (a crossing car hidden by a corner building, oncoming traffic for an unprotected left turn,
a cyclist or pedestrian stepping out from behind a building or a parked car) timed so that it meets a
connected vehicle at its conflict point, and sets the background traffic. Geometry is written for approach 0
(coming from +y, driving towards -y on x = +2 m in highway-env's world) and rotated to the chosen approach.

``SCENARIOS`` maps a name to its function ``(rng, n_vehicles) -> ScenarioSpec``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from d2p_rl.envs.world import ACCESS_LENGTH, LANE_WIDTH, MANEUVERS, OUTER_DISTANCE, exit_for

NOMINAL_SPEED = 8.0  # [m/s] the speed at which a vehicle is assumed to approach when timing challengers
SIDEWALK = LANE_WIDTH + 2.0  # [m] from a road's axis to its sidewalk centre (between road and building)


@dataclass
class EgoSpec:
    approach: int
    maneuver: str
    longitudinal: float  # [m] along the approach lane (0 = its far end, 100 = the intersection)
    speed: float  # [m/s]


@dataclass
class CarSpec:
    time: float  # [s] spawn time
    approach: int
    exit: int
    longitudinal: float  # [m]
    speed: float  # [m/s]


@dataclass
class VruSpec:
    time: float  # [s] spawn time
    kind: str  # "pedestrian" | "cyclist"
    path: np.ndarray  # (K, 2) world polyline
    speed: float  # [m/s]
    s0: float = 0.0  # [m] starting arclength along the path


@dataclass
class ParkedSpec:
    position: np.ndarray  # (2,) world centre [m]
    heading: float  # [rad]


@dataclass
class ScenarioSpec:
    name: str
    egos: list[EgoSpec]
    cars: list[CarSpec] = field(default_factory=list)
    vrus: list[VruSpec] = field(default_factory=list)
    parked: list[ParkedSpec] = field(default_factory=list)  # placed at reset, never move
    initial_traffic: int = 4  # background cars placed at reset
    spawn_rate: float = 0.3  # [1/s] background cars entering per second (before traffic_scale)


Scenario = Callable[[np.random.Generator, int], ScenarioSpec]


def rotation(approach: int) -> np.ndarray:
    """highway-env's rotation of the canonical approach-0 geometry to ``approach``."""
    a = np.radians(90 * approach)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def rotate_path(path: np.ndarray, approach: int) -> np.ndarray:
    return np.asarray(path, dtype=np.float64) @ rotation(approach).T


def distance_to_centre(longitudinal: float) -> float:
    """[m] from a point on an approach lane to the intersection centre line it crosses."""
    return ACCESS_LENGTH + OUTER_DISTANCE - longitudinal


def _time_to(longitudinal: float, extra: float, speed: float) -> float:
    return (distance_to_centre(longitudinal) + extra) / speed


def _car_meeting(approach: int, exit_road: int, t_meet: float, extra: float,
                 speed: float) -> CarSpec:
    """A car on ``approach`` that reaches the point ``extra`` m past the stop line at ``t_meet``."""
    travel = speed * t_meet
    longitudinal = ACCESS_LENGTH + OUTER_DISTANCE + extra - travel
    if longitudinal >= 5.0:
        return CarSpec(0.0, approach, exit_road, longitudinal, speed)
    return CarSpec((5.0 - longitudinal) / speed, approach, exit_road, 5.0, speed)


def _vru_meeting(kind: str, path: np.ndarray, conflict_s: float, t_meet: float, speed: float) -> VruSpec:
    """A VRU on ``path`` that reaches arclength ``conflict_s`` at ``t_meet``."""
    s0 = conflict_s - speed * t_meet
    if s0 >= 0.0:
        return VruSpec(0.0, kind, path, speed, s0)
    return VruSpec(-s0 / speed, kind, path, speed, 0.0)


def _other_egos(rng: np.random.Generator, n_vehicles: int, first: int) -> list[EgoSpec]:
    approaches = [(first + k) % 4 for k in range(1, 4)]
    rng.shuffle(approaches)
    return [EgoSpec(a, str(rng.choice(MANEUVERS)), float(rng.uniform(50, 70)), float(rng.uniform(6, 8)))
            for a in approaches[: n_vehicles - 1]]


def _ego0(rng: np.random.Generator, approach: int, maneuver: str) -> EgoSpec:
    return EgoSpec(approach, maneuver, float(rng.uniform(55, 68)), float(rng.uniform(7, 8.5)))


def occluded_crossing(rng: np.random.Generator, n_vehicles: int) -> ScenarioSpec:
    """vehicle_0 drives straight from a minor road; a car on the major road, hidden by a corner building,
    crosses its path about when it arrives (the major road has right of way)."""
    approach = int(rng.choice([0, 2]))  # vertical roads have the lower priority
    ego = _ego0(rng, approach, "straight")
    side = int(rng.choice([1, 3]))
    cross = (approach + side) % 4
    t_meet = _time_to(ego.longitudinal, 0.0, NOMINAL_SPEED) + float(rng.uniform(-1.0, 1.0))
    speed = float(rng.uniform(7.5, 9.0))
    car = _car_meeting(cross, exit_for(cross, "straight"), t_meet, 0.0, speed)
    return ScenarioSpec("occluded_crossing", [ego, *_other_egos(rng, n_vehicles, approach)], [car],
                        initial_traffic=3, spawn_rate=0.2)


def unprotected_left(rng: np.random.Generator, n_vehicles: int) -> ScenarioSpec:
    """vehicle_0 turns left across a stream of oncoming cars going straight."""
    approach = int(rng.integers(4))
    ego = _ego0(rng, approach, "left")
    oncoming = (approach + 2) % 4
    t0 = _time_to(ego.longitudinal, 0.0, NOMINAL_SPEED) + float(rng.uniform(-1.0, 0.5))
    cars = []
    for k in range(int(rng.integers(1, 3))):
        speed = float(rng.uniform(7.5, 9.0))
        cars.append(_car_meeting(oncoming, exit_for(oncoming, "straight"),
                                 t0 + k * float(rng.uniform(2.0, 3.5)), 0.0, speed))
    return ScenarioSpec("unprotected_left", [ego, *_other_egos(rng, n_vehicles, approach)], cars,
                        initial_traffic=3, spawn_rate=0.2)


def _crossing_path_before_stop_line(approach: int, from_right: bool) -> tuple[np.ndarray, float]:
    """A VRU path along the crossing road's sidewalk, hidden by the corner building, then across the
    ego's approach at the intersection mouth. Returns the world path and the arclength at the ego lane."""
    y = SIDEWALK
    sign = 1.0 if from_right else -1.0
    start, end = np.array([sign * 26.0, y]), np.array([-sign * 10.0, y])
    ego_lane_x = LANE_WIDTH / 2
    conflict = abs(start[0] - ego_lane_x)
    return rotate_path(np.stack([start, end]), approach), conflict


def vru_emerging(rng: np.random.Generator, n_vehicles: int) -> ScenarioSpec:
    """A cyclist or pedestrian steps out from behind a corner building across vehicle_0's lane."""
    approach = int(rng.integers(4))
    ego = _ego0(rng, approach, str(rng.choice(["straight", "left"])))
    kind = str(rng.choice(["pedestrian", "cyclist"]))
    speed = float(rng.uniform(1.2, 1.8) if kind == "pedestrian" else rng.uniform(3.5, 5.0))
    path, conflict_s = _crossing_path_before_stop_line(approach, bool(rng.integers(2)))
    t_meet = _time_to(ego.longitudinal, -SIDEWALK, NOMINAL_SPEED)
    t_meet += float(rng.uniform(-0.8, 0.8))
    vru = _vru_meeting(kind, path, conflict_s, t_meet, speed)
    return ScenarioSpec("vru_emerging", [ego, *_other_egos(rng, n_vehicles, approach)], [], [vru],
                        initial_traffic=3, spawn_rate=0.2)


def right_turn_vru(rng: np.random.Generator, n_vehicles: int) -> ScenarioSpec:
    """vehicle_0 turns right around a building; a VRU hidden by it crosses the exit road just after."""
    approach = int(rng.integers(4))
    ego = _ego0(rng, approach, "right")
    kind = str(rng.choice(["pedestrian", "cyclist"]))
    speed = float(rng.uniform(1.2, 1.8) if kind == "pedestrian" else rng.uniform(3.0, 4.5))
    x_cross = OUTER_DISTANCE + 3.0
    # Along the exit road's near sidewalk towards the intersection, then across the exit road.
    path = np.array([[x_cross + 14.0, SIDEWALK], [x_cross, SIDEWALK], [x_cross, -SIDEWALK - 2.0]])
    conflict_s = 14.0 + (SIDEWALK - LANE_WIDTH / 2)
    turn_len = np.pi / 2 * (OUTER_DISTANCE - LANE_WIDTH / 2)
    t_meet = _time_to(ego.longitudinal, turn_len + 3.0 - OUTER_DISTANCE, 0.8 * NOMINAL_SPEED)
    t_meet += float(rng.uniform(-0.8, 0.8))
    vru = _vru_meeting(kind, rotate_path(path, approach), conflict_s, t_meet, speed)
    return ScenarioSpec("right_turn_vru", [ego, *_other_egos(rng, n_vehicles, approach)], [], [vru],
                        initial_traffic=3, spawn_rate=0.2)


def dense_traffic(rng: np.random.Generator, n_vehicles: int) -> ScenarioSpec:
    """Heavy background traffic on every approach; vehicle_0 takes a random maneuver."""
    approach = int(rng.integers(4))
    ego = _ego0(rng, approach, str(rng.choice(MANEUVERS)))
    return ScenarioSpec("dense_traffic", [ego, *_other_egos(rng, n_vehicles, approach)], [],
                        initial_traffic=9, spawn_rate=0.8)


PARKED_LENGTH = 5.0  # [m] highway-env's car
PARKED_OFFSET = LANE_WIDTH + 1.3  # [m] parked car centre from the road axis: on the kerb, off the lane (so IDM
# traffic does not queue behind it: highway-env's lane search reaches 1 m past the lane edge)
GHOST_START = 6.8  # [m] from the road axis: where the pedestrian waits, between the parked car (outer side
# 6.3 m) and the building (7.5 m), its centre in a 1 m RSU pixel outside the building


def ghost_crossing(y_car: float) -> float:
    """[m] the pedestrian's crossing line for a parked car centred ``y_car`` m before the centre: 0.6 m in
    front of its front bumper (approach-0 geometry)."""
    return y_car - PARKED_LENGTH / 2 - 0.6


def ghost_pedestrian(rng: np.random.Generator, n_vehicles: int) -> ScenarioSpec:
    """A car is parked at the kerb on every connected vehicle's approach, 14-24 m before the intersection;
    with probability 0.6 per vehicle a pedestrian steps out from just in front of it and crosses the lane
    about when the vehicle arrives (the "ghost probe" of V2X safety studies).

    The parked car hides the pedestrian from a vehicle behind it until the pedestrian reaches the lane,
    inside a driver's stopping distance at cruise speed; the RSU, mounted high, sees over the car the
    whole time. Whether anybody steps out cannot be told from the vehicle's own view, so a planner without
    the roadside stream can only slow down at every parked car or risk the collision.
    """
    approach = int(rng.integers(4))
    ego = _ego0(rng, approach, str(rng.choice(MANEUVERS)))
    egos = [ego, *_other_egos(rng, n_vehicles, approach)]
    parked, vrus = [], []
    for e in egos:
        y_car = float(rng.uniform(14.0, 24.0)) + PARKED_LENGTH / 2  # front bumper 14-24 m from the centre
        y_cross = ghost_crossing(y_car)
        centre = rotate_path(np.array([[PARKED_OFFSET, y_car]]), e.approach)[0]
        parked.append(ParkedSpec(centre, float(np.radians(90 * e.approach) - np.pi / 2)))
        steps_out = bool(rng.random() < 0.6)  # speed and timing are drawn either way: one fixed draw count per
        # vehicle, so whether one pedestrian steps out does not reshuffle the others
        speed = float(rng.uniform(1.6, 2.6))  # [m/s] a brisk walk to a jog
        offset = float(rng.uniform(-0.3, 0.9))  # [s] > 0: the vehicle would reach the crossing first
        if not steps_out:
            continue
        path = rotate_path(np.array([[GHOST_START, y_cross], [-GHOST_START, y_cross]]), e.approach)
        conflict_s = GHOST_START - LANE_WIDTH / 2
        t_meet = _time_to(e.longitudinal, -y_cross, NOMINAL_SPEED) + offset
        vrus.append(_vru_meeting("pedestrian", path, conflict_s, t_meet, speed))
    return ScenarioSpec("ghost_pedestrian", egos, [], vrus, parked, initial_traffic=3, spawn_rate=0.2)


SCENARIOS: dict[str, Scenario] = {
    "occluded_crossing": occluded_crossing,
    "unprotected_left": unprotected_left,
    "vru_emerging": vru_emerging,
    "right_turn_vru": right_turn_vru,
    "dense_traffic": dense_traffic,
    "ghost_pedestrian": ghost_pedestrian,  # appended last: datasets store scenarios by index
}
