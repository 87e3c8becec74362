"""Typed env and V2X-link configuration (DESIGN section 3); units in comments."""

from __future__ import annotations

from dataclasses import dataclass, field

from d2p_rl.config import check_choice, check_range

LATENCY_STEP_MS = 200  # [ms] the link delivers whole policy steps of delay


@dataclass
class ChannelConfig:
    """The simulated V2X link between the RSU and every connected vehicle."""

    latency_ms: int = 0  # [ms] multiple of 200: the vehicle receives the RSU frame captured at t - latency
    packet_loss: float = 0.0  # probability that one message to one vehicle is dropped
    pose_noise: float = 0.0  # std of Gaussian pose noise: [m] on x and y, [deg] on yaw (CoDriving levels)
    comm_range: float = 150.0  # [m] beyond this RSU-vehicle distance nothing is received
    max_latency_ms: int = 1000  # [ms] upper bound accepted for latency_ms (sizes the frame buffer)

    def __post_init__(self) -> None:
        check_range("channel.max_latency_ms", self.max_latency_ms, 0)
        if self.latency_ms % LATENCY_STEP_MS != 0 or not 0 <= self.latency_ms <= self.max_latency_ms:
            allowed = list(range(0, self.max_latency_ms + 1, LATENCY_STEP_MS))
            raise ValueError(f"channel.latency_ms={self.latency_ms} is not allowed; choose one of: {allowed}")
        check_range("channel.packet_loss", self.packet_loss, 0.0, 1.0)
        check_range("channel.pose_noise", self.pose_noise, 0.0)
        check_range("channel.comm_range", self.comm_range, 0.0)

    @property
    def latency_steps(self) -> int:
        return self.latency_ms // LATENCY_STEP_MS


@dataclass
class RewardConfig:
    """Optional shaping terms added to the DS-delta reward, each weighted by the key of its name.

    All default to 0 so that an episode's return is exactly its DS / 100.
    """

    speed: float = 0.0  # per step: speed / speed_limit (encourages progress)
    collision: float = 0.0  # once, when the vehicle collides (add a negative weight to punish)
    comfort: float = 0.0  # per step: |acceleration| / max deceleration (add a negative weight)
    bandwidth: float = 0.0  # RSU only: cost per unit of comm_rate subtracted from the RSU's reward


INTENTS = ("none", "plan", "route")  # env.intent: what the RSU relays of the connected vehicles


@dataclass
class EnvConfig:
    """The V2X intersection: agents, world, timing, scoring and rendering."""

    n_vehicles: int = 3  # connected automated vehicles (vehicle_0 .. vehicle_{N-1}), 1..4
    scenario: str = "occluded_crossing"  # a name in d2p_rl.envs.SCENARIOS, or "any" (one per episode)
    simulation_frequency: int = 15  # [Hz] multiple of the 5 Hz policy frequency
    duration: float = 30.0  # [s] time limit; the episode is truncated after it
    traffic_scale: float = 1.0  # multiplies the scenario's background traffic (0 = none)
    vrus: bool = True  # spawn the scenario's cyclists and pedestrians
    buildings: bool = True  # corner buildings that block line of sight
    building_setback: float = 7.5  # [m] from the intersection axes to the buildings' inner corners
    building_size: float = 32.0  # [m] side of each square corner building
    n_rays: int = 360  # rays of the line-of-sight computation per view
    vru_margin: float = 0.0  # [m] seen cyclists and pedestrians are drawn this much larger on every side (rasters only)
    # [0-1] how much of the route band's value tells the route's right of way at the junction (rasters only): 0
    # draws every route at 255; 1 at 255 * (p + 1) / (p_max + 1), p the priority of its junction lane (highway-env:
    # 3 major road straight or right, 2 major left, 1 minor straight or right, 0 minor left; raster.route_value)
    route_priority: float = 0.0
    # what the connected vehicles report to the RSU every step, which relays it in its frame's `intents` layer
    # (spaces.RSU_CHANNELS; each vehicle's copy without its own): "route" the next `intent_horizon` metres of their
    # routes, "plan" their current 2 s plans, "none" leaves the layer empty (the default: neither helped the imitation
    # recipe at seed 0, results, session 42)
    intent: str = "none"
    intent_horizon: float = 30.0  # [m] of route ahead of the vehicle (intent="route")
    intent_width: float = 2.0  # [m] width of a relayed intent's band (a car's)
    target_distance: float = 10.0  # [m] the target point lies this far ahead along the route
    route_exit_length: float = 30.0  # [m] the route ends this far into the exit lane
    blocked_time: float = 8.0  # [s] no progress for this long ends the route (agent blocked)
    blocked_speed: float = 0.1  # [m/s] below this the vehicle counts as not progressing
    route_deviation: float = 6.0  # [m] lateral distance from the route that ends it (route deviation)
    offroad_margin: float = 0.5  # [m] beyond the drivable half-width the vehicle is off-road
    remove_crashed_after: float = 2.0  # [s] crashed background objects are removed after this time
    reward: RewardConfig = field(default_factory=RewardConfig)
    render_mode: str | None = None  # None or "rgb_array"

    def __post_init__(self) -> None:
        check_range("env.n_vehicles", self.n_vehicles, 1, 4)
        if self.simulation_frequency < 5 or self.simulation_frequency % 5 != 0:
            raise ValueError(
                f"env.simulation_frequency={self.simulation_frequency} is not allowed; use a multiple of 5 Hz"
                " (e.g. 15)"
            )
        check_range("env.duration", self.duration, 0.2)
        check_range("env.traffic_scale", self.traffic_scale, 0.0)
        check_range("env.n_rays", self.n_rays, 8)
        check_range("env.vru_margin", self.vru_margin, 0.0)
        check_range("env.route_priority", self.route_priority, 0.0, 1.0)
        check_choice("env.intent", self.intent, INTENTS)
        check_range("env.intent_horizon", self.intent_horizon, 1.0)
        check_range("env.intent_width", self.intent_width, 0.1)
        check_range("env.target_distance", self.target_distance, 0.5)
        check_range("env.blocked_time", self.blocked_time, 0.2)
        check_range("env.route_deviation", self.route_deviation, 0.5)
        check_choice("env.render_mode", self.render_mode, [None, "rgb_array"])
        from d2p_rl.envs.scenarios import SCENARIOS  # local import: scenarios import this module

        check_choice("env.scenario", self.scenario, [*SCENARIOS, "any"])
