"""FastRegulatedRoad must reproduce highway-env's RegulatedRoad bit for bit.

* Identity: 5 seeds x 200 policy steps of the multi-agent intersection (3 continuous-action egos, 5 Hz
  policy, 15 Hz simulation, ~15 vehicles) with the stock road and with FastRegulatedRoad give bit-identical
  positions, headings, speeds, yield flags (and crash flags, target speeds, yield timers) of every vehicle
  at every step. The stock side is slow (~10 s per seed), so the ten runs are spread over two forked
  worker processes.
* Negative controls: the same comparison catches a shorter prediction horizon and a too-tight filter.
* Direct checks on constructed scenes: who yields at a crossing, predictions vs the stock predictions,
  per-tick prediction counts of a fallback vehicle, neighbour queries, collisions, ``make_fast``.

The env observes only ``time`` (AttributesObservation): the stock Kinematics observation is pandas-bound,
costs more than the simulation itself and does not influence the dynamics under test.
"""

from __future__ import annotations

import importlib
import importlib.util
import multiprocessing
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
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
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
make_fast = regulation.make_fast

SEEDS = (0, 1, 2, 3, 4)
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
    road = road_class(network=network, np_random=np.random.default_rng(0))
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
        road = road_class(network=network, np_random=np.random.default_rng(0))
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
    road = FastRegulatedRoad(network=network, np_random=np.random.default_rng(0))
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

    road = AlwaysConflicting(network=network, np_random=np.random.default_rng(0))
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
    road = road_class(network=network, np_random=np.random.default_rng(0))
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
    road = RegulatedRoad(network=network, np_random=np.random.default_rng(0))
    vehicle = _on_lane(IDMVehicle, road, ("o0", "ir0", 0), 50.0, 8.0, destination="o2")
    road.steps = 5
    attributes = dict(vars(road))
    fast = make_fast(road)
    assert fast is road and type(road) is FastRegulatedRoad and vehicle.road is road
    assert vars(road) == attributes  # no instance state added or changed
    assert make_fast(fast) is fast

    class CustomRoad(RegulatedRoad):
        pass

    with pytest.raises(TypeError):
        make_fast(CustomRoad(network=network))

    rebuilt = FastRegulatedRoad.from_road(RegulatedRoad(network=network, vehicles=[vehicle]))
    assert isinstance(rebuilt, FastRegulatedRoad) and rebuilt.vehicles == [vehicle]
