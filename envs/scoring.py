"""Route scoring under CARLA leaderboard 1.0 rules (DESIGN section 3).

Per route: RC = percentage of the route length driven; IS = product of the penalties of every
infraction (pedestrian/cyclist collision 0.50, vehicle collision 0.60, static collision or leaving the
road 0.65); DS = RC x IS. Route deviation, being blocked and the time limit end a route. A benchmark's
DS, RC and IS are the means over routes of each, not mean RC x mean IS.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

PENALTIES = {"collision_vru": 0.50, "collision_vehicle": 0.60, "collision_static": 0.65, "offroad": 0.65}
# Why a route ended; 0 while it runs. Numeric so that infos stay flat and stackable.
STATUS = {"running": 0, "arrived": 1, "crashed": 2, "blocked": 3, "deviated": 4, "timeout": 5}


def driving_score(rc: float, infraction_score: float) -> float:
    """DS = RC x IS (RC in percent, IS in [0, 1])."""
    return rc * infraction_score


def infraction_score(infractions: Sequence[str]) -> float:
    """IS: the product of the penalty of every infraction."""
    return float(np.prod([PENALTIES[k] for k in infractions])) if infractions else 1.0


def aggregate(routes: Sequence[dict]) -> dict[str, float]:
    """Leaderboard aggregation: the mean over routes of DS, RC and IS separately."""
    if not routes:
        return {"ds": 0.0, "rc": 0.0, "is": 0.0}
    return {k: float(np.mean([r[k] for r in routes])) for k in ("ds", "rc", "is")}


def project_on_polyline(poly: np.ndarray, cum: np.ndarray, point: np.ndarray, lo: int = 0,
                        hi: int | None = None) -> tuple[float, float, int]:
    """Arclength, distance and segment index of the closest point of ``poly[lo:hi]`` to ``point``."""
    hi = len(poly) - 1 if hi is None else min(hi, len(poly) - 1)
    a, b = poly[lo:hi], poly[lo + 1:hi + 1]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    proj = a + t[:, None] * ab
    d = np.linalg.norm(proj - point, axis=1)
    i = int(np.argmin(d))
    seg = np.linalg.norm(ab[i])
    return float(cum[lo + i] + t[i] * seg), float(d[i]), lo + i


@dataclass
class RouteScore:
    """Running score of one vehicle's route."""

    polyline: np.ndarray
    cumlen: np.ndarray
    blocked_time: float  # [s]
    blocked_speed: float  # [m/s]
    route_deviation: float  # [m]
    progress: float = 0.0  # [m] furthest arclength reached
    position_s: float = 0.0  # [m] arclength of the vehicle's current projection on the route
    distance_driven: float = 0.0  # [m]
    time_s: float = 0.0  # [s] time driven until the route ended (arrival, crash, blockage, deviation, time limit)
    infractions: list[str] = field(default_factory=list)
    status: str = "running"
    passive_collisions: int = 0  # collisions suffered while (nearly) standing still
    connected_collisions: int = 0  # vehicle collisions whose partner is another connected vehicle
    _segment: int = 0
    _still_for: float = 0.0
    _offroad: bool = False

    @property
    def length(self) -> float:
        return float(self.cumlen[-1])

    @property
    def rc(self) -> float:
        return 100.0 * min(1.0, self.progress / self.length)

    @property
    def infraction_score(self) -> float:
        return infraction_score(self.infractions)

    @property
    def ds(self) -> float:
        return driving_score(self.rc, self.infraction_score)

    @property
    def mean_speed(self) -> float:
        """[m/s] distance driven over time driven; 0 before the first step."""
        return self.distance_driven / self.time_s if self.time_s > 0 else 0.0

    @property
    def done(self) -> bool:
        return self.status != "running"

    def count(self, kind: str) -> int:
        return sum(1 for k in self.infractions if k == kind)

    def update(self, position: np.ndarray, speed: float, dt: float, offroad: bool) -> float:
        """Advance along the route; returns the lateral distance to it [m]. Ends the route on arrival,
        deviation or blockage."""
        if self.done:
            return 0.0
        window = 40  # segments searched around the last match: routes never jump that far in one step
        s, dist, self._segment = project_on_polyline(self.polyline, self.cumlen, np.asarray(position),
                                                     max(0, self._segment - 4), self._segment + window)
        self.position_s = s
        self.distance_driven += max(0.0, speed) * dt
        self.time_s += dt
        gained = s - self.progress
        if gained > 0:
            self.progress = s
        self._still_for = self._still_for + dt if (speed < self.blocked_speed and gained <= 1e-3) else 0.0
        if offroad and not self._offroad:
            self.infractions.append("offroad")
        self._offroad = offroad
        if self.progress >= self.length - 0.5:
            self.progress = self.length
            self.status = "arrived"
        elif dist > self.route_deviation:
            self.status = "deviated"
        elif self._still_for >= self.blocked_time:
            self.status = "blocked"
        return dist

    def collide(self, kind: str, speed: float, connected: bool = False) -> None:
        """Record a collision (``vehicle``, ``vru`` or ``static``; ``connected``: the other party is a connected
        vehicle too, a diagnostic of how planners interact); a crash ends the route."""
        if self.done:
            return
        self.infractions.append(f"collision_{kind}")
        if speed < 0.5:
            self.passive_collisions += 1
        if connected:
            self.connected_collisions += 1
        self.status = "crashed"

    def timeout(self) -> None:
        if not self.done:
            self.status = "timeout"
