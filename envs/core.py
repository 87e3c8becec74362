"""The PettingZoo parallel V2X intersection env (DESIGN section 3).

Agents ``vehicle_0 .. vehicle_{N-1}`` (connected automated vehicles) plan 10 waypoints every 0.2 s;
a PID follower tracks them at simulation frequency. ``rsu_0`` (the roadside unit) chooses which cells
of its raster to transmit. Each vehicle observes its own occluded raster history, the RSU frames it
received over the V2X link (latency, loss, pose noise, range), its route target, command and speed.
Scoring follows CARLA's leaderboard: the per-step reward ``(DS_t - DS_{t-1}) / 100`` sums to DS / 100.

Template hooks in the style of highway-env: :meth:`_spawn_scenario`, :meth:`_simulate`,
:meth:`_score`, :meth:`_observe`, :meth:`_rewards`, :meth:`_infos`.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from contextlib import contextmanager
from typing import Any

import numpy as np
from gymnasium import spaces as gspaces
from pettingzoo import ParallelEnv

from d2p_rl import spaces as S
from d2p_rl.config import merge_config
from d2p_rl.envs.channel import V2XChannel
from d2p_rl.envs.config import ChannelConfig, EnvConfig
from d2p_rl.envs.controller import FollowerConfig, WaypointFollower
from d2p_rl.envs.raster import ON, Objects, Rasterizer, StaticMap, route_value
from d2p_rl.envs.scenarios import SCENARIOS, ScenarioSpec
from d2p_rl.envs.scoring import STATUS, RouteScore
from d2p_rl.envs.world import (
    EgoVehicle,
    Route,
    V2XWorld,
    VulnerableRoadUser,
    box_distance,
    build_route,
    corner_buildings,
    exit_for,
    pose_of,
)
from d2p_rl.geometry import frame_to_world, poses_in_frame, relative_pose, world_to_frame

RSU_POSE = (0.0, 0.0, -np.pi / 2)  # world pose of the RSU: at the centre, its frame's forward is screen-up
WAYPOINT_LIMIT = 60.0  # [m] bound of the waypoint action space (far beyond 2 s at any reachable speed)
INFO_KEYS = (
    "ds", "rc", "is", "collisions_vehicle", "collisions_vru", "collisions_static", "collisions_passive",
    "collisions_connected", "offroad", "comm_rate", "comm_bytes", "speed", "progress", "route_length", "distance",
    "status", "time",
)
COUNT_KEYS = ("collisions_vehicle", "collisions_vru", "collisions_static", "collisions_passive",
              "collisions_connected", "offroad")
"""The INFO_KEYS that count events: summed, not averaged, over the vehicles (the RSU's infos, evaluate)."""


def vehicle_observation_space() -> gspaces.Dict:
    T = S.T_HIST
    ego_shape = (T, len(S.EGO_CHANNELS), *S.EGO_GRID.shape)
    rsu_shape = (T, len(S.RSU_CHANNELS), *S.RSU_GRID.shape)
    inf = np.float32(np.inf)
    pose_low, pose_high = np.array([-inf, -inf, -np.pi], np.float32), np.array([inf, inf, np.pi], np.float32)
    return gspaces.Dict({
        "bev": gspaces.Box(0, 255, ego_shape, np.uint8),
        "rsu_bev": gspaces.Box(0, 255, rsu_shape, np.uint8),
        "rsu_pose": gspaces.Box(pose_low, pose_high, (3,), np.float32),
        "past_poses": gspaces.Box(np.tile(pose_low, (T, 1)), np.tile(pose_high, (T, 1)), (T, 3), np.float32),
        "rsu_valid": gspaces.Box(0.0, 1.0, (1,), np.float32),
        "rsu_age": gspaces.Box(0.0, inf, (1,), np.float32),
        "target": gspaces.Box(-inf, inf, (2,), np.float32),
        "command": gspaces.Box(0.0, 1.0, (len(S.COMMANDS),), np.float32),
        "speed": gspaces.Box(-inf, inf, (1,), np.float32),
    })


def rsu_observation_space() -> gspaces.Dict:
    return gspaces.Dict({"bev": gspaces.Box(0, 255, (S.T_HIST, len(S.RSU_CHANNELS), *S.RSU_GRID.shape),
                                            np.uint8)})


def vehicle_action_space() -> gspaces.Box:
    return gspaces.Box(-WAYPOINT_LIMIT, WAYPOINT_LIMIT, (S.T_FUTURE, 2), np.float32)


def rsu_action_space() -> gspaces.Box:
    return gspaces.Box(0.0, 1.0, (S.RSU_MASK_GRID, S.RSU_MASK_GRID), np.float32)


@dataclasses.dataclass
class _Vehicle:
    """Per-agent episode state of one connected vehicle."""

    name: str
    ego: EgoVehicle
    route: Route
    route_raster: Any
    score: RouteScore
    follower: WaypointFollower
    history: deque
    poses: deque  # (x, y, heading) world poses of the history frames, oldest first
    plan: np.ndarray | None = None
    plan_world: np.ndarray | None = None  # (T_FUTURE + 1, 2) the position it planned from, then its waypoints
    prev_ds: float = 0.0
    accel: float = 0.0


class V2XParallelEnv(ParallelEnv):
    """Connected vehicles and one RSU at an occluded intersection; see the module docstring."""

    metadata = {"name": "d2p_v2x_intersection_v0", "render_modes": ["rgb_array"], "render_fps": 5,
                "is_parallelizable": True}

    def __init__(self, config: EnvConfig | None = None, channel: ChannelConfig | None = None,
                 follower: FollowerConfig | None = None) -> None:
        self.config = config or EnvConfig()
        self.channel_config = channel or ChannelConfig()
        self.follower_config = follower or FollowerConfig.default()
        self.render_mode = self.config.render_mode
        n = self.config.n_vehicles
        self.vehicle_agents = [f"vehicle_{i}" for i in range(n)]
        self.rsu_agent = "rsu_0"
        self.possible_agents = [*self.vehicle_agents, self.rsu_agent]
        self.agents: list[str] = []
        self._observation_spaces = {a: vehicle_observation_space() for a in self.vehicle_agents}
        self._observation_spaces[self.rsu_agent] = rsu_observation_space()
        self._action_spaces = {a: vehicle_action_space() for a in self.vehicle_agents}
        self._action_spaces[self.rsu_agent] = rsu_action_space()
        self.world = V2XWorld(config={"simulation_frequency": self.config.simulation_frequency,
                                      "duration": self.config.duration})
        self.buildings = (corner_buildings(self.config.building_setback, self.config.building_size)
                          if self.config.buildings else [])
        self.static_map = StaticMap.from_road(self.world.road.network, self.buildings)
        self.rasterizer = Rasterizer(self.static_map, S.EGO_GRID, S.RSU_GRID, n_rays=self.config.n_rays,
                                     vru_margin=self.config.vru_margin)
        self._lanes = [lane for to in self.world.road.network.graph.values() for ls in to.values() for lane in ls]
        self._seed_rng = np.random.default_rng()
        self.frames_per_step = self.config.simulation_frequency // 5
        self.timings: dict[str, float] = {}  # [s] accumulated per stage of step(), see _timed

    @contextmanager
    def _timed(self, stage: str):
        """Accumulate wall time of a stage (read by ``d2p-rl bench env``; ~1 us overhead)."""
        t0 = time.perf_counter()
        yield
        self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - t0

    # --- PettingZoo API ------------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> gspaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> gspaces.Space:
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed_rng = np.random.default_rng(seed)
        episode_seed = int(self._seed_rng.integers(2**31 - 1))
        self.episode_seed = episode_seed
        streams = np.random.SeedSequence(episode_seed).spawn(4)
        scenario_rng, self._traffic_rng, channel_rng = (np.random.default_rng(s) for s in streams[:3])
        world_seed = int(np.random.default_rng(streams[3]).integers(2**31 - 1))
        name = self.config.scenario
        if name == "any":
            name = str(scenario_rng.choice(list(SCENARIOS)))
        self.scenario = SCENARIOS[name](scenario_rng, self.config.n_vehicles)
        self.step_count = 0
        self.world.reset_world(world_seed)
        self._spawn_scenario(self.scenario)
        rsu_shape = (len(S.RSU_CHANNELS), *S.RSU_GRID.shape)
        self.channel = V2XChannel(self.channel_config, self.vehicle_agents, rsu_shape, S.T_HIST,
                                  S.RSU_MASK_GRID, channel_rng)
        self.rsu_history: deque = deque(maxlen=S.T_HIST)
        self.agents = list(self.possible_agents)
        self._finished: dict[str, bool] = {}
        self._perceive(np.ones((S.RSU_MASK_GRID, S.RSU_MASK_GRID), np.float32), first=True)
        return self._observe(), self._infos()

    def step(self, actions: dict[str, Any]):
        live = [a for a in self.vehicle_agents if a in self.agents]
        plans = {a: self._check_vehicle_action(a, actions.get(a)) for a in live}
        mask = self._check_rsu_action(actions.get(self.rsu_agent))
        for a in live:
            v = self.vehicles[a]
            v.plan = plans[a]
            if self.config.intent == "plan":
                v.plan_world = np.vstack([v.ego.position, frame_to_world(plans[a], pose_of(v.ego))])
            v.follower.set_plan(plans[a], pose_of(v.ego))
        with self._timed("simulation"):
            self._simulate(live)
        self.step_count += 1
        with self._timed("scoring"):
            self._score(live)
        truncated_now = self.step_count * S.POLICY_DT >= self.config.duration - 1e-9
        self._perceive(mask)
        rewards = self._rewards(live)
        terminations = {a: False for a in self.agents}
        truncations = {a: False for a in self.agents}
        for a in live:
            v = self.vehicles[a]
            if v.score.done:
                terminations[a] = True
            elif truncated_now:
                v.score.timeout()
                truncations[a] = True
        all_done = all(self.vehicles[a].score.done for a in self.vehicle_agents)
        if self.rsu_agent in self.agents and all_done:
            if any(truncations.values()):
                truncations[self.rsu_agent] = True
            else:
                terminations[self.rsu_agent] = True
        observations = self._observe()
        infos = self._infos()
        for a in list(self.agents):
            if terminations[a] or truncations[a]:
                self.agents.remove(a)
                if a in self.vehicles:
                    self.world.release(self.vehicles[a].ego)
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from d2p_rl.envs.render import draw_scene

        return draw_scene(self)

    def close(self) -> None:
        self.agents = []

    # --- action checks -------------------------------------------------------------------------------------
    def _check_vehicle_action(self, agent: str, action: Any) -> np.ndarray:
        if action is None:
            raise ValueError(f"missing action for live agent '{agent}'; expected waypoints of shape "
                             f"({S.T_FUTURE}, 2)")
        try:
            wps = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action for '{agent}' is not numeric: {type(action).__name__}") from None
        if wps.shape != (S.T_FUTURE, 2):
            raise ValueError(f"action for '{agent}' has shape {wps.shape}; expected ({S.T_FUTURE}, 2) waypoints")
        if not np.all(np.isfinite(wps)):
            raise ValueError(f"action for '{agent}' contains NaN or inf")
        if np.any(np.abs(wps) > WAYPOINT_LIMIT):
            raise ValueError(f"action for '{agent}' has a waypoint beyond +-{WAYPOINT_LIMIT} m "
                             f"(max |value| {np.abs(wps).max():.1f})")
        return wps

    def _check_rsu_action(self, action: Any) -> np.ndarray:
        G = S.RSU_MASK_GRID
        if action is None:  # the scripted default: send everything
            return np.ones((G, G), np.float32)
        try:
            mask = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action for '{self.rsu_agent}' is not numeric") from None
        if mask.shape != (G, G):
            raise ValueError(f"action for '{self.rsu_agent}' has shape {mask.shape}; expected ({G}, {G})")
        if not np.all(np.isfinite(mask)) or mask.min() < 0.0 or mask.max() > 1.0:
            raise ValueError(f"action for '{self.rsu_agent}' must be finite and within [0, 1]")
        return mask

    # --- template hooks ------------------------------------------------------------------------------------
    def _spawn_scenario(self, spec: ScenarioSpec) -> None:
        """Place the connected vehicles, the challengers and the initial background traffic."""
        world, cfg = self.world, self.config
        net = world.road.network
        self.vehicles: dict[str, _Vehicle] = {}
        for name, e in zip(self.vehicle_agents, spec.egos):
            route = build_route(net, e.approach, exit_for(e.approach, e.maneuver), e.longitudinal,
                                cfg.route_exit_length)
            ego = world.add_ego(route, e.speed)
            score = RouteScore(route.polyline, route.cumlen, cfg.blocked_time, cfg.blocked_speed,
                               cfg.route_deviation)
            follower = WaypointFollower(self.follower_config, world.sim_dt)
            band = self.rasterizer.prepare_route(route.polyline,
                                                 value=route_value(net, route.junction_lane, cfg.route_priority))
            self.vehicles[name] = _Vehicle(name, ego, route, band, score, follower, deque(maxlen=S.T_HIST),
                                           deque(maxlen=S.T_HIST))
        for car in spec.parked:
            world.add_parked(car.position, car.heading)
        self._pending_cars = sorted(spec.cars, key=lambda c: c.time)
        self._pending_vrus = sorted(spec.vrus, key=lambda v: v.time) if cfg.vrus else []
        n_init = int(round(spec.initial_traffic * cfg.traffic_scale))
        egos = [v.ego for v in self.vehicles.values()]
        for s in np.linspace(0, 80, n_init) if n_init else []:
            a, b = (int(x) for x in self._traffic_rng.choice(4, size=2, replace=False))
            car = world.add_background(a, b, float(s + 5.0 + self._traffic_rng.normal()),
                                       float(8.0 + self._traffic_rng.normal()))
            if car is not None and any(np.linalg.norm(car.position - e.position) < 20 for e in egos):
                world.remove(car)
        self._spawn_due()

    def _spawn_due(self) -> None:
        t = self.world.time
        while self._pending_cars and self._pending_cars[0].time <= t + 1e-9:
            c = self._pending_cars.pop(0)
            self.world.add_background(c.approach, c.exit, c.longitudinal, c.speed, min_gap=8.0)
        while self._pending_vrus and self._pending_vrus[0].time <= t + 1e-9:
            v = self._pending_vrus.pop(0)
            self.world.add_vru(v.kind, v.path, v.speed, v.s0)

    def _simulate(self, live: list[str]) -> None:
        """Track the plans at simulation frequency; resolve collisions; spawn scheduled traffic."""
        for _ in range(self.frames_per_step):
            for a in live:
                v = self.vehicles[a]
                if not v.ego.crashed:
                    action = v.follower.control(pose_of(v.ego), v.ego.speed)
                    v.accel = action["acceleration"]
                    v.ego.act(action)
            self.world.sim_step()
            self._detect_collisions(live)
            self._spawn_due()
        self.world.housekeeping(self.config.remove_crashed_after)
        p = self.scenario.spawn_rate * self.config.traffic_scale * S.POLICY_DT
        if self._traffic_rng.random() < p:
            a, b = (int(x) for x in self._traffic_rng.choice(4, size=2, replace=False))
            self.world.add_background(a, b, float(5.0 + self._traffic_rng.normal()),
                                      float(8.0 + self._traffic_rng.normal()))

    def _detect_collisions(self, live: list[str]) -> None:
        for a in live:
            v = self.vehicles[a]
            if v.score.done:
                continue
            ego = v.ego
            if not ego.crashed and self._hits_building(ego):
                ego.crashed = True
                v.score.collide("static", ego.speed)
            elif ego.crashed:
                partner = self._collision_partner(ego)
                kind = "vru" if isinstance(partner, VulnerableRoadUser) else "vehicle"
                v.score.collide(kind, ego.speed, connected=isinstance(partner, EgoVehicle))

    def _hits_building(self, ego: EgoVehicle) -> bool:
        if not self.buildings:
            return False
        poly = ego.polygon()[:4]
        for b in self.buildings:
            lo, hi = b.min(axis=0), b.max(axis=0)
            if np.any(np.all((poly >= lo) & (poly <= hi), axis=1)):
                return True
        return False

    def _collision_partner(self, ego: EgoVehicle):
        """The crashed road user nearest to ``ego``'s footprint (highway-env marks both parties of a
        collision as crashed but does not record who hit whom); None when there is none."""
        others = [o for o in self.world.road.vehicles if o is not ego and o.crashed]
        if not others:
            return None
        corners = ego.polygon()[:4]

        def gap(o) -> float:  # [m] between the two footprints (0 when they overlap), from corners and centres
            return min(float(box_distance(np.vstack([corners, ego.position]), o).min()),
                       float(box_distance(np.vstack([o.polygon()[:4], o.position]), ego).min()))
        return min(others, key=gap)

    def _offroad(self, ego: EgoVehicle) -> bool:
        pos = ego.position
        margin = self.config.offroad_margin
        for lane in self._lanes:
            s, lat = lane.local_coordinates(pos)
            if abs(lat) <= lane.width_at(s) / 2 + margin and -1.0 <= s <= lane.length + 1.0:
                return False
        return True

    def _score(self, live: list[str]) -> None:
        for a in live:
            v = self.vehicles[a]
            v.score.update(v.ego.position, v.ego.speed, S.POLICY_DT, self._offroad(v.ego))

    def _objects(self) -> tuple[Objects, list]:
        vs = self.world.road.vehicles
        if not vs:
            return Objects.empty(), vs
        is_vru = np.array([isinstance(o, VulnerableRoadUser) for o in vs])
        objects = Objects(
            xy=np.array([o.position for o in vs], dtype=np.float64),
            heading=np.array([o.heading for o in vs], dtype=np.float64),
            length=np.array([o.LENGTH for o in vs], dtype=np.float64),
            width=np.array([o.WIDTH for o in vs], dtype=np.float64),
            velocity=np.array([o.velocity for o in vs], dtype=np.float64),
            is_vru=is_vru,
            occludes=~is_vru,
        )
        return objects, vs

    def _perceive(self, mask: np.ndarray, first: bool = False) -> None:
        """Render every view of this step, broadcast the RSU frame and deliver it over the link."""
        with self._timed("rasterisation"):
            objects, vs = self._objects()
            index = {id(o): i for i, o in enumerate(vs)}
            live = [a for a in self.vehicle_agents if a in self.agents]
            names, drawn = self._intent_layers(live)
            rsu_frame = self.rasterizer.rsu_view(RSU_POSE, objects, drawn.max(axis=0) if names else None)
            frames = {a: self.rasterizer.ego_view(pose_of(self.vehicles[a].ego), objects,
                                                  index.get(id(self.vehicles[a].ego)),
                                                  self.vehicles[a].route_raster) for a in live}
            copies = self._own_copies(rsu_frame, names, drawn)
        for _ in range(S.T_HIST if first else 1):
            self.rsu_history.append(rsu_frame)
            for a in live:
                self.vehicles[a].history.append(frames[a])
                self.vehicles[a].poses.append(pose_of(self.vehicles[a].ego))
        with self._timed("channel"):
            self.channel.broadcast(self.step_count, rsu_frame, mask, copies)
            for a in live:
                distance = float(np.linalg.norm(self.vehicles[a].ego.position - np.array(RSU_POSE[:2])))
                self.channel.deliver(self.step_count, a, distance)

    def _intent(self, v: _Vehicle) -> np.ndarray | None:
        """The world polyline vehicle ``v`` reports (``env.intent``): from where it is along its route, or from where
        it planned (a step ago) through its plan's waypoints; None before its first plan."""
        cfg = self.config
        if cfg.intent == "plan":
            return v.plan_world
        s = v.score.progress + np.linspace(0.0, cfg.intent_horizon, S.T_FUTURE + 1)  # (T_FUTURE + 1,) [m]
        return np.vstack([v.ego.position, v.route.points_at(s)[1:]])

    def _intent_layers(self, live: list[str]) -> tuple[list[str], np.ndarray]:
        """The live, uncrashed vehicles that report an intent (``env.intent``; none for "none") and their bands
        ``(N, H, W)`` on the RSU grid, each dimmed as the vehicle's route band (by ``route_raster.value / 255``): with
        ``env.route_priority`` > 0 a vehicle sees the right of way of the others' routes as of its own."""
        if self.config.intent == "none":
            return [], np.zeros((0, *S.RSU_GRID.shape), np.uint8)
        intents = {a: self._intent(self.vehicles[a]) for a in live if not self.vehicles[a].ego.crashed}
        names = [a for a, p in intents.items() if p is not None]
        drawn = self.rasterizer.intent_layers(RSU_POSE, [intents[a] for a in names], 0.5 * self.config.intent_width,
                                              [self.vehicles[a].route_raster.value / ON for a in names])
        return names, drawn

    def _own_copies(self, rsu_frame: np.ndarray, names: list[str], drawn: np.ndarray) -> dict[str, np.ndarray]:
        """Each reporting vehicle's copy of ``rsu_frame`` (which shows every band: the RSU's own view), its
        ``intents`` layer drawn without its own band (a planner reading back its previous plan would learn to
        copy it); the others receive the frame itself."""
        layer = S.RSU_CHANNELS.index("intents")
        copies = {}
        for i, a in enumerate(names):
            copies[a] = rsu_frame.copy()
            others = np.delete(drawn, i, axis=0)  # (N - 1, H, W)
            copies[a][layer] = others.max(axis=0) if len(others) else 0
        return copies

    def _observe(self) -> dict[str, dict[str, np.ndarray]]:
        obs = {}
        for a in self.agents:
            if a == self.rsu_agent:
                obs[a] = {"bev": np.stack(self.rsu_history)}
                continue
            v = self.vehicles[a]
            pose = pose_of(v.ego)
            target_world = v.route.point_at(v.score.progress + self.config.target_distance)
            command = v.route.maneuver if v.score.progress < v.route.turn_end else "straight"
            valid = self.channel.valid[a]
            obs[a] = {
                "bev": np.stack(v.history),
                "rsu_bev": self.channel.stacked(a),
                "rsu_pose": self.channel.noisy_pose(relative_pose(RSU_POSE, pose)),
                "past_poses": poses_in_frame(np.stack(v.poses), pose).astype(np.float32),
                "rsu_valid": np.array([valid], np.float32),
                "rsu_age": np.array([self.channel.age * valid], np.float32),
                "target": world_to_frame(target_world, pose).astype(np.float32),
                "command": np.eye(len(S.COMMANDS), dtype=np.float32)[S.COMMANDS.index(command)],
                "speed": np.array([v.ego.speed], np.float32),
            }
        return obs

    def _rewards(self, live: list[str]) -> dict[str, float]:
        w = self.config.reward
        rewards = {}
        for a in live:
            v = self.vehicles[a]
            ds = v.score.ds
            r = (ds - v.prev_ds) / 100.0
            v.prev_ds = ds
            r += w.speed * max(v.ego.speed, 0.0) / 10.0
            r += w.comfort * abs(v.accel) / self.follower_config.max_brake
            r += w.collision * float(v.score.status == "crashed" and not self._finished.get(a, False))
            self._finished[a] = v.score.done
            rewards[a] = float(r)
        if self.rsu_agent in self.agents:
            mean = float(np.mean([rewards[a] for a in live])) if live else 0.0
            rewards[self.rsu_agent] = mean - w.bandwidth * self.channel.last_comm_rate
        return rewards

    def _vehicle_info(self, a: str) -> dict[str, float]:
        v = self.vehicles[a]
        sc = v.score
        return {
            "ds": sc.ds, "rc": sc.rc, "is": sc.infraction_score,
            "collisions_vehicle": float(sc.count("collision_vehicle")),
            "collisions_vru": float(sc.count("collision_vru")),
            "collisions_static": float(sc.count("collision_static")),
            "collisions_passive": float(sc.passive_collisions),
            "collisions_connected": float(sc.connected_collisions),
            "offroad": float(sc.count("offroad")),
            "comm_rate": self.channel.last_comm_rate * self.channel.valid[a],
            "comm_bytes": float(self.channel.received_bytes[a]),
            "speed": float(v.ego.speed), "progress": sc.progress, "route_length": sc.length,
            "distance": sc.distance_driven, "status": float(STATUS[sc.status]),
            "time": self.step_count * S.POLICY_DT,
        }

    def _infos(self) -> dict[str, dict[str, float]]:
        per_vehicle = {a: self._vehicle_info(a) for a in self.vehicle_agents}
        infos = {a: per_vehicle[a] for a in self.agents if a in per_vehicle}
        if self.rsu_agent in self.agents:
            rows = list(per_vehicle.values())
            rsu = {k: float(np.mean([r[k] for r in rows])) for k in INFO_KEYS}
            for k in COUNT_KEYS:
                rsu[k] = float(sum(r[k] for r in rows))
            rsu["comm_rate"] = self.channel.last_comm_rate
            rsu["comm_bytes"] = float(self.channel.last_nbytes)
            rsu["status"] = float(all(self.vehicles[a].score.done for a in self.vehicle_agents))
            rsu["time"] = self.step_count * S.POLICY_DT
            infos[self.rsu_agent] = rsu
        return infos


def parallel_env(channel: ChannelConfig | dict | None = None, **config: Any) -> V2XParallelEnv:
    """Build the env from env-config keywords (e.g. ``n_vehicles=3``) and an optional ``channel``."""
    env_cfg = merge_config(EnvConfig, config, origin="parallel_env")
    if isinstance(channel, ChannelConfig):
        chan_cfg = channel
    else:
        chan_cfg = merge_config(ChannelConfig, channel or {}, origin="parallel_env(channel=...)")
    return V2XParallelEnv(env_cfg, chan_cfg)
