"""FastRegulatedRoad must reproduce highway-env's RegulatedRoad bit for bit.

* Identity: 3 seeds x 200 policy steps of the multi-agent intersection (3 continuous-action egos, 5 Hz
  policy, 15 Hz simulation, ~15 vehicles) with the stock road and with FastRegulatedRoad give bit-identical
  positions, headings, speeds, yield flags (and crash flags, target speeds, yield timers) of every vehicle
  at every step. The stock side is slow (~15 s per seed on the 2-core CI box), so the six runs are spread over
  two forked worker processes.
* Negative controls: the same comparison catches a shorter prediction horizon and a too-tight filter.
* Direct checks on constructed scenes: who yields at a crossing, predictions vs the stock predictions,
  per-tick prediction counts of a fallback vehicle, neighbour queries, collisions, ``make_fast``.
* Closest lane: ``FastRoadNetwork.get_closest_lane_index`` equals stock for ~5000 queries around the
  intersection, far away, on lanes, exactly on lane ends and joints (exact ties), on the branch cuts of the
  circular lanes, with and without heading; a network with zero tolerance and perturbed estimates fails it.
  The fast side of the identity runs uses FastRoadNetwork, the stock side a plain RoadNetwork (asserted);
  constructed scenes give every road its own copy of the (plain) intersection network.

The env observes only ``time`` (AttributesObservation): the stock Kinematics observation is pandas-bound,
costs more than the simulation itself and does not influence the dynamics under test.
"""

from __future__ import annotations

import copy
import importlib
import importlib.util
import multiprocessing
import pickle
import sys
import warnings
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import ModuleType

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np
import pytest
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle


def _load_regulation() -> ModuleType:
    """``d2p_rl.envs.regulation`` if the package imports, else ``envs/regulation.py`` loaded by path.

    The path fallback keeps this test independent of the rest of the (concurrently developed) package.
    """
    try:
        return importlib.import_module("d2p_rl.envs.regulation")
    except Exception:
        name = "_d2p_rl_envs_regulation_under_test"
        if name in sys.modules:
            return sys.modules[name]
        path = Path(__file__).resolve().parents[2] / "envs" / "regulation.py"
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module


regulation = _load_regulation()
FastRegulatedRoad = regulation.FastRegulatedRoad
FastRoadNetwork = regulation.FastRoadNetwork
make_fast = regulation.make_fast
make_fast_network = regulation.make_fast_network

SEEDS = (0, 1, 2)  # 5 until session 13; 3 keep yielding and crashes exercised (asserted) at 60 % of the cost
STEPS = 200
TIMES = np.arange(0.25, 3, 0.25)  # the stock is_conflict_possible prediction times
CONFIG = {
    "controlled_vehicles": 3,
    "action": {"type": "MultiAgentAction", "action_config": {"type": "ContinuousAction"}},
    "observation": {"type": "AttributesObservation", "attributes": ["time"]},
    "policy_frequency": 5,
    "simulation_frequency": 15,
    "spawn_probability": 0.8,
    "initial_vehicle_count": 15,
}


class ShortHorizonRoad(FastRegulatedRoad):
    """Negative control: predicts 2 s ahead instead of 3 s."""

    CONFLICT_HORIZON = 2


class TightFilterRoad(FastRegulatedRoad):
    """Negative control: the distance filter loses the last prediction step of every candidate pair."""

    @staticmethod
    def _candidate_pairs(vehicles, positions, counts):
        pairs = FastRegulatedRoad._candidate_pairs(vehicles, positions, counts)
        return [(i, j, steps[:-1]) for i, j, steps in pairs]


ROADS: dict[str, type[RegulatedRoad] | None] = {
    "stock": None,
    "fast": FastRegulatedRoad,
    "short_horizon": ShortHorizonRoad,
    "tight_filter": TightFilterRoad,
}


def _make_env(variant: str) -> gym.Env:
    """The intersection env; for non-stock variants, its road class is switched as soon as it is built.

    Switching in ``_make_road`` (before any vehicle exists) means the reset's warm-up simulation also runs
    on the variant road. ``make_fast``'s in-place conversion is legitimate: the object stays the same and
    FastRegulatedRoad adds no instance state (see ``test_make_fast_converts_in_place``).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("intersection-multi-agent-v1", config=CONFIG)
    road_class = ROADS[variant]
    if road_class is not None:
        unwrapped = env.unwrapped
        make_road = unwrapped._make_road

        def _make_variant_road() -> None:
            make_road()
            unwrapped.road = make_fast(unwrapped.road)
            unwrapped.road.__class__ = road_class

        unwrapped._make_road = _make_variant_road
    return env


def _snapshot(env: gym.Env) -> np.ndarray:
    """Every vehicle's x, y, heading, speed, yield flag, crash flag, target speed and yield timer."""
    return np.array(
        [
            [
                v.position[0],
                v.position[1],
                v.heading,
                v.speed,
                getattr(v, "is_yielding", False),
                v.crashed,
                getattr(v, "target_speed", np.nan),
                getattr(v, "yield_timer", -1),
            ]
            for v in env.unwrapped.road.vehicles
        ],
        dtype=np.float64,
    ).reshape(-1, 8)


def _simulate(variant: str, seed: int, steps: int, stop: Callable[[int, np.ndarray], bool] | None = None):
    """Snapshots after each of ``steps`` policy steps with seeded random actions, identical across variants.

    Episodes restart (unseeded, so from the env's own rng) once every agent is done or time is up.
    ``stop(step, snapshot)`` may end the run early.
    """
    env = _make_env(variant)
    expected_network = RoadNetwork if variant == "stock" else FastRoadNetwork
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps, CONFIG["controlled_vehicles"], 2)).astype(np.float32)
    actions[..., 1] *= 0.1  # gentle steering keeps the egos in the intersection for a while
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.reset(seed=seed)
        snapshots = []
        for k in range(steps):
            _, _, terminated, truncated, _ = env.step(tuple(actions[k]))
            snapshots.append(_snapshot(env))
            assert type(env.unwrapped.road.network) is expected_network
            if stop is not None and stop(k, snapshots[-1]):
                break
            if all(terminated) or truncated:
                env.reset()
    env.close()
    return snapshots


def _simulate_job(job: tuple[str, int]) -> list[np.ndarray]:
    variant, seed = job
    return _simulate(variant, seed, STEPS)


def _first_difference(a: list[np.ndarray], b: list[np.ndarray]) -> int | None:
    """First step whose snapshots differ in any bit (or in the number of vehicles), else None."""
    for k, (x, y) in enumerate(zip(a, b)):
        if x.shape != y.shape or x.tobytes() != y.tobytes():
            return k
    return None if len(a) == len(b) else min(len(a), len(b))


@pytest.fixture(scope="module")
def trajectories() -> dict[tuple[str, int], list[np.ndarray]]:
    """Stock and fast trajectories for every seed, computed once per test session."""
    jobs = [("stock", seed) for seed in SEEDS] + [("fast", seed) for seed in SEEDS]
    if "fork" in multiprocessing.get_all_start_methods():
        with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("fork")) as pool:
            results = list(pool.map(_simulate_job, jobs))
    else:
        results = [_simulate_job(job) for job in jobs]
    return dict(zip(jobs, results))


@pytest.mark.parametrize("seed", SEEDS)
def test_fast_road_is_bit_identical_to_stock(trajectories, seed):
    stock, fast = trajectories["stock", seed], trajectories["fast", seed]
    assert len(stock) == len(fast) == STEPS
    assert _first_difference(stock, fast) is None
    vehicles = [len(s) for s in stock]
    assert 8 <= np.mean(vehicles) <= 25, "the scenario should keep roughly 15 vehicles on the road"


def test_identity_runs_exercise_yielding_and_crashes(trajectories):
    """The comparison is only meaningful if the regulation and collisions actually act."""
    yielding = sum(int(s[:, 4].sum()) for seed in SEEDS for s in trajectories["stock", seed])
    crashed = sum(int(s[:, 5].sum()) for seed in SEEDS for s in trajectories["stock", seed])
    assert yielding > 50
    assert crashed > 50


@pytest.mark.parametrize("variant", ["short_horizon", "tight_filter"])
def test_comparison_detects_a_changed_regulation(trajectories, variant):
    """Negative control: a road that decides differently diverges from the stock trajectory."""
    reference = trajectories["stock", SEEDS[0]]

    def differs(step: int, snapshot: np.ndarray) -> bool:
        return snapshot.shape != reference[step].shape or snapshot.tobytes() != reference[step].tobytes()

    changed = _simulate(variant, SEEDS[0], STEPS, stop=differs)
    assert _first_difference(reference, changed) is not None


# --- constructed scenes --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def network():
    """highway-env's 4-way intersection network (horizontal roads have priority)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("intersection-v0")
        env.reset(seed=0)
    return env.unwrapped.road.network


def _road(road_class, network, **kwargs):
    """A road of ``road_class`` on its own copy of ``network`` (fast roads convert theirs in place)."""
    road = road_class(network=copy.deepcopy(network), np_random=np.random.default_rng(0), **kwargs)
    expected = FastRoadNetwork if issubclass(road_class, FastRegulatedRoad) else RoadNetwork
    assert type(road.network) is expected and type(network) is RoadNetwork
    return road


def _on_lane(cls, road, lane_index, longitudinal, speed, destination=None, **kwargs):
    lane = road.network.get_lane(lane_index)
    vehicle = cls(road, lane.position(longitudinal, 0), lane.heading_at(longitudinal), speed, **kwargs)
    if destination is not None and hasattr(vehicle, "plan_route_to"):
        vehicle.plan_route_to(destination)
    road.vehicles.append(vehicle)
    return vehicle


def _yield_state(road: Road) -> list[tuple]:
    return [
        (
            getattr(v, "is_yielding", None),
            getattr(v, "yield_timer", None),
            getattr(v, "target_speed", None),
            getattr(v, "color", "unset"),
        )
        for v in road.vehicles
    ]


def _crossing_scene(road_class, network, first: type, second: type, first_lane: str = "o0"):
    """A vehicle on ``first_lane`` going straight, and one from the west going straight, meeting mid-way."""
    road = _road(road_class, network)
    approach = int(first_lane[1])
    a = _on_lane(first, road, (first_lane, f"ir{approach}", 0), 90.0, 8.0, destination=f"o{(approach + 2) % 4}")
    b = _on_lane(second, road, ("o1", "ir1", 0), 90.0, 8.0, destination="o3")
    return road, a, b


@pytest.mark.parametrize(
    ("first", "second", "first_lane", "expected"),
    [
        (IDMVehicle, IDMVehicle, "o0", "first"),  # vertical (priority 1) yields to horizontal (3)
        (IDMVehicle, Vehicle, "o0", "first"),  # the ego (plain Vehicle, bicycle prediction) has priority
        (Vehicle, IDMVehicle, "o0", None),  # the ego should yield but is not a ControlledVehicle
        (MDPVehicle, IDMVehicle, "o0", None),  # MDP vehicles never yield
        (IDMVehicle, IDMVehicle, "o2", "first"),  # same from the north
    ],
)
def test_same_vehicle_yields_at_a_crossing(network, first, second, first_lane, expected):
    outcomes = []
    for road_class in (RegulatedRoad, FastRegulatedRoad):
        road, a, b = _crossing_scene(road_class, network, first, second, first_lane)
        road.enforce_road_rules()
        first_tick = _yield_state(road)
        road.enforce_road_rules()  # releases the yield, then re-assigns it
        outcomes.append((first_tick, _yield_state(road)))
        yielding = [name for name, v in (("first", a), ("second", b)) if getattr(v, "is_yielding", False)]
        assert yielding == ([expected] if expected else [])
    assert outcomes[0] == outcomes[1]


def test_rear_vehicle_yields_on_equal_priority(network):
    outcomes = []
    for road_class in (RegulatedRoad, FastRegulatedRoad):
        road = _road(road_class, network)
        rear = _on_lane(IDMVehicle, road, ("o1", "ir1", 0), 80.0, 8.0, destination="o3")
        front = _on_lane(IDMVehicle, road, ("o1", "ir1", 0), 84.0, 8.0, destination="o3")
        road.enforce_road_rules()
        assert rear.is_yielding and not getattr(front, "is_yielding", False)
        outcomes.append(_yield_state(road))
    assert outcomes[0] == outcomes[1]


def _stock_prediction(vehicle: Vehicle) -> tuple[np.ndarray, np.ndarray]:
    positions, headings = vehicle.predict_trajectory_constant_speed(TIMES)
    return np.array(positions, dtype=np.float64), np.array(headings, dtype=np.float64)


def test_predictions_are_bit_identical_to_stock(network):
    """Closed-form predictions of every kind equal the stock ``predict_trajectory_constant_speed``."""
    road = _road(FastRegulatedRoad, network)
    vehicles = [
        _on_lane(IDMVehicle, road, ("o0", "ir0", 0), 80.0, 8.0, destination="o2"),  # straight through
        _on_lane(IDMVehicle, road, ("o1", "ir1", 0), 95.0, 9.0, destination="o0"),  # right turn (arc)
        _on_lane(IDMVehicle, road, ("o3", "ir3", 0), 70.0, 31.0, destination="o0"),  # left turn, 3 lanes
        _on_lane(IDMVehicle, road, ("ir2", "il3", 0), 3.0, 7.0, destination="o3"),  # on an arc
        _on_lane(MDPVehicle, road, ("o2", "ir2", 0), 60.0, 10.0, destination="o0"),
        _on_lane(IDMVehicle, road, ("o2", "ir2", 0), 20.0, 5.0),  # no route
        _on_lane(Vehicle, road, ("o0", "ir0", 0), 40.0, 9.0),  # ego, no steering
        _on_lane(Vehicle, road, ("o1", "ir1", 0), 40.0, 7.0),  # ego, steering
        _on_lane(Vehicle, road, ("o2", "ir2", 0), 40.0, 6.0),  # ego, crashed
        _on_lane(Vehicle, road, ("o3", "ir3", 0), 40.0, 5.0),  # ego, pending impact
        _on_lane(Vehicle, road, ("o3", "ir3", 0), 10.0, 45.0),  # ego, above MAX_SPEED
        _on_lane(Vehicle, road, ("o0", "ir0", 0), 10.0, -45.0),  # ego, below MIN_SPEED
        _on_lane(Vehicle, road, ("o1", "ir1", 0), 10.0, 6.0, predition_type="zero_steering"),
    ]
    vehicles[2].route = vehicles[2].route[1:]  # route not starting on the current lane
    vehicles[7].action = {"steering": np.float64(0.31), "acceleration": 1.5}
    vehicles[8].crashed = True
    vehicles[8].action = {"steering": -0.2, "acceleration": 0.0}
    vehicles[9].impact = np.array([0.3, -0.1])
    vehicles[10].action = {"steering": 0.05, "acceleration": 2.0}
    vehicles[12].action = {"steering": 0.4, "acceleration": 0.0}
    kinds = [regulation._prediction_kind(v) for v in vehicles]
    assert kinds == [regulation._ROUTE] * 6 + [regulation._BICYCLE] * 7

    fast_positions, fast_headings, counts, _ = FastRegulatedRoad._predict_all(vehicles, TIMES)
    assert (counts == len(TIMES)).all()
    for k, v in enumerate(vehicles):
        positions, headings = _stock_prediction(v)
        assert np.asarray(fast_positions[k]).tobytes() == positions.tobytes(), k
        assert np.asarray(fast_headings[k], dtype=np.float64).tobytes() == headings.tobytes(), k


class _PathFollower(Vehicle):
    """Like our pedestrians: a plain Vehicle subclass with its own step (no closed-form prediction)."""

    predictions = 0

    def step(self, dt: float) -> None:
        self.position = self.position + dt * self.speed * np.array([np.cos(self.heading), np.sin(self.heading)])
        self.on_state_update()

    def predict_trajectory_constant_speed(self, times):
        type(self).predictions += 1
        return super().predict_trajectory_constant_speed(times)


def test_fallback_vehicle_is_predicted_once_per_tick_with_stock_outcome(network):
    outcomes, counts = [], []
    for road_class in (RegulatedRoad, FastRegulatedRoad):
        road, _, _ = _crossing_scene(road_class, network, IDMVehicle, IDMVehicle)
        _on_lane(IDMVehicle, road, ("o2", "ir2", 0), 70.0, 8.0, destination="o0")
        walker = _on_lane(_PathFollower, road, ("o3", "ir3", 0), 96.0, 1.5)
        walker.heading += np.pi / 2  # crossing the approach lane
        _PathFollower.predictions = 0
        road.enforce_road_rules()
        counts.append(_PathFollower.predictions)
        outcomes.append(_yield_state(road))
    assert regulation._prediction_kind(walker) == regulation._FALLBACK
    assert counts == [len(road.vehicles) - 1, 1]  # stock: once per pair; fast: once per tick
    assert outcomes[0] == outcomes[1]


def test_obstacle_among_vehicles_fails_like_stock(network):
    for road_class in (RegulatedRoad, FastRegulatedRoad):
        road, _, _ = _crossing_scene(road_class, network, IDMVehicle, IDMVehicle)
        road.vehicles.append(Obstacle(road, [0.0, 0.0]))
        with pytest.raises(AttributeError):
            road.enforce_road_rules()


def test_overridden_conflict_check_is_honoured(network):
    class AlwaysConflicting(FastRegulatedRoad):
        @staticmethod
        def is_conflict_possible(v1, v2, horizon=3, step=0.25):
            return True

    road = _road(AlwaysConflicting, network)
    far = _on_lane(IDMVehicle, road, ("o0", "ir0", 0), 5.0, 8.0, destination="o2")
    _on_lane(IDMVehicle, road, ("o1", "ir1", 0), 90.0, 8.0, destination="o3")
    road.enforce_road_rules()
    assert far.is_yielding


def _populated_road(seed: int = 0, steps: int = 25):
    env = _make_env("fast")
    rng = np.random.default_rng(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.reset(seed=seed)
        for _ in range(steps):
            env.step(tuple(rng.uniform(-1, 1, size=(3, 2)).astype(np.float32) * [1.0, 0.1]))
    return env.unwrapped.road


@pytest.mark.parametrize("connected_lanes", [False, True])
def test_neighbour_vehicles_match_stock(connected_lanes):
    road = _populated_road()
    road.neighbour_vehicles_connected_lanes = connected_lanes
    road.objects.append(Obstacle(road, road.network.get_lane(("o0", "ir0", 0)).position(95.0, 0.0)))
    lane_indexes = [None, *road.network.lanes_dict()]
    checked = 0
    for vehicle in road.vehicles:
        for lane_index in lane_indexes:
            expected = Road.neighbour_vehicles(road, vehicle, lane_index)
            got = road.neighbour_vehicles(vehicle, lane_index)
            assert got[0] is expected[0] and got[1] is expected[1]
            checked += expected != (None, None)
    assert checked > 50


def _collision_scene(road_class, network):
    road = _road(road_class, network)
    lane = ("o0", "ir0", 0)
    _on_lane(IDMVehicle, road, lane, 50.0, 8.0, destination="o2")
    _on_lane(Vehicle, road, lane, 53.0, 2.0)  # overlaps the one behind
    _on_lane(Vehicle, road, lane, 54.5, 3.0)  # overlaps the previous one
    _on_lane(IDMVehicle, road, ("o1", "ir1", 0), 30.0, 8.0, destination="o3")  # runs into the obstacle
    _on_lane(Vehicle, road, ("o2", "ir2", 0), 30.0, 8.0)  # alone
    road.objects.append(Obstacle(road, road.network.get_lane(("o1", "ir1", 0)).position(33.0, 0.0)))
    return road


def test_collisions_match_stock(network):
    states = []
    for road_class in (RegulatedRoad, FastRegulatedRoad):
        road = _collision_scene(road_class, network)
        for _ in range(5):
            road.act()
            road.step(1 / 15)
        states.append(
            [
                (v.position.tobytes(), v.crashed, None if v.impact is None else np.asarray(v.impact).tobytes())
                for v in road.vehicles + road.objects
            ]
        )
    assert states[0] == states[1]
    assert sum(crashed for _, crashed, _ in states[0]) >= 4


def test_make_fast_converts_in_place(network):
    road = _road(RegulatedRoad, network)
    vehicle = _on_lane(IDMVehicle, road, ("o0", "ir0", 0), 50.0, 8.0, destination="o2")
    road.steps = 5
    attributes = dict(vars(road))
    lane_network = road.network
    fast = make_fast(road)
    assert fast is road and type(road) is FastRegulatedRoad and vehicle.road is road
    assert vars(road) == attributes  # no instance state added or changed
    assert road.network is lane_network and type(lane_network) is FastRoadNetwork  # converted in place
    assert make_fast(fast) is fast

    class CustomRoad(RegulatedRoad):
        pass

    with pytest.raises(TypeError):
        make_fast(CustomRoad(network=copy.deepcopy(network)))

    rebuilt = FastRegulatedRoad.from_road(RegulatedRoad(network=copy.deepcopy(network), vehicles=[vehicle]))
    assert isinstance(rebuilt, FastRegulatedRoad) and rebuilt.vehicles == [vehicle]
    assert type(rebuilt.network) is FastRoadNetwork


# --- closest lane ------------------------------------------------------------------------------------------


def _lanes(network: RoadNetwork) -> list:
    return [lane for to_dict in network.graph.values() for lanes in to_dict.values() for lane in lanes]


@pytest.fixture(scope="module")
def lane_queries(network) -> list[tuple[np.ndarray, object]]:
    """About 5000 (position, heading) queries; a quarter of them without heading.

    Uniform around the intersection and far away; on and beside every lane; exactly on every lane's ends
    (where consecutive lanes tie exactly); on the branch cut of every circular lane's polar angle and at
    its centre; with float32/int positions and numpy/int headings.
    """
    rng = np.random.default_rng(7)
    lanes = _lanes(network)
    positions: list[np.ndarray] = []
    headings: list[object] = []

    def add(position, heading_options):
        for heading in heading_options:
            positions.append(np.asarray(position))
            headings.append(heading)

    for p in rng.uniform(-40, 40, size=(2100, 2)):
        add(p, [float(rng.uniform(-4, 4)) if rng.random() < 0.75 else None])
    for p in rng.uniform(-1e4, 1e4, size=(250, 2)):
        add(p, [float(rng.uniform(-10, 10)) if rng.random() < 0.75 else None])
    for p in rng.uniform(-1e9, 1e9, size=(20, 2)):
        add(p, [float(rng.uniform(-1e3, 1e3)), None])
    for _ in range(1400):
        lane = lanes[rng.integers(len(lanes))]
        s = rng.uniform(-6, lane.length + 6)
        lateral = 0.0 if rng.random() < 0.3 else rng.uniform(-3, 3)
        noise = rng.choice([0.0, rng.normal(0, 0.3), np.pi, -np.pi, 2 * np.pi])
        add(lane.position(s, lateral), [float(lane.heading_at(s) + noise) if rng.random() < 0.75 else None])
    for lane in lanes:
        for s in (0.0, lane.length, lane.length / 2):
            h = lane.heading_at(s)
            options = [h, h + np.pi, h - 2 * np.pi, h + 0.1, None]
            add(lane.position(s, 0.0), options)
            add(lane.position(s, 1.0), options)
        if isinstance(lane, StraightLane):  # the exact end points, shared by the lanes that join there
            for point in (lane.start, lane.end):
                add(point.copy(), [lane.heading, lane.heading + np.pi / 2, None])
        if isinstance(lane, CircularLane):
            cut = lane.start_phase + np.pi
            for rho in (0.0, lane.radius / 2, lane.radius, 2 * lane.radius):
                point = lane.center + rho * np.array([np.cos(cut), np.sin(cut)])
                add(point, [float(rng.uniform(-4, 4)), lane.heading_at(0.0), None])
    for p in rng.uniform(-30, 30, size=(150, 2)):  # other scalar types
        add(p.astype(np.float32), [np.float32(rng.uniform(-4, 4))])
        add(np.round(p).astype(np.int64), [int(rng.integers(-3, 4))])
        add(p, [np.float64(rng.uniform(-4, 4))])
    return list(zip(positions, headings))


def _fast_copy(network: RoadNetwork, network_class: type = FastRoadNetwork) -> RoadNetwork:
    fast = make_fast_network(copy.deepcopy(network))
    fast.__class__ = network_class
    return fast


def _closest_lane_mismatches(fast: RoadNetwork, stock: RoadNetwork, queries) -> int:
    return sum(
        fast.get_closest_lane_index(position, heading) != RoadNetwork.get_closest_lane_index(stock, position, heading)
        for position, heading in queries
    )


def test_closest_lane_matches_stock(network, lane_queries):
    fast = _fast_copy(network)
    assert type(fast) is FastRoadNetwork and len(lane_queries) > 4800
    assert _closest_lane_mismatches(fast, network, lane_queries) == 0

    # The queries exercise what matters: exact and near ties, the branch cuts, both heading modes.
    lanes, table = _lanes(network), fast._table()
    exact_ties = near_ties = branch_cuts = 0
    for position, heading in lane_queries:
        px, py = (float(c) for c in position)
        h = None if heading is None else float(heading)
        estimates = fast._estimated_distances(table, px, py, h)
        branch_cuts += None in estimates
        if abs(px) < 200 and abs(py) < 200:
            distances = np.sort([lane.distance_with_heading(position, heading) for lane in lanes])
            exact_ties += bool(distances[0] == distances[1])
            near_ties += bool(0 < distances[1] - distances[0] < 1e-9)
    assert exact_ties >= 50 and near_ties >= 20 and branch_cuts >= 50
    assert sum(heading is None for _, heading in lane_queries) > 1000


def _perturbed(estimates: list) -> list:
    """Each estimate changed by a few parts in 1e12, differently for neighbouring lanes."""
    return [None if e is None else e * (1 + 1e-12 * ((7 * k) % 5 - 2)) + 1e-13 * ((3 * k) % 4 - 1.5)
            for k, e in enumerate(estimates)]


class PerturbedNetwork(FastRoadNetwork):
    """Estimates off by far more than rounding, far less than the tolerance: must still match stock."""

    def _estimated_distances(self, table, px, py, h):
        return _perturbed(FastRoadNetwork._estimated_distances(table, px, py, h))


class NoToleranceNetwork(PerturbedNetwork):
    """Negative control: the same estimates, trusted exactly (no tolerance)."""

    LANE_DISTANCE_RTOL = 0.0
    LANE_DISTANCE_ATOL = 0.0


def test_closest_lane_tolerance_absorbs_estimate_errors(network, lane_queries):
    assert _closest_lane_mismatches(_fast_copy(network, PerturbedNetwork), network, lane_queries) == 0


def test_closest_lane_comparison_detects_zero_tolerance(network, lane_queries):
    assert _closest_lane_mismatches(_fast_copy(network, NoToleranceNetwork), network, lane_queries) > 10


class _ShiftedLane(StraightLane):
    """An unknown lane class: a straight lane whose distance is offset (evaluated by its own code)."""

    def distance_with_heading(self, position, heading, heading_weight=1.0):
        return super().distance_with_heading(position, heading, heading_weight) - 0.5


def test_closest_lane_other_lane_kinds_and_unsupported_queries_match_stock(network):
    fast = _fast_copy(network)
    fast.add_lane("s0", "s1", SineLane([-30.0, -30.0], [30.0, 30.0], amplitude=2.0, pulsation=0.3, phase=0.0))
    fast.add_lane("s1", "s2", _ShiftedLane([-30.0, 30.0], [30.0, -30.0]))
    replaced = StraightLane([0.0, -20.0], [0.0, 20.0])
    replaced.distance_with_heading = (  # instance override
        lambda position, heading, heading_weight=1.0: StraightLane.distance_with_heading(
            replaced, position, heading, heading_weight
        )
        + 2.0
    )
    fast.add_lane("s2", "s3", replaced)
    stock = copy.deepcopy(fast)
    stock.__class__ = RoadNetwork
    kinds = [record[0] for record in fast._table().records]
    assert kinds[-3:] == [regulation._STOCK_LANE] * 3 and kinds.count(regulation._STOCK_LANE) == 3
    rng = np.random.default_rng(3)
    queries = [(p, float(rng.uniform(-4, 4)) if rng.random() < 0.7 else None) for p in rng.uniform(-35, 35, (400, 2))]
    answers = {RoadNetwork.get_closest_lane_index(stock, p, h)[0] for p, h in queries}
    assert {"s0", "s1", "s2"} <= answers  # the stock-evaluated lanes do win queries
    assert _closest_lane_mismatches(fast, stock, queries) == 0

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # Queries the estimates do not cover run the stock code, with the stock outcome.
        odd = [
            ([3.0, 40.0], 0.5),
            (np.array([3.0, 40.0, 1.0])[:2], np.array(0.5)),
            (np.array([np.nan, 1.0]), 0.0),
            (np.array([np.inf, 1.0]), None),
            (np.array([3.0, 40.0]), np.inf),
            (np.array([3.0, 40.0]), np.nan),
            (np.array([3.0, 40.0]), True),
            (np.array([1e13, 0.0]), 0.0),
            (np.array([3.0, 40.0]), 1e13),
        ]
        assert _closest_lane_mismatches(fast, stock, odd) == 0
        # A lane whose stock distance is NaN with a heading (zero radius): stock's argmin returns it.
        for net in (fast, stock):
            net.add_lane("s3", "s4", CircularLane([5.0, 5.0], 0.0, 0.0, 1.0))
        assert fast.get_closest_lane_index(np.array([3.0, 40.0]), 0.5) == ("s3", "s4", 0)
        assert _closest_lane_mismatches(fast, stock, queries[:100]) == 0


def test_closest_lane_table_follows_the_graph(network):
    fast = _fast_copy(network)
    stock = copy.deepcopy(network)
    table = fast._table()
    assert fast._table() is table  # reused while the graph is unchanged

    def check(change, position, heading, expected):
        """After ``change`` on both networks, stock (no longer its old answer) and fast answer ``expected``."""
        position = np.asarray(position, dtype=np.float64)
        before = stock.get_closest_lane_index(position, heading)
        for net in (fast, stock):
            change(net)
        assert before != expected == stock.get_closest_lane_index(position, heading)
        assert fast.get_closest_lane_index(position, heading) == expected

    check(lambda n: n.add_lane("far0", "far1", StraightLane([490.0, 500.0], [510.0, 500.0])),
          [500.0, 500.0], 0.0, ("far0", "far1", 0))
    check(lambda n: n.graph["far0"]["far1"].append(StraightLane([490.0, 501.0], [510.0, 501.0])),
          [500.0, 501.0], 0.0, ("far0", "far1", 1))
    check(lambda n: n.graph["far0"].update(far2=[StraightLane([500.0, 499.0], [500.0, 520.0])]),
          [500.0, 510.0], np.pi / 2, ("far0", "far2", 0))
    check(lambda n: n.graph.update(far3={"far4": [StraightLane([505.0, 495.0], [505.0, 520.0])]}),
          [505.0, 515.0], np.pi / 2, ("far3", "far4", 0))
    check(lambda n: n.graph.__setitem__("far0", {"far1": [StraightLane([0.0, 60.0], [4.0, 60.0])]}),
          [2.0, 60.0], 0.0, ("far0", "far1", 0))

    def shift(n):  # geometry changed in place: the documented contract is to clear the table
        lane = n.get_lane(("o0", "ir0", 0))
        lane.start = lane.start + np.array([30.0, 0.0])
        if isinstance(n, FastRoadNetwork):
            n.clear_lane_table()

    check(shift, [32.0, 60.0], -np.pi / 2, ("o0", "ir0", 0))

    # Copies and pickles drop the table and rebuild it from their own lanes.
    for clone in (copy.deepcopy(fast), pickle.loads(pickle.dumps(fast))):
        assert type(clone) is FastRoadNetwork and "_lane_table" not in vars(clone)
        queries = [(np.array([32.0, 60.0]), -np.pi / 2), (np.array([505.0, 515.0]), None)]
        assert _closest_lane_mismatches(clone, stock, queries) == 0
        assert clone._table().lanes[0] is clone.graph["o0"]["ir0"][0]


def test_make_fast_network_converts_in_place(network):
    plain = copy.deepcopy(network)
    graph = plain.graph
    assert make_fast_network(plain) is plain and type(plain) is FastRoadNetwork and plain.graph is graph
    assert make_fast_network(plain) is plain

    class CustomNetwork(RoadNetwork):
        pass

    custom = CustomNetwork()
    with pytest.raises(TypeError):
        make_fast_network(custom)
    assert type(FastRegulatedRoad(network=custom).network) is CustomNetwork  # left as it is
    assert FastRegulatedRoad().network is None
    road = FastRegulatedRoad(network=plain)
    assert road.network is plain
