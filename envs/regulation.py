"""A vectorised, bit-identical replacement for highway-env's ``RegulatedRoad.enforce_road_rules``.

Why: in the intersection env the stock regulation dominates the step. Every regulation tick it calls
``is_conflict_possible`` for every pair of vehicles, and each call predicts *both* vehicles again; for a
plain kinematic ``Vehicle`` (our continuous-action egos) the prediction deep-copies the vehicle, which
deep-copies the whole road (``Vehicle`` has no ``__deepcopy__``), and then steps the copy, looking up the
closest lane at every one of the 11 sub-steps.

What: :class:`FastRegulatedRoad` makes exactly the same decisions with the same side effects, in the same
order, but

* predicts every vehicle once per tick instead of once per pair, without copying anything: along its
  route in closed form for ``ControlledVehicle`` (IDM, MDP, ...) on straight and circular lanes, and with
  the bicycle model integrated in numpy for plain ``Vehicle`` (and subclasses that keep its dynamics);
  any other vehicle falls back to its own ``predict_trajectory_constant_speed``, once;
* discards pairs that can never pass the stock "spherical pre-check" with a vectorised distance test
  over all pairs and all prediction times, and runs the stock checks (``np.linalg.norm`` then
  ``utils.rotated_rectangles_intersect``) only on the (pair, time) entries that survive it.

Bit-identity: the closed forms evaluate, element by element, the same IEEE operations in the same order
as the stock scalar code (additions, products and divisions are exactly rounded, so vectorising them
changes nothing), and transcendental functions (``np.cos``, ``np.sin``, ``np.tan``, ``np.arctan``) are
evaluated per element on scalars, exactly as the stock code calls them, so no SIMD code path can differ.
The distance filter only drops (pair, time) entries whose distance exceeds the threshold by a margin far
larger than any rounding difference, and the checks that decide are the stock ones on bit-identical
predictions.

Two more ``Road`` methods get the same treatment, because after the regulation they were the next
costs of the step loop that a road can remove without touching vehicles or lanes: the collision loop of
``Road.step`` skips the pairs that the stock spherical pre-check would reject, and ``neighbour_vehicles``
skips the objects that lie outside a bounding circle of every searched lane. Both call the stock code,
in the stock order, for everything else.

The road network gets it too: every vehicle looks up its closest lane at every simulation tick
(``on_state_update``), which stock does by evaluating ``distance_with_heading`` on every lane in Python.
:class:`FastRoadNetwork` estimates those distances from closed-form lane parameters, evaluates with the
stock code only the lanes that rounding could make the minimum, and returns the stock index.

Usage: construct ``FastRegulatedRoad`` wherever an env constructs ``RegulatedRoad`` (same arguments), or
convert an existing road in place with :func:`make_fast`; either converts a plain ``RoadNetwork`` it is
given in place (:func:`make_fast_network`).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

__all__ = ["FastRegulatedRoad", "FastRoadNetwork", "make_fast", "make_fast_network"]

# Prediction strategies.
_ROUTE, _BICYCLE, _FALLBACK = 0, 1, 2

# Methods that Vehicle.predict_trajectory_constant_speed runs on its deep copy; a vehicle whose class (or
# instance) replaces any of them is predicted with its own method instead of the numpy bicycle model.
_BICYCLE_METHODS = ("predict_trajectory_constant_speed", "act", "step", "clip_actions", "on_state_update")
# Scalar types whose arithmetic with Python floats and float64 arrays rounds exactly like float64.
_EXACT_SCALARS = (int, float, np.float64, np.integer)

# Relative and absolute slack of the vectorised distance pre-filter over the stock threshold: orders of
# magnitude above the few-ulp difference between sqrt(dx*dx + dy*dy) and np.linalg.norm, so no (pair, time)
# entry that the stock spherical pre-check would let through is ever dropped.
_FILTER_RTOL = 1e-9
_FILTER_ATOL = 1e-9
# Methods RoadObject.handle_collisions runs on the first object of a pair.
_COLLISION_METHODS = ("handle_collisions", "_is_colliding")
# The lateral margin Road.neighbour_vehicles passes to AbstractLane.on_lane [m].
_NEIGHBOUR_MARGIN = 1


def _is_exact_scalar(x: object) -> bool:
    """Whether ``x`` is a real scalar whose float64 conversion changes no arithmetic result."""
    return isinstance(x, _EXACT_SCALARS) and not isinstance(x, bool)


def _uses_default_deepcopy(cls: type) -> bool:
    """Whether ``copy.deepcopy`` copies instances of ``cls`` attribute by attribute (no custom hooks)."""
    return (
        getattr(cls, "__deepcopy__", None) is None
        and cls.__reduce_ex__ is object.__reduce_ex__
        and cls.__reduce__ is object.__reduce__
        and getattr(cls, "__getstate__", object.__getstate__) is object.__getstate__
        and getattr(cls, "__setstate__", None) is None
    )


def _prediction_kind(vehicle: Vehicle) -> int:
    """Which strategy reproduces ``vehicle.predict_trajectory_constant_speed`` exactly."""
    cls = type(vehicle)
    own = getattr(vehicle, "__dict__", {})
    predictor = getattr(cls, "predict_trajectory_constant_speed", None)
    if predictor is ControlledVehicle.predict_trajectory_constant_speed:
        network = getattr(getattr(vehicle, "road", None), "network", None)
        if (
            "predict_trajectory_constant_speed" not in own
            and network is not None
            and type(network).position_heading_along_route is RoadNetwork.position_heading_along_route
            and type(network).get_lane is RoadNetwork.get_lane
            and _is_exact_scalar(vehicle.speed)
        ):
            return _ROUTE
        return _FALLBACK
    if predictor is Vehicle.predict_trajectory_constant_speed:
        position = getattr(vehicle, "position", None)
        impact = getattr(vehicle, "impact", None)
        action = getattr(vehicle, "action", None)
        if (
            all(getattr(cls, name) is getattr(Vehicle, name) for name in _BICYCLE_METHODS)
            and not any(name in own for name in _BICYCLE_METHODS)
            and _uses_default_deepcopy(cls)
            and getattr(vehicle, "prediction_type", None) in ("zero_steering", "constant_steering")
            and isinstance(action, dict)
            and "steering" in action
            and isinstance(position, np.ndarray)
            and position.dtype == np.float64
            and position.shape == (2,)
            and (impact is None or (isinstance(impact, np.ndarray) and impact.shape == (2,)))
            and all(
                _is_exact_scalar(getattr(vehicle, name))
                for name in ("heading", "speed", "LENGTH", "MAX_SPEED", "MIN_SPEED")
            )
        ):
            return _BICYCLE
    return _FALLBACK


def _replaces_collision_methods(obj: RoadObject) -> bool:
    """Whether ``obj.handle_collisions`` may differ from ``RoadObject``'s (which the filter relies on)."""
    cls = type(obj)
    return (
        cls.handle_collisions is not RoadObject.handle_collisions
        or cls._is_colliding is not RoadObject._is_colliding
        or not getattr(obj, "__dict__", {}).keys().isdisjoint(_COLLISION_METHODS)
    )


def _on_lane_bounding_circle(lane: AbstractLane) -> tuple[float, float, float] | None:
    """A circle ``(x, y, radius)`` containing every point where ``lane.on_lane(..., margin=1)`` can hold.

    Straight lane: the on-lane region is the rectangle ``-VEHICLE_LENGTH <= s < length + VEHICLE_LENGTH``,
    ``|lat| <= width / 2 + margin``. Circular lane: ``|radius - r| <= width / 2 + margin`` bounds the distance
    to the centre. Other lane types, or anything not finite: ``None`` (no filtering).
    """
    try:
        if type(lane) is StraightLane:
            half = float(lane.length) / 2
            x = float(lane.start[0]) + float(lane.direction[0]) * half
            y = float(lane.start[1]) + float(lane.direction[1]) * half
            radius = math.hypot(half + float(lane.VEHICLE_LENGTH), float(lane.width) / 2 + _NEIGHBOUR_MARGIN)
        elif type(lane) is CircularLane:
            x, y = float(lane.center[0]), float(lane.center[1])
            radius = abs(float(lane.radius)) + float(lane.width) / 2 + _NEIGHBOUR_MARGIN
        else:
            return None
    except (TypeError, ValueError, IndexError):
        return None
    if not all(math.isfinite(value) for value in (x, y, radius)):
        return None
    return x, y, radius * (1 + _FILTER_RTOL) + _FILTER_ATOL


def _near_lanes(objects: Sequence[RoadObject], lanes: Sequence[AbstractLane]) -> list[bool] | None:
    """For each object, whether it may be on one of ``lanes`` (``None``: cannot tell, keep them all).

    Plain Python floats: for the one to three lanes and a few dozen objects of a query, numpy's per-call
    overhead would cost more than the lane-coordinate computations this filter saves.
    """
    circles = [_on_lane_bounding_circle(lane) for lane in lanes]
    if any(circle is None for circle in circles):
        return None
    near = []
    try:
        for o in objects:
            px, py = o.position.tolist()
            inside = False
            for x, y, r in circles:
                if not math.hypot(px - x, py - y) > r:
                    inside = True
                    break
            near.append(inside)
    except (AttributeError, TypeError, ValueError):
        return None
    return near


def _route_head(network: RoadNetwork, lane_index: LaneIndex, current_lane_index: LaneIndex) -> LaneIndex:
    """``RoadNetwork.position_heading_along_route``'s resolution of a route element with no lane id."""
    if lane_index[2] is None:
        id_ = (
            current_lane_index[2]
            if current_lane_index[2] < len(network.graph[current_lane_index[0]][current_lane_index[1]])
            else 0
        )
        lane_index = (lane_index[0], lane_index[1], id_)
    return lane_index


def _lane_poses(lane: AbstractLane, longitudinal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``lane.position(s, 0)`` and ``lane.heading_at(s)`` for every ``s``, bit-identical to the scalar calls."""
    m = longitudinal.shape[0]
    if type(lane) is StraightLane:
        positions = lane.start + longitudinal[:, None] * lane.direction + 0 * lane.direction_lateral
        headings = np.full(m, lane.heading, dtype=np.float64)
        return positions, headings
    if type(lane) is CircularLane:
        phi = lane.direction * longitudinal / lane.radius + lane.start_phase
        cos_sin = np.array([[np.cos(p), np.sin(p)] for p in phi], dtype=np.float64).reshape(m, 2)
        positions = lane.center + (lane.radius - 0 * lane.direction) * cos_sin
        headings = phi + np.pi / 2 * lane.direction
        return positions, headings
    positions = np.array([lane.position(s, 0) for s in longitudinal], dtype=np.float64).reshape(m, 2)
    headings = np.array([lane.heading_at(s) for s in longitudinal], dtype=np.float64)
    return positions, headings


def _predict_along_route(vehicle: ControlledVehicle, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``ControlledVehicle.predict_trajectory_constant_speed``: constant speed along the planned route.

    The stock code calls ``position_heading_along_route`` once per time; this walks all times through the
    route at once, subtracting the same lane lengths in the same order, and resolves a route lane only
    when some time reaches it (as the stock loop does).
    """
    network = vehicle.road.network
    coordinates = vehicle.lane.local_coordinates(vehicle.position)
    route = vehicle.route or [vehicle.lane_index]
    current = vehicle.lane_index
    longitudinal = coordinates[0] + vehicle.speed * times
    segment = np.zeros(times.shape[0], dtype=np.intp)
    lanes = [network.get_lane(_route_head(network, route[0], current))]
    k = 0
    while k < len(route) - 1:
        moving = (segment == k) & (longitudinal > lanes[k].length)
        if not moving.any():
            break
        longitudinal[moving] -= lanes[k].length
        segment[moving] = k + 1
        lanes.append(network.get_lane(_route_head(network, route[k + 1], current)))
        k += 1
    positions = np.empty((times.shape[0], 2), dtype=np.float64)
    headings = np.empty(times.shape[0], dtype=np.float64)
    for j, lane in enumerate(lanes):
        on_lane = segment == j
        if on_lane.any():
            positions[on_lane], headings[on_lane] = _lane_poses(lane, longitudinal[on_lane])
    return positions, headings


def _predict_bicycles(vehicles: Sequence[Vehicle], times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Vehicle.predict_trajectory_constant_speed`` for several plain kinematic vehicles at once.

    Replays, on arrays with one entry per vehicle, what the stock code does on a deep copy of each vehicle:
    ``act`` with zero acceleration and constant (or zero) steering, then ``step`` for each time increment,
    including ``clip_actions`` (crash override and speed limits) and a pending collision ``impact``.
    ``on_state_update`` only refreshes the copy's lane, which none of this reads.
    """
    n, m = len(vehicles), times.shape[0]
    dts = np.diff(np.concatenate(([0.0], times)))
    x = np.array([v.position[0] for v in vehicles], dtype=np.float64)
    y = np.array([v.position[1] for v in vehicles], dtype=np.float64)
    heading = np.array([v.heading for v in vehicles], dtype=np.float64)
    speed = np.array([v.speed for v in vehicles], dtype=np.float64)
    half_length = np.array([v.LENGTH for v in vehicles], dtype=np.float64) / 2
    max_speed = np.array([v.MAX_SPEED for v in vehicles], dtype=np.float64)
    min_speed = np.array([v.MIN_SPEED for v in vehicles], dtype=np.float64)
    crashed = np.array([bool(v.crashed) for v in vehicles], dtype=bool)
    acceleration = np.zeros(n, dtype=np.float64)
    has_impact = np.array([v.impact is not None for v in vehicles], dtype=bool)
    impact = np.array([v.impact if v.impact is not None else (0.0, 0.0) for v in vehicles], dtype=np.float64)
    impact = impact.reshape(n, 2)

    # clip_actions converts the steering with float(), unless the vehicle has crashed (then it is 0).
    steering = [
        0.0 if v.prediction_type == "zero_steering" or v.crashed else float(v.action["steering"]) for v in vehicles
    ]
    beta_free = np.array([np.arctan(1 / 2 * np.tan(s)) for s in steering], dtype=np.float64)
    beta_crashed = np.arctan(1 / 2 * np.tan(0.0))
    sin_beta_free = np.array([np.sin(b) for b in beta_free], dtype=np.float64)
    sin_beta_crashed = np.sin(beta_crashed)

    positions = np.empty((n, m, 2), dtype=np.float64)
    headings = np.empty((n, m), dtype=np.float64)
    for k, dt in enumerate(dts):
        # clip_actions
        acceleration = np.where(crashed, -1.0 * speed, acceleration)
        over, under = speed > max_speed, speed < min_speed
        capped = 1.0 * (max_speed - speed)
        acceleration = np.where(over & (capped < acceleration), capped, acceleration)
        floored = 1.0 * (min_speed - speed)
        acceleration = np.where(~over & under & (floored > acceleration), floored, acceleration)
        beta = np.where(crashed, beta_crashed, beta_free)
        sin_beta = np.where(crashed, sin_beta_crashed, sin_beta_free)
        # step
        angle = heading + beta
        cos_a = np.array([np.cos(a) for a in angle], dtype=np.float64)
        sin_a = np.array([np.sin(a) for a in angle], dtype=np.float64)
        x = x + speed * cos_a * dt
        y = y + speed * sin_a * dt
        if has_impact.any():
            x = np.where(has_impact, x + impact[:, 0], x)
            y = np.where(has_impact, y + impact[:, 1], y)
            crashed = crashed | has_impact
            has_impact = np.zeros(n, dtype=bool)
        heading = heading + speed * sin_beta / half_length * dt
        speed = speed + acceleration * dt
        positions[:, k, 0], positions[:, k, 1] = x, y
        headings[:, k] = heading
    return positions, headings


# --- closest lane ------------------------------------------------------------------------------------------

# Lane kinds of the closest-lane table: closed form (straight, circular) or always the lane's own code.
_STRAIGHT, _CIRCULAR, _STOCK_LANE = 0, 1, 2
# Lane methods that AbstractLane.distance_with_heading runs; a lane instance that replaces one of them is
# always evaluated by its own code.
_DISTANCE_METHODS = ("distance_with_heading", "distance", "local_coordinates", "heading_at", "local_angle")
# Queries with a coordinate or heading beyond this are answered by the stock code (no overflow analysis).
_MAX_QUERY_MAGNITUDE = 1e12
_TAU = 2 * math.pi
_HALF_PI = math.pi / 2


def _real(x: object) -> float | None:
    """``x`` as a finite float if it is a real scalar (not bool), else ``None``."""
    if isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_)):
        value = float(x)
        if math.isfinite(value):
            return value
    return None


def _real_pair(x: object) -> tuple[float, float] | None:
    """``x`` as two finite floats if it is a real numpy vector of shape (2,), else ``None``."""
    if not isinstance(x, np.ndarray) or x.shape != (2,) or x.dtype.kind not in "fiu":
        return None
    a, b = _real(x[0]), _real(x[1])
    return None if a is None or b is None else (a, b)


def _lane_record(lane: AbstractLane, rtol: float, atol: float) -> tuple[tuple, float]:
    """The closed-form parameters of ``lane`` for :meth:`FastRoadNetwork._estimated_distances`.

    :return: the record (kind first) and the magnitude of the lane's parameters, which scales the rounding
        tolerance; ``(_STOCK_LANE,), 0`` for a lane that is not exactly a ``StraightLane``/``CircularLane``,
        replaces a distance method on the instance, or has parameters that are not finite reals.
    """
    stock = (_STOCK_LANE,), 0.0
    if not getattr(lane, "__dict__", {}).keys().isdisjoint(_DISTANCE_METHODS):
        return stock
    if type(lane) is StraightLane:
        start, direction = _real_pair(lane.start), _real_pair(lane.direction)
        lateral = _real_pair(lane.direction_lateral)
        length, heading = _real(lane.length), _real(lane.heading)
        if start is None or direction is None or lateral is None or length is None or heading is None:
            return stock
        record = (_STRAIGHT, *start, *direction, *lateral, length, heading)
        return record, abs(start[0]) + abs(start[1]) + length + abs(heading) + 8
    if type(lane) is CircularLane:
        center = _real_pair(lane.center)
        radius, phase = _real(lane.radius), _real(lane.start_phase)
        direction, length = _real(lane.direction), _real(lane.length)
        if center is None or radius is None or phase is None or direction is None or length is None or radius == 0:
            return stock
        # Near the branch cut of the wrapped polar angle (the ray from the centre opposite the start phase)
        # the stock longitudinal coordinate jumps by a full turn: such queries use the lane's own code.
        cut = math.pi - (rtol * (abs(phase) + 8) + atol)
        record = (_CIRCULAR, *center, radius, phase, direction, length, direction * _HALF_PI, cut)
        scale = abs(center[0]) + abs(center[1]) + length + abs(phase) + 8 + abs(radius) * (abs(phase) + 8)
        return record, scale * max(1.0, abs(direction))
    return stock


class _LaneTable:
    """Every lane of a network in stock iteration order, with its index and closed-form record."""

    __slots__ = ("graph", "to_dicts", "edge_lists", "n_lanes", "indexes", "lanes", "records", "scale")

    def __init__(self, graph: dict, rtol: float, atol: float) -> None:
        self.graph = graph
        self.to_dicts = list(graph.values())
        self.edge_lists = [lanes for to_dict in self.to_dicts for lanes in to_dict.values()]
        self.indexes: list[LaneIndex] = []
        self.lanes: list[AbstractLane] = []
        for _from, to_dict in graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.indexes.append((_from, _to, _id))
                    self.lanes.append(lane)
        self.n_lanes = len(self.lanes)
        records = [_lane_record(lane, rtol, atol) for lane in self.lanes]
        self.records = [record for record, _ in records]
        self.scale = max((scale for _, scale in records), default=0.0)

    def matches(self, graph: dict) -> bool:
        """Whether ``graph`` is still the graph, node dicts, edge count and lane counts this was built from."""
        return (
            graph is self.graph
            and len(graph) == len(self.to_dicts)
            and all(map(operator.is_, graph.values(), self.to_dicts))
            and sum(map(len, self.to_dicts)) == len(self.edge_lists)
            and sum(map(len, self.edge_lists)) == self.n_lanes
        )


class FastRoadNetwork(RoadNetwork):
    """``RoadNetwork`` whose ``get_closest_lane_index`` is closed-form, with bit-identical results.

    Stock evaluates ``lane.distance_with_heading(position, heading)`` (or ``distance`` when ``heading`` is
    ``None``) for every lane in graph order and returns the first ``np.argmin``. This estimates every
    straight and circular lane's distance with plain float arithmetic from parameters tabulated once, then

    * keeps as candidates the lanes whose estimate is within twice a rounding tolerance of the smallest
      (the tolerance, ``LANE_DISTANCE_RTOL`` times the magnitude of the query and lane parameters plus
      ``LANE_DISTANCE_ATOL``, is millions of times the possible difference between an estimate and the
      stock value, so no lane outside the candidates can be the stock minimum, not even a tied one);
    * returns the only candidate, or else evaluates the candidates with the lanes' own
      ``distance_with_heading`` and returns the first minimum in graph order, as ``np.argmin`` does.

    Lanes of other classes (``SineLane``, ``PolyLane``, ...), lanes that replace a distance method, and
    circular lanes queried next to the branch cut of their polar angle (where the stock longitudinal
    coordinate jumps by a turn) are always evaluated by their own code and take part as exact values.
    Queries the estimates do not cover (position not a real numpy 2-vector, heading not a real scalar,
    anything not finite or beyond 1e12, a non-finite exact value) run the stock method.

    Plain Python floats rather than numpy: for the 20 lanes of the intersection, numpy's per-call overhead
    costs more than the arithmetic (roughly 10 us per query against 25 us vectorised and 90 us stock).

    The lane table is built on first use and rebuilt when ``add_lane`` is called, the graph is replaced, or
    a node, a node's edge dict, the number of edges or the number of lanes on an edge changes. A lane or an
    edge's lane list replaced by another with the same counts, or lane geometry mutated after the first
    query, needs :meth:`clear_lane_table`. Copies and pickles drop the table (rebuilt on first use).
    """

    LANE_DISTANCE_RTOL: float = 1e-9
    """Relative rounding tolerance of the distance estimates (see the class docstring)."""
    LANE_DISTANCE_ATOL: float = 1e-9
    """Absolute rounding tolerance of the distance estimates [m]."""

    _lane_table: _LaneTable | None = None

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        """``RoadNetwork.add_lane``; also drops the lane table."""
        self._lane_table = None
        super().add_lane(_from, _to, lane)

    def clear_lane_table(self) -> None:
        """Drop the lane table, to be rebuilt from the current graph and lane geometry at the next query."""
        self._lane_table = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_lane_table", None)
        return state

    def _table(self) -> _LaneTable:
        table = self._lane_table
        if table is None or not table.matches(self.graph):
            table = self._lane_table = _LaneTable(self.graph, self.LANE_DISTANCE_RTOL, self.LANE_DISTANCE_ATOL)
        return table

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        """The index of the lane closest to ``position`` (and ``heading``), exactly as stock computes it."""
        table = self._table()
        if type(position) is np.ndarray and position.shape == (2,) and position.dtype.kind in "fiu":
            px, py = position.tolist()
            px, py = float(px), float(py)
        else:
            px = py = math.nan
        if heading is None:
            h = None
        elif isinstance(heading, (int, float, np.integer, np.floating)) and not isinstance(heading, (bool, np.bool_)):
            h = float(heading)
        else:
            h = math.nan
        # Comparisons with NaN are false: unsupported or non-finite queries go to the stock code.
        if not (abs(px) <= _MAX_QUERY_MAGNITUDE and abs(py) <= _MAX_QUERY_MAGNITUDE) or not table.n_lanes:
            return RoadNetwork.get_closest_lane_index(self, position, heading)
        if h is not None and not abs(h) <= _MAX_QUERY_MAGNITUDE:
            return RoadNetwork.get_closest_lane_index(self, position, heading)

        estimates = self._estimated_distances(table, px, py, h)
        tolerance = (
            self.LANE_DISTANCE_RTOL * (abs(px) + abs(py) + (0.0 if h is None else abs(h)) + table.scale)
            + self.LANE_DISTANCE_ATOL
        )
        exact: dict[int, float] = {}
        if None in estimates:
            # Lanes without an estimate are evaluated now; their values are exact.
            bound = math.inf  # an upper bound of the stock minimum
            for k, estimate in enumerate(estimates):
                if estimate is None:
                    value = table.lanes[k].distance_with_heading(position, heading)
                    if _real(value) is None:
                        return RoadNetwork.get_closest_lane_index(self, position, heading)
                    exact[k] = value
                    bound = min(bound, value)
                else:
                    bound = min(bound, estimate + tolerance)
            candidates = [
                k
                for k, estimate in enumerate(estimates)
                if (exact[k] <= bound if estimate is None else estimate - tolerance <= bound)
            ]
        else:
            # A lane whose estimate exceeds the smallest by more than twice the tolerance is farther, in the
            # stock values, than the lane with the smallest estimate.
            threshold = min(estimates) + 2 * tolerance
            candidates = [k for k, estimate in enumerate(estimates) if estimate <= threshold]
        if len(candidates) == 1:
            return table.indexes[candidates[0]]

        # Near tie: the stock values of the candidates decide, first minimum in graph order (np.argmin).
        best_k, best = -1, math.inf
        for k in candidates:
            value = exact[k] if k in exact else table.lanes[k].distance_with_heading(position, heading)
            if _real(value) is None:
                return RoadNetwork.get_closest_lane_index(self, position, heading)
            if best_k < 0 or value < best:
                best_k, best = k, value
        return table.indexes[best_k]

    @staticmethod
    def _estimated_distances(table: _LaneTable, px: float, py: float, h: float | None) -> list[float | None]:
        """Every lane's ``distance_with_heading((px, py), h)`` up to rounding, ``None`` where not estimated.

        The same formulas as ``StraightLane``/``CircularLane.local_coordinates``, ``heading_at`` and
        ``AbstractLane.distance_with_heading`` (heading weight 1), in plain floats.
        """
        pi, tau = math.pi, _TAU
        atan2, hypot = math.atan2, math.hypot
        estimates: list[float | None] = []
        append = estimates.append
        for record in table.records:
            kind = record[0]
            if kind == _STRAIGHT:
                _, sx, sy, cx, cy, lx, ly, length, lane_heading = record
                dx, dy = px - sx, py - sy
                s = dx * cx + dy * cy
                d = abs(dx * lx + dy * ly)
            elif kind == _CIRCULAR:
                _, ox, oy, radius, phase, direction, length, quarter, cut = record
                dx, dy = px - ox, py - oy
                wrapped = (atan2(dy, dx) - phase + pi) % tau - pi
                if abs(wrapped) > cut:
                    append(None)
                    continue
                s = direction * wrapped * radius
                d = abs(direction * (radius - hypot(dx, dy)))
                if h is not None:
                    lane_heading = direction * s / radius + phase + quarter
            else:
                append(None)
                continue
            if s > length:
                d += s - length
            elif s < 0.0:
                d -= s
            if h is not None:
                d += abs((h - lane_heading + pi) % tau - pi)
            append(d)
        return estimates


def make_fast_network(network: RoadNetwork) -> FastRoadNetwork:
    """Turn ``network`` into a :class:`FastRoadNetwork` in place and return it.

    In place, because lanes, vehicles and roads may hold the network: only its class changes (the lane
    table is created on the first query). Only an exact ``RoadNetwork`` is converted: a subclass may
    override methods this class would silently replace.

    :param network: a ``RoadNetwork`` (or an already fast network, returned unchanged)
    :return: the same object, now a ``FastRoadNetwork``
    """
    if isinstance(network, FastRoadNetwork):
        return network
    if type(network) is not RoadNetwork:
        raise TypeError(
            f"make_fast_network converts an exact RoadNetwork, got {type(network).__name__}; "
            "construct FastRoadNetwork (or a subclass of it) instead"
        )
    network.__class__ = FastRoadNetwork
    return network


class FastRegulatedRoad(RegulatedRoad):
    """``RegulatedRoad`` whose ``enforce_road_rules`` is vectorised, with bit-identical outcomes.

    Same constructor as ``RegulatedRoad``; it adds no instance state, so an existing ``RegulatedRoad``
    can also be converted in place (see :func:`make_fast`). A plain ``RoadNetwork`` passed to it (or held
    by a road converted with :func:`make_fast`) is converted in place into a :class:`FastRoadNetwork`, so
    that every vehicle's closest-lane lookup is fast too; other network classes are left as they are.
    Subclasses may change ``CONFLICT_HORIZON`` and
    ``CONFLICT_STEP`` (the defaults of the stock ``is_conflict_possible``). A subclass that overrides
    ``is_conflict_possible`` itself gets the stock pairwise algorithm, so its override is honoured.

    The one assumption beyond the stock code: a vehicle's prediction does not depend on what the
    regulation writes during the same tick (``color``, ``target_speed``, ``is_yielding``,
    ``yield_timer``), since stock re-predicts for every pair, after earlier pairs' assignments. The
    built-in predictions (route following, bicycle model) read none of these; a fallback vehicle's own
    ``predict_trajectory_constant_speed`` must not either.
    """

    CONFLICT_HORIZON: float = 3
    """Prediction horizon of the conflict check [s] (stock ``is_conflict_possible`` default)."""
    CONFLICT_STEP: float = 0.25
    """Prediction time step of the conflict check [s] (stock ``is_conflict_possible`` default)."""

    def __init__(
        self,
        network: RoadNetwork | None = None,
        vehicles: list[Vehicle] | None = None,
        obstacles: list[RoadObject] | None = None,
        np_random: np.random.RandomState | None = None,
        record_history: bool = False,
        neighbour_vehicles_connected_lanes: bool = False,
    ) -> None:
        if type(network) is RoadNetwork:
            make_fast_network(network)
        super().__init__(network, vehicles, obstacles, np_random, record_history, neighbour_vehicles_connected_lanes)

    @classmethod
    def from_road(cls, road: RegulatedRoad) -> FastRegulatedRoad:
        """A new road of this class with the same network, vehicles, objects, rng, flags and step count.

        The vehicles are shared, not copied, and still reference ``road`` as their road; prefer
        :func:`make_fast` (in place) for a road that already has vehicles, or construct this class directly
        before populating it.
        """
        fast = cls(
            network=road.network,
            vehicles=road.vehicles,
            obstacles=road.objects,
            np_random=road.np_random,
            record_history=road.record_history,
            neighbour_vehicles_connected_lanes=road.neighbour_vehicles_connected_lanes,
        )
        fast.steps = road.steps
        return fast

    def neighbour_vehicles(
        self, vehicle: Vehicle, lane_index: LaneIndex | None = None
    ) -> tuple[Vehicle | None, Vehicle | None]:
        """``Road.neighbour_vehicles`` (preceding and following vehicle on a lane), with a distance filter.

        Same code as the stock method, except that vehicles and objects lying outside a bounding circle
        of every searched lane's on-lane region are skipped: stock would compute their lane coordinates
        only to find them off every lane, and ignore them.
        """
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None

        lanes_offsets: list[tuple[AbstractLane, float]] = [(lane, 0)]

        if self.neighbour_vehicles_connected_lanes:
            # Offsets convert each connected lane's longitudinal coordinate
            # into the ego lane coordinate frame.
            _from, _to, _id = lane_index

            for next_lanes in self.network.graph.get(_to, {}).values():
                if _id < len(next_lanes):
                    lanes_offsets.append((next_lanes[_id], lane.length))
                elif next_lanes:
                    lanes_offsets.append((next_lanes[0], lane.length))

            for to_dict in self.network.graph.values():
                if _from in to_dict:
                    prev_lanes = to_dict[_from]
                    if _id < len(prev_lanes):
                        prev_lane = prev_lanes[_id]
                    elif prev_lanes:
                        prev_lane = prev_lanes[0]
                    else:
                        continue
                    lanes_offsets.append((prev_lane, -prev_lane.length))

        candidates = self.vehicles + self.objects
        near = _near_lanes(candidates, [search_lane for search_lane, _ in lanes_offsets])
        for k, v in enumerate(candidates):
            if (near is not None and not near[k]) or v is vehicle or isinstance(v, Landmark):
                continue
            for search_lane, offset in lanes_offsets:
                s_v, lat_v = search_lane.local_coordinates(v.position)
                if not search_lane.on_lane(v.position, s_v, lat_v, margin=_NEIGHBOUR_MARGIN):
                    continue
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front = s_v
                    v_front = v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear = s_v
                    v_rear = v
                break  # matched on this lane, no need to check others

        return v_front, v_rear

    def step(self, dt: float) -> None:
        """``RegulatedRoad.step``: a regulation tick at the regulation frequency, then ``Road.step``.

        ``Road.step`` is inlined so that its collision loop can skip the pairs that the stock spherical
        pre-check of ``RoadObject._is_colliding`` would reject (see :meth:`_handle_collisions`).
        """
        self.steps += 1
        if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
            self.enforce_road_rules()
        for vehicle in self.vehicles:
            vehicle.step(dt)
        self._handle_collisions(dt)

    def _handle_collisions(self, dt: float) -> None:
        """``Road.step``'s collision loop, calling ``handle_collisions`` only where it can have an effect.

        Stock calls ``vehicle.handle_collisions(other, dt)`` for every vehicle and every later vehicle, then
        every road object. With the stock ``handle_collisions``/``_is_colliding``, a pair whose centre
        distance exceeds ``(diagonal + other.diagonal) / 2 + speed * dt`` returns without any side effect,
        so skipping it (with a margin far above rounding differences) changes nothing; the remaining calls
        are made in the stock order, so overlapping ``impact`` assignments resolve identically.
        """
        vehicles, objects = self.vehicles, self.objects
        others = list(vehicles) + list(objects)
        n, total = len(vehicles), len(others)
        try:
            centres = np.array([o.position for o in others], dtype=np.float64).reshape(total, 2)
            diagonals = np.array([o.diagonal for o in others], dtype=np.float64).reshape(total)
            speeds = np.array([v.speed for v in vehicles], dtype=np.float64).reshape(n)
        except (AttributeError, TypeError, ValueError):
            centres = None
        if centres is None or n == 0:
            for i, vehicle in enumerate(vehicles):
                for other in others[i + 1 :]:
                    vehicle.handle_collisions(other, dt)
            return
        delta = centres[None, :, :] - centres[:n, None, :]
        distance = np.sqrt(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1])
        threshold = (diagonals[:n, None] + diagonals[None, :]) / 2 + speeds[:, None] * dt
        maybe = ~(distance > threshold + _FILTER_RTOL * np.abs(threshold) + _FILTER_ATOL)
        # A vehicle whose class or instance replaces the collision methods is checked against everything.
        replaced = np.array([_replaces_collision_methods(v) for v in vehicles], dtype=bool)
        maybe |= replaced[:, None]
        maybe &= np.arange(total)[None, :] > np.arange(n)[:, None]
        for i, k in zip(*np.nonzero(maybe)):
            vehicles[i].handle_collisions(others[k], dt)

    def enforce_road_rules(self) -> None:
        """Find conflicts and resolve them by assigning yielding vehicles and stopping them.

        Same semantics and side-effect order as ``RegulatedRoad.enforce_road_rules``: first release the
        vehicles whose yield has expired, then visit the pairs (i < j) in order and make the lower-priority
        (or rear) vehicle of each conflicting pair yield, if it is a ``ControlledVehicle`` but not an
        ``MDPVehicle``.
        """
        if type(self).is_conflict_possible is not RegulatedRoad.is_conflict_possible:
            super().enforce_road_rules()
            return

        # Unfreeze previous yielding vehicles
        for v in self.vehicles:
            if getattr(v, "is_yielding", False):
                if v.yield_timer >= self.YIELD_DURATION * self.REGULATION_FREQUENCY:
                    v.target_speed = v.lane.speed_limit
                    delattr(v, "color")
                    v.is_yielding = False
                else:
                    v.yield_timer += 1

        vehicles = list(self.vehicles)
        if len(vehicles) < 2:
            return  # the stock pair loop is empty: nothing is predicted

        times = np.arange(self.CONFLICT_STEP, self.CONFLICT_HORIZON, self.CONFLICT_STEP)
        exact_positions, exact_headings, counts, positions = self._predict_all(vehicles, times)

        for i, j, steps in self._candidate_pairs(vehicles, positions, counts):
            if self._conflict_at(
                vehicles[i],
                vehicles[j],
                exact_positions[i],
                exact_headings[i],
                exact_positions[j],
                exact_headings[j],
                steps,
            ):
                yielding_vehicle = self.respect_priorities(vehicles[i], vehicles[j])
                if (
                    yielding_vehicle is not None
                    and isinstance(yielding_vehicle, ControlledVehicle)
                    and not isinstance(yielding_vehicle, MDPVehicle)
                ):
                    yielding_vehicle.color = self.YIELDING_COLOR
                    yielding_vehicle.target_speed = 0
                    yielding_vehicle.is_yielding = True
                    yielding_vehicle.yield_timer = 0

    @staticmethod
    def _predict_all(
        vehicles: Sequence[Vehicle], times: np.ndarray
    ) -> tuple[list[Sequence[np.ndarray]], list[Sequence[float]], np.ndarray, np.ndarray]:
        """Predict every vehicle once at ``times``, as ``predict_trajectory_constant_speed`` would.

        :return: per vehicle, the positions and headings to feed the exact checks (rows of numpy arrays
            for closed-form predictions, the vehicle's own return values for fallbacks); per vehicle, the
            number of usable prediction steps (the stock ``zip`` stops at the shortest sequence); and all
            positions as one float64 array (vehicles, steps, 2), NaN-padded, for the distance filter.
        """
        n, m = len(vehicles), times.shape[0]
        exact_positions: list[Sequence[np.ndarray]] = [()] * n
        exact_headings: list[Sequence[float]] = [()] * n
        counts = np.full(n, m, dtype=np.intp)
        bicycles: list[int] = []
        for k, v in enumerate(vehicles):
            kind = _prediction_kind(v)
            if kind == _ROUTE:
                exact_positions[k], exact_headings[k] = _predict_along_route(v, times)
            elif kind == _BICYCLE:
                bicycles.append(k)
            else:
                predicted_positions, predicted_headings = v.predict_trajectory_constant_speed(times)
                exact_positions[k], exact_headings[k] = predicted_positions, predicted_headings
                counts[k] = min(len(predicted_positions), len(predicted_headings))
        if bicycles:
            bicycle_positions, bicycle_headings = _predict_bicycles([vehicles[k] for k in bicycles], times)
            for row, k in enumerate(bicycles):
                exact_positions[k], exact_headings[k] = bicycle_positions[row], bicycle_headings[row]

        steps = int(counts.max())
        positions = np.full((n, steps, 2), np.nan, dtype=np.float64)
        for k in range(n):
            c = int(counts[k])
            if c:
                positions[k, :c] = np.asarray([exact_positions[k][t] for t in range(c)], dtype=np.float64)
        return exact_positions, exact_headings, counts, positions

    @staticmethod
    def _candidate_pairs(
        vehicles: Sequence[Vehicle], positions: np.ndarray, counts: np.ndarray
    ) -> list[tuple[int, int, np.ndarray]]:
        """Pairs (i < j, in the stock visiting order) and the prediction steps where they may conflict.

        The stock check skips a step when ``norm(p_j - p_i) > v_i.LENGTH``; this keeps every step where the
        vectorised distance is not clearly above that threshold (NaN distances are kept too, as the stock
        comparison lets them through), and only steps both predictions have.
        """
        n, steps = positions.shape[0], positions.shape[1]
        lengths = np.array([float(v.LENGTH) for v in vehicles], dtype=np.float64)
        threshold = lengths * (1 + _FILTER_RTOL) + _FILTER_ATOL
        delta = positions[None, :, :, :] - positions[:, None, :, :]
        distance = np.sqrt(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1])
        near = ~(distance > threshold[:, None, None])
        usable = np.arange(steps)[None, None, :] < np.minimum(counts[:, None], counts[None, :])[:, :, None]
        near &= usable & np.triu(np.ones((n, n), dtype=bool), k=1)[:, :, None]
        ii, jj = np.nonzero(near.any(axis=2))
        return [(int(i), int(j), np.flatnonzero(near[i, j])) for i, j in zip(ii, jj)]

    @staticmethod
    def _conflict_at(
        v1: Vehicle,
        v2: Vehicle,
        positions_1: Sequence[np.ndarray],
        headings_1: Sequence[float],
        positions_2: Sequence[np.ndarray],
        headings_2: Sequence[float],
        steps: np.ndarray,
    ) -> bool:
        """The stock ``is_conflict_possible`` loop, restricted to the steps the filter could not rule out."""
        for t in steps:
            position_1, heading_1 = positions_1[t], headings_1[t]
            position_2, heading_2 = positions_2[t], headings_2[t]
            # Fast spherical pre-check
            if np.linalg.norm(position_2 - position_1) > v1.LENGTH:
                continue
            # Accurate rectangular check
            if utils.rotated_rectangles_intersect(
                (position_1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, heading_1),
                (position_2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, heading_2),
            ):
                return True
        return False


def make_fast(road: RegulatedRoad) -> FastRegulatedRoad:
    """Turn ``road`` into a :class:`FastRegulatedRoad` in place and return it.

    In place, because vehicles keep a reference to their road: the object (and so every vehicle's
    ``road``, the rng, the step counter driving the regulation frequency) stays the same, only its class
    changes, which is sound because ``FastRegulatedRoad`` adds no instance state. Only an exact
    ``RegulatedRoad`` is converted: a subclass may override methods this class would silently replace.
    Its network, if a plain ``RoadNetwork``, is converted in place as well (see :func:`make_fast_network`).

    :param road: a ``RegulatedRoad`` (or an already fast road, returned unchanged)
    :return: the same object, now a ``FastRegulatedRoad``
    """
    if isinstance(road, FastRegulatedRoad):
        return road
    if type(road) is not RegulatedRoad:
        raise TypeError(
            f"make_fast converts an exact RegulatedRoad, got {type(road).__name__}; "
            "construct FastRegulatedRoad (or a subclass of it) instead"
        )
    road.__class__ = FastRegulatedRoad
    if type(road.network) is RoadNetwork:
        make_fast_network(road.network)
    return road
