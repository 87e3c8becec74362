"""Bird's-eye-view rasteriser with line-of-sight occlusion (DESIGN section 3).

The env renders one raster per agent per policy step: an ego-centred view for every connected vehicle
(``spaces.EGO_CHANNELS`` on ``spaces.EGO_GRID``) and an intersection-centred view for the roadside unit
(``spaces.RSU_CHANNELS`` on ``spaces.RSU_GRID``). Everything here is vectorised numpy, organised so that
per-view work is a handful of array operations over the view's pixels:

* Static layers (drivable area, painted lane lines, building footprints) are rasterised **once per map**
  into a world-aligned raster at ``world_res`` metres per cell; a view samples it by nearest neighbour
  at the world coordinates of its pixel centres. Lane lines are drawn about one *view* pixel wide so
  that nearest-neighbour sampling never breaks them, hence one line raster per view grid.
* A route is rasterised once into its own world raster (:meth:`Rasterizer.prepare_route`) and sampled
  the same way; routes are fixed per episode.
* Visibility is ray casting from the sensor (the pose's position, the frame origin) with ``n_rays``
  rays at the centres of equal angular bins over 360 degrees, against building edges and, for vehicle
  views, the box edges of the other objects that occlude. A pixel is visible when its distance to the
  sensor is below the first hit distance of the ray of its angular bin. Each pixel's bin and distance
  are fixed per grid (the sensor sits at a fixed pixel position of the grid) and precomputed.
  An occluding object does not hide its own footprint: a pixel inside object ``j``'s box is visible when
  no occluder *other than* ``j`` blocks it, so the seen side of a car is drawn as the whole car.
  Pixels inside buildings are never visible, and a sensor inside a building sees nothing. An occluder
  whose box contains the sensor (a collision) is ignored rather than blacking out the view.
* Objects (vehicles, VRUs) are oriented boxes filled where the pixel centre lies inside the box (plus
  the pixel containing the box centre, so that objects smaller than a pixel never vanish), drawn only
  where the visibility layer is set, the ego itself excluded; where objects overlap the later one wins.
  ``vx`` / ``vy`` carry the object's velocity in the view frame's axes (x forward, y left) with the
  encoding of :func:`encode_velocity`, 128 where no object is drawn.

Typical use: build one :class:`Rasterizer` per map (the map is the same for every episode), call
:meth:`Rasterizer.prepare_route` once per vehicle per episode, then per step one
:meth:`Rasterizer.ego_view` per vehicle and one :meth:`Rasterizer.rsu_view`.

Frames and pixel conventions are those of :mod:`d2p_rl.geometry`: frame x forward, y to the visual
left, row 0 the far-ahead edge, column 0 the left edge. Binary layers are 0 / 255.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from d2p_rl import spaces
from d2p_rl.geometry import (
    RasterGrid,
    frame_to_world,
    heading_to_frame_yaw,
    vector_to_frame,
    world_to_frame,
    wrap_angle,
)

if TYPE_CHECKING:
    from highway_env.road.road import RoadNetwork

__all__ = [
    "ON",
    "VELOCITY_ZERO",
    "Objects",
    "Pose",
    "Rasterizer",
    "RouteRaster",
    "StaticMap",
    "band_values",
    "decode_velocity",
    "encode_velocity",
]

Pose = tuple[float, float, float] | np.ndarray
"""A world pose ``(x, y, heading)``: highway-env metres and heading [rad]."""

ON = 255  # value of a set pixel in a binary layer
VELOCITY_ZERO = spaces.VELOCITY_CODE_ZERO  # code of 0 m/s in a velocity layer (and of every pixel without an object)

_DRIVABLE = np.uint8(1)  # bits of the per-grid static code raster
_LANE_LINE = np.uint8(2)
_BUILDING = np.uint8(4)


def encode_velocity(v: np.ndarray | float) -> np.ndarray:
    """Encode velocities [m/s] as ``uint8`` codes ``round(128 + v * 127 / VELOCITY_SCALE)``.

    Codes saturate at 1 and 255 (``+-spaces.VELOCITY_SCALE``), so the encoding is symmetric around 128;
    one code step is ``VELOCITY_SCALE / 127`` m/s.
    """
    per_mps = spaces.VELOCITY_CODE_RANGE / spaces.VELOCITY_SCALE  # codes per m/s
    code = np.rint(VELOCITY_ZERO + np.asarray(v, dtype=np.float64) * per_mps)
    return np.clip(code, 1, 255).astype(np.uint8)


def decode_velocity(code: np.ndarray | int) -> np.ndarray:
    """Inverse of :func:`encode_velocity` (exact up to one quantisation step, inside the range)."""
    return (np.asarray(code, dtype=np.float64) - VELOCITY_ZERO) * (spaces.VELOCITY_SCALE / spaces.VELOCITY_CODE_RANGE)


# ----------------------------------------------------------------------------------------------------------
# Scene description


GIVE_WAY_OFFSETS = (0.4, 1.6)  # [m] before the end of a minor approach lane: a double line across it


def band_values(points: np.ndarray, polyline: np.ndarray, half_width: float) -> np.ndarray:
    """uint8 ``(P,)``: for each of ``points`` ``(P, 2)``, how soon ``polyline`` ``(K, 2)`` (vertices evenly
    spaced in time or distance) comes within ``half_width`` of it: ``spaces.INTENT_NEAR`` at its first point falling
    linearly to ``spaces.INTENT_FAR`` at its last, the earliest such point's value; 0 where it never does."""
    p = np.asarray(polyline, dtype=np.float64).reshape(-1, 2)
    if len(p) == 1:
        p = np.concatenate([p, p])
    a, d = p[:-1], p[1:] - p[:-1]  # (M, 2) segment starts and directions
    rel = points[:, None, :] - a[None]  # (P, M, 2)
    dd = np.maximum((d * d).sum(axis=1), 1e-12)  # (M,)
    u = np.clip((rel * d[None]).sum(axis=2) / dd, 0.0, 1.0)  # (P, M) position along each segment
    dist2 = ((rel - u[..., None] * d[None]) ** 2).sum(axis=2)  # (P, M)
    tau = (np.arange(len(a))[None] + u) / len(a)  # (P, M) 0 at the start, 1 at the end
    value = spaces.INTENT_NEAR - (spaces.INTENT_NEAR - spaces.INTENT_FAR) * tau
    value = np.where(dist2 <= half_width * half_width, value, 0.0).max(axis=1)  # (P,)
    return np.rint(value).astype(np.uint8)


def give_way_lines(network: RoadNetwork) -> list[np.ndarray]:
    """Give-way markings: a double line across the end of every approach lane with less than the highest
    approach priority (highway-env's intersection: lanes ``o<c> -> ir<c>``, the vertical roads).

    Right of way is part of any real map (stop / give-way lines, signs); without it a planner cannot tell a
    major from a minor road in an ego-centred raster, since the four arms look alike after rotation, yet the
    expert and highway-env's traffic yield by it.
    """
    approaches = [lane for _from, tos in network.graph.items() for _to, lanes in tos.items()
                  if _to.startswith("ir") for lane in lanes]
    if not approaches:
        return []
    top = max(lane.priority for lane in approaches)
    out = []
    for lane in approaches:
        if lane.priority >= top:
            continue
        for back in GIVE_WAY_OFFSETS:
            s = lane.length - back
            half = 0.5 * lane.width_at(s)
            out.append(np.array([lane.position(s, -half), lane.position(s, half)], dtype=np.float64))
    return out


def route_value(network: RoadNetwork, junction_lane: tuple, weight: float) -> int:
    """The pixel value of a route band whose junction lane is ``junction_lane``: ``ON`` scaled towards
    ``ON * (p + 1) / (p_max + 1)`` by ``weight`` (``env.route_priority``), ``p`` the lane's priority and ``p_max``
    the highest priority of a junction lane of ``network`` (lanes from ``ir<c>``).

    Why: who yields is decided by the junction lane's priority (highway-env's regulation and the expert both
    use it: major before minor road, a left turn after the oncoming traffic of its road), and the raster shows
    only half of it: the give-way lines say major or minor road, not that a left turn yields. Lane priorities
    are part of any lane-level map (OpenDRIVE junction priorities, Lanelet2 right-of-way rules), and the route
    band is the map's answer to "where do I go": drawing its value from the priority tells the planner its
    right of way without telling it anything about the other road users. With ``weight`` 0 every route is
    drawn at ``ON``, as before session 40."""
    ranks = [lane.priority for _from, tos in network.graph.items() if _from.startswith("ir")
             for lanes in tos.values() for lane in lanes]
    p_max = max(ranks) if ranks else 0
    p = network.get_lane(junction_lane).priority
    return int(round(ON * (1.0 - weight * (1.0 - (p + 1) / (p_max + 1)))))


@dataclass
class StaticMap:
    """Everything that does not move, in world (highway-env) coordinates.

    ``lanes[i]`` is the centre polyline ``(K_i, 2)`` of lane ``i`` and ``lane_widths[i]`` its width [m];
    the drivable area is the union of the bands of half a lane width around the centrelines.
    ``lane_lines`` are the polylines of the painted lines (the lane borders highway-env draws, striped or
    continuous; stripes are drawn as continuous lines; plus the give-way lines of :func:`give_way_lines`).
    ``buildings`` are simple polygons ``(P, 2)`` (any winding, not closed: the last vertex connects to the
    first); they block every line of sight.
    """

    lanes: list[np.ndarray]
    lane_widths: list[float]
    lane_lines: list[np.ndarray]
    buildings: list[np.ndarray]

    def __post_init__(self) -> None:
        self.lanes = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in self.lanes]
        self.lane_widths = [float(w) for w in self.lane_widths]
        self.lane_lines = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in self.lane_lines]
        self.buildings = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in self.buildings]
        if len(self.lanes) != len(self.lane_widths):
            raise ValueError(f"{len(self.lanes)} lanes but {len(self.lane_widths)} lane widths")
        for b in self.buildings:
            if len(b) < 3:
                raise ValueError(f"a building needs at least 3 vertices, got {len(b)}")

    @classmethod
    def from_road(cls, network: RoadNetwork, buildings: Sequence[np.ndarray], step: float = 0.5) -> StaticMap:
        """Sample every lane of a highway-env ``RoadNetwork`` every ``step`` metres.

        Centrelines come from ``lane.position(s, 0)``; a painted line is added for every lane side whose
        ``line_types`` entry is striped, continuous or continuous-line, at lateral offset
        ``(side - 0.5) * width`` (highway-env's ``LaneGraphics`` convention). ``lane_widths`` holds each
        lane's width at its start.
        """
        from highway_env.road.lane import LineType

        painted = (LineType.STRIPED, LineType.CONTINUOUS, LineType.CONTINUOUS_LINE)
        lanes: list[np.ndarray] = []
        widths: list[float] = []
        lines: list[np.ndarray] = []
        for _from, tos in network.graph.items():
            for _to, lane_list in tos.items():
                for lane in lane_list:
                    n = max(2, int(math.ceil(lane.length / step)) + 1)
                    s = np.linspace(0.0, lane.length, n)
                    lanes.append(np.array([lane.position(si, 0.0) for si in s], dtype=np.float64))
                    widths.append(float(lane.width_at(0.0)))
                    for side, kind in enumerate(lane.line_types or ()):
                        if kind in painted:
                            lines.append(
                                np.array(
                                    [lane.position(si, (side - 0.5) * lane.width_at(si)) for si in s],
                                    dtype=np.float64,
                                )
                            )
        lines += give_way_lines(network)
        return cls(lanes=lanes, lane_widths=widths, lane_lines=lines, buildings=list(buildings))

    def extent(self) -> tuple[float, float, float, float]:
        """World bounding box ``(x_min, y_min, x_max, y_max)`` of lanes (with their half widths), lines
        and buildings; ``(0, 0, 0, 0)`` for an empty map."""
        pts = [p for p in self.lanes + self.lane_lines + self.buildings if len(p)]
        if not pts:
            return 0.0, 0.0, 0.0, 0.0
        allp = np.concatenate(pts)
        pad = 0.5 * max(self.lane_widths, default=0.0)
        lo, hi = allp.min(axis=0) - pad, allp.max(axis=0) + pad
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


@dataclass
class Objects:
    """Moving things at one instant, in world coordinates; ``N`` objects, one row each.

    ``is_vru`` marks pedestrians and cyclists (drawn in the ``vrus`` channel, else ``vehicles``);
    ``occludes`` marks objects that block the line of sight of vehicle-mounted sensors (vehicles yes,
    VRUs no). The RSU, mounted high, is blocked by buildings only.
    """

    xy: np.ndarray  # (N, 2) centre [m]
    heading: np.ndarray  # (N,) world heading [rad]
    length: np.ndarray  # (N,) [m]
    width: np.ndarray  # (N,) [m]
    velocity: np.ndarray  # (N, 2) world velocity [m/s]
    is_vru: np.ndarray  # (N,) bool
    occludes: np.ndarray  # (N,) bool

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, dtype=np.float64).reshape(-1, 2)
        n = len(self.xy)
        self.heading = np.asarray(self.heading, dtype=np.float64).reshape(n)
        self.length = np.asarray(self.length, dtype=np.float64).reshape(n)
        self.width = np.asarray(self.width, dtype=np.float64).reshape(n)
        self.velocity = np.asarray(self.velocity, dtype=np.float64).reshape(n, 2)
        self.is_vru = np.asarray(self.is_vru, dtype=bool).reshape(n)
        self.occludes = np.asarray(self.occludes, dtype=bool).reshape(n)

    def __len__(self) -> int:
        return len(self.xy)

    @classmethod
    def empty(cls) -> Objects:
        """No objects."""
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z, z, np.zeros((0, 2)), z.astype(bool), z.astype(bool))


# ----------------------------------------------------------------------------------------------------------
# World rasters


@dataclass(frozen=True)
class _WorldWindow:
    """A world-aligned raster window: cell ``(i, j)`` covers ``x0 + [i, i+1) * res``, ``y0 + [j, j+1) * res``.

    Rasters on a window keep their border ring of cells empty (:func:`_clear_border`) so that lookups can
    clip indices into it instead of masking.
    """

    x0: float
    y0: float
    res: float
    nx: int
    ny: int

    @classmethod
    def around(cls, lo: np.ndarray, hi: np.ndarray, res: float, margin: float) -> _WorldWindow:
        """The window covering the box ``[lo, hi]`` plus ``margin`` metres and one empty cell each side."""
        x0 = float(lo[0]) - margin - res
        y0 = float(lo[1]) - margin - res
        nx = int(math.ceil((float(hi[0]) + margin + res - x0) / res)) + 1
        ny = int(math.ceil((float(hi[1]) + margin + res - y0) / res)) + 1
        return cls(x0, y0, res, nx, ny)


def _clear_border(raster: np.ndarray) -> np.ndarray:
    """Empty the outermost ring of cells of a 2-D raster in place (out-of-window lookups land there)."""
    raster[[0, -1], :] = 0
    raster[:, [0, -1]] = 0
    return raster


def _merge_collinear(p: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Drop interior vertices lying on the segment between their neighbours (within ``tol`` metres).

    A straight lane sampled every half metre becomes one segment, which makes band rasterisation much
    cheaper; with the tiny tolerance the band is unchanged for straight runs and curves keep every vertex.
    """
    if len(p) < 3:
        return p
    a, mid, b = p[:-2], p[1:-1], p[2:]
    d, w = b - a, mid - a
    length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    off = np.abs(d[:, 0] * w[:, 1] - d[:, 1] * w[:, 0]) / length
    along = (d * w).sum(axis=1) / length
    keep = ~((off <= tol) & (along > 0.0) & (along < length))
    return np.concatenate([p[:1], mid[keep], p[-1:]])


def _segments(
    polylines: Sequence[np.ndarray], half_widths: Sequence[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All segments of the polylines (collinear runs merged): starts, ends ``(M, 2)`` and each segment's
    half width ``(M,)``. A one-point polyline becomes a zero-length segment (a disc)."""
    starts, ends, hws = [], [], []
    for line, hw in zip(polylines, half_widths):
        p = _merge_collinear(np.asarray(line, dtype=np.float64).reshape(-1, 2))
        if len(p) == 0:
            continue
        if len(p) == 1:
            p = np.concatenate([p, p])
        starts.append(p[:-1])
        ends.append(p[1:])
        hws.append(np.full(len(p) - 1, float(hw)))
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(starts), np.concatenate(ends), np.concatenate(hws)


def _rasterise_bands(window: _WorldWindow, polylines: Sequence[np.ndarray], half_widths: Sequence[float]) -> np.ndarray:
    """Bool raster ``(nx, ny)`` of the cells whose centre lies within ``half_widths[i]`` of polyline ``i``.

    Exact and linear in the number of covered cell columns: each segment's band is a capsule (a
    rectangle plus two end discs), whose intersection with the vertical line through a column of cell
    centres is one interval, computed in closed form; the runs of cells in the intervals are then set
    with one ragged ``repeat`` (cost ~ covered cells, merged collinear runs overlap only at their ends).
    """
    nx, ny, res = window.nx, window.ny, window.res
    a, b, r = _segments(polylines, half_widths)
    if not len(a):
        return np.zeros((nx, ny), dtype=bool)
    # Columns i whose centre x = x0 + (i + 0.5) res lies in the capsule's x-range, one row per column.
    xlo = np.minimum(a[:, 0], b[:, 0]) - r
    xhi = np.maximum(a[:, 0], b[:, 0]) + r
    i0 = np.maximum(np.ceil((xlo - window.x0) / res - 0.5), 0).astype(np.intp)
    i1 = np.minimum(np.floor((xhi - window.x0) / res - 0.5), nx - 1).astype(np.intp)
    count = np.maximum(i1 - i0 + 1, 0)
    seg = np.repeat(np.arange(len(a)), count)
    col = i0[seg] + np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    X = window.x0 + (col + 0.5) * res
    ax, ay, bx, by, rr = a[seg, 0], a[seg, 1], b[seg, 0], b[seg, 1], r[seg]
    lo = np.full(len(seg), np.inf)
    hi = np.full(len(seg), -np.inf)
    for cx, cy in ((ax, ay), (bx, by)):  # end discs
        h2 = rr * rr - (X - cx) ** 2
        ok = h2 >= 0.0
        h = np.sqrt(np.where(ok, h2, 0.0))
        lo = np.where(ok, np.minimum(lo, cy - h), lo)
        hi = np.where(ok, np.maximum(hi, cy + h), hi)
    dx, dy = bx - ax, by - ay
    length = np.hypot(dx, dy)
    inv = np.where(length > 0.0, 1.0 / np.maximum(length, 1e-300), 0.0)
    nxr, nyr = -dy * inv * rr, dx * inv * rr  # normal scaled to the half width (0 for a point)
    corners = ((ax + nxr, ay + nyr), (bx + nxr, by + nyr), (bx - nxr, by - nyr), (ax - nxr, ay - nyr))
    for k in range(4):  # rectangle edges crossing the column line
        (px, py), (qx, qy) = corners[k], corners[(k + 1) % 4]
        ex = qx - px
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (X - px) / ex
        ok = (ex != 0.0) & (t >= 0.0) & (t <= 1.0)
        y = py + np.where(ok, t, 0.0) * (qy - py)
        lo = np.where(ok, np.minimum(lo, y), lo)
        hi = np.where(ok, np.maximum(hi, y), hi)
    with np.errstate(invalid="ignore"):
        j0 = np.maximum(np.ceil((lo - window.y0) / res - 0.5), 0)
        j1 = np.minimum(np.floor((hi - window.y0) / res - 0.5), ny - 1)
    ok = np.isfinite(lo) & (j0 <= j1)
    base = col[ok] * ny + j0[ok].astype(np.intp)
    run = (j1[ok] - j0[ok]).astype(np.intp) + 1
    out = np.zeros(nx * ny, dtype=bool)
    out[np.repeat(base - (np.cumsum(run) - run), run) + np.arange(int(run.sum()))] = True
    return out.reshape(nx, ny)


def _rasterise_polygons(window: _WorldWindow, polygons: Sequence[np.ndarray]) -> np.ndarray:
    """Bool raster ``(nx, ny)`` of the cells whose centre lies inside any polygon (even-odd rule)."""
    out = np.zeros((window.nx, window.ny), dtype=bool)
    res = window.res
    for poly in polygons:
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        i0 = max(0, int(math.floor((lo[0] - window.x0) / res)))
        i1 = min(window.nx, int(math.ceil((hi[0] - window.x0) / res)) + 1)
        j0 = max(0, int(math.floor((lo[1] - window.y0) / res)))
        j1 = min(window.ny, int(math.ceil((hi[1] - window.y0) / res)) + 1)
        if i0 >= i1 or j0 >= j1:
            continue
        cx = (window.x0 + (np.arange(i0, i1) + 0.5) * res)[:, None]
        cy = (window.y0 + (np.arange(j0, j1) + 0.5) * res)[None, :]
        inside = np.zeros((i1 - i0, j1 - j0), dtype=bool)
        for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0)):
            if y1 == y2:
                continue
            crosses = (y1 > cy) != (y2 > cy)
            x_at = x1 + (cy - y1) * ((x2 - x1) / (y2 - y1))
            inside ^= crosses & (cx < x_at)
        out[i0:i1, j0:j1] |= inside
    return out


@dataclass(frozen=True, eq=False)
class RouteRaster:
    """A route band rasterised once on the world lattice of one :class:`Rasterizer`.

    Build it with :meth:`Rasterizer.prepare_route` once per episode and pass it to every
    :meth:`Rasterizer.ego_view`: a view then samples it at its pixel centres by nearest neighbour (one
    gather). ``values`` is the flat ``uint8`` (0 / ``value``) raster of ``window``, whose cells are those of
    the owner's static raster shifted by ``shift`` cells (``lattice`` identifies the owner's lattice).
    """

    window: _WorldWindow
    shift: tuple[int, int]
    lattice: tuple[float, float, float]
    values: np.ndarray
    route: np.ndarray  # (K, 2) the world polyline it was built from
    width: float  # [m] band width
    value: int = ON  # the band's pixel value (route_value: the route's right of way with env.route_priority)


# ----------------------------------------------------------------------------------------------------------
# Per-grid tables


@dataclass(frozen=True, eq=False)
class _GridTables:
    """Everything about a view grid that does not depend on the pose or the objects."""

    grid: RasterGrid
    shape: tuple[int, int]  # (H, W), cached: RasterGrid computes it on every access
    cell_offsets: np.ndarray  # (P, 2) frame coordinates of the pixel centres / world_res, row-major
    dist: np.ndarray  # (P,) distance of each pixel centre to the sensor (the frame origin) [m]
    bin: np.ndarray  # (P,) angular bin of each pixel centre, 0..n_rays-1
    max_range: float  # [m] farthest pixel centre; occluders beyond it are irrelevant
    static_code: np.ndarray  # flat uint8 world raster of _DRIVABLE | _LANE_LINE | _BUILDING bits


@dataclass(frozen=True, eq=False)
class _Scene:
    """One view's visibility and the object pixels to draw (flat pixel indices and object ids)."""

    cells: np.ndarray  # (P, 2) continuous world-lattice cell coordinates of the pixel centres
    static: np.ndarray  # (P,) uint8 static code sampled at the pixels
    visible: np.ndarray  # (P,) bool
    pix: np.ndarray  # (Q,) flat pixel index of each drawn object pixel
    obj: np.ndarray  # (Q,) index into Objects of the object drawn there


@dataclass(frozen=True, eq=False)
class _FrameObjects:
    """Objects expressed in a view frame (centre, forward unit vector, half extents)."""

    centre: np.ndarray  # (N, 2)
    fx: np.ndarray  # (N,) forward x; the object's left is (-fy, fx)
    fy: np.ndarray  # (N,)
    hl: np.ndarray  # (N,) half length
    hw: np.ndarray  # (N,) half width
    half_diag: np.ndarray  # (N,)


@dataclass(frozen=True, eq=False)
class _RayHits:
    """First-hit distances per ray: buildings, and the nearest / second-nearest occluding object."""

    building: np.ndarray  # (R,)
    first_id: np.ndarray | None  # (R,) occluder slot of the nearest object hit (None: no occluders)
    first: np.ndarray | None  # (R,)
    second: np.ndarray | None  # (R,)

    @property
    def all(self) -> np.ndarray:
        """First hit over every occluder."""
        return self.building if self.first is None else np.minimum(self.building, self.first)


# ----------------------------------------------------------------------------------------------------------
# Rasterizer


class Rasterizer:
    """Renders ego and RSU views of one static map (see the module docstring for the semantics).

    Build one per map (static layers cost a few ms once); every view after that is pure per-pixel work.
    ``world_res`` [m] is the cell size of the world-aligned static rasters; it should be a fraction of
    the finest view resolution. ``route_width`` [m] is the width of the route band (default: the median
    lane width of the map, or 4 m). Tables for grids other than ``ego_grid`` / ``rsu_grid`` (e.g. for
    :meth:`visibility`) are built on first use and cached.
    """

    def __init__(
        self,
        static: StaticMap,
        ego_grid: RasterGrid = spaces.EGO_GRID,
        rsu_grid: RasterGrid = spaces.RSU_GRID,
        n_rays: int = 360,
        world_res: float = 0.25,
        route_width: float | None = None,
        vru_margin: float = 0.0,
    ) -> None:
        if n_rays < 1:
            raise ValueError(f"n_rays must be positive, got {n_rays}")
        if vru_margin < 0.0:
            raise ValueError(f"vru_margin must be >= 0 [m], got {vru_margin}")
        self.vru_margin = float(vru_margin)
        self.static = static
        self.ego_grid = ego_grid
        self.rsu_grid = rsu_grid
        self.n_rays = int(n_rays)
        self.world_res = float(world_res)
        if route_width is None:
            route_width = float(np.median(static.lane_widths)) if static.lane_widths else 4.0
        self.route_width = float(route_width)
        angles = -np.pi + (np.arange(self.n_rays) + 0.5) * (2.0 * np.pi / self.n_rays)
        self._ray_dx, self._ray_dy = np.cos(angles), np.sin(angles)  # ray k at the centre of bin k
        self._ray_index = np.arange(self.n_rays)
        self._corner_l = np.array([1.0, -1.0, -1.0, 1.0])  # box corners in object axes, counter-clockwise
        self._corner_w = np.array([1.0, 1.0, -1.0, -1.0])
        self._next_corner = np.array([1, 2, 3, 0])
        self._squares: dict[int, tuple[np.ndarray, np.ndarray]] = {}

        ext = static.extent()
        self._window = _WorldWindow.around(
            np.array(ext[:2]), np.array(ext[2:]), self.world_res, margin=max(ego_grid.res, rsu_grid.res)
        )
        self._lattice = (self._window.x0, self._window.y0, self._window.res)
        drivable = _rasterise_bands(self._window, static.lanes, [0.5 * w for w in static.lane_widths])
        building = _rasterise_polygons(self._window, static.buildings)
        drivable &= ~building
        self._base_code = _clear_border((drivable * _DRIVABLE | building * _BUILDING).astype(np.uint8))
        self._base_code_flat = self._base_code.ravel()
        # Building edges (world) with outward normals, for back-face culling: from outside a simple polygon
        # the first crossing of a ray is always through an edge facing the sensor.
        starts, ends, normals = [], [], []
        for poly in static.buildings:
            nxt = np.roll(poly, -1, axis=0)
            d = nxt - poly
            ccw = float(np.sum(poly[:, 0] * nxt[:, 1] - nxt[:, 0] * poly[:, 1])) > 0.0
            normals.append(np.stack([d[:, 1], -d[:, 0]], axis=1) * (1.0 if ccw else -1.0))
            starts.append(poly)
            ends.append(nxt)
        if static.buildings:
            self._bld_p, self._bld_n = np.concatenate(starts), np.concatenate(normals)
            self._bld_pq = np.stack([self._bld_p, np.concatenate(ends)], axis=1)  # (E, 2, 2) edge end points
        else:
            self._bld_p, self._bld_n, self._bld_pq = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2))
        self._tables: dict[RasterGrid, _GridTables] = {}
        self._route_cache: dict[tuple, RouteRaster] = {}
        self._grid_tables(ego_grid)
        self._grid_tables(rsu_grid)

    # -- static preparation -------------------------------------------------------------------------------

    def _grid_tables(self, grid: RasterGrid) -> _GridTables:
        """The cached per-grid tables (pixel offsets, sensor distance / angular bin, static raster)."""
        tab = self._tables.get(grid)
        if tab is not None:
            return tab
        offsets = grid.cell_centres().reshape(-1, 2)
        dist = np.hypot(offsets[:, 0], offsets[:, 1])
        phi = np.arctan2(offsets[:, 1], offsets[:, 0])
        bins = np.floor((phi + np.pi) * (self.n_rays / (2.0 * np.pi))).astype(np.intp) % self.n_rays
        # Lines about one view pixel wide (plus half a world cell) survive nearest-neighbour sampling.
        half = 0.5 * grid.res + 0.5 * self.world_res
        lines = _rasterise_bands(self._window, self.static.lane_lines, [half] * len(self.static.lane_lines))
        code = self._base_code | _clear_border(lines * _LANE_LINE).astype(np.uint8)
        tab = _GridTables(grid, grid.shape, offsets / self.world_res, dist, bins, float(dist.max()), code.ravel())
        self._tables[grid] = tab
        return tab

    def prepare_route(self, route: np.ndarray, width: float | None = None, value: int = ON) -> RouteRaster:
        """Rasterise a route polyline ``(K, 2)`` (world) once as a band of ``width`` (default
        ``route_width``) and pixel value ``value`` (1-255; :func:`route_value`) on this rasteriser's world
        lattice; pass the handle to every :meth:`ego_view` of the episode. Costs well under a millisecond for a
        200 m route."""
        if not 1 <= int(value) <= ON:
            raise ValueError(f"prepare_route: value={value} is not a pixel value in [1, {ON}]")
        pts = np.asarray(route, dtype=np.float64).reshape(-1, 2)
        w = self.route_width if width is None else float(width)
        win0 = self._window
        if len(pts) == 0:
            return RouteRaster(
                _WorldWindow(win0.x0, win0.y0, win0.res, 1, 1),
                (0, 0),
                self._lattice,
                np.zeros(1, np.uint8),
                pts,
                w,
                int(value),
            )
        loose = _WorldWindow.around(pts.min(axis=0), pts.max(axis=0), win0.res, margin=0.5 * w)
        kx = int(math.floor((loose.x0 - win0.x0) / win0.res))
        ky = int(math.floor((loose.y0 - win0.y0) / win0.res))
        win = _WorldWindow(win0.x0 + kx * win0.res, win0.y0 + ky * win0.res, win0.res, loose.nx + 1, loose.ny + 1)
        band = _rasterise_bands(win, [pts], [0.5 * w])
        _clear_border(band)
        return RouteRaster(win, (kx, ky), self._lattice, band.ravel().astype(np.uint8) * np.uint8(value), pts.copy(), w,
                           int(value))

    def _route_handle(self, route: RouteRaster | np.ndarray) -> RouteRaster:
        """A handle for ``route``: itself, or a cached raster of an array keyed by its *content*
        (shape and bytes, so a reused ``id`` can never alias); the cache keeps the 32 newest routes."""
        if isinstance(route, RouteRaster):
            if route.lattice != self._lattice:
                raise ValueError("this RouteRaster was prepared by a Rasterizer with another world lattice")
            return route
        arr = np.ascontiguousarray(route, dtype=np.float64)
        key = (arr.shape, arr.tobytes())
        handle = self._route_cache.get(key)
        if handle is None:
            handle = self.prepare_route(arr)
            if len(self._route_cache) >= 32:
                self._route_cache.pop(next(iter(self._route_cache)))
            self._route_cache[key] = handle
        return handle

    # -- per view -----------------------------------------------------------------------------------------

    @staticmethod
    def _lookup(values: np.ndarray, cells: np.ndarray, shift: tuple[int, int], nx: int, ny: int) -> np.ndarray:
        """Nearest-neighbour sample of a flat world raster (border ring empty) at continuous cell coords."""
        ix = np.minimum(np.maximum(cells[:, 0] - shift[0], 0.0), nx - 1).astype(np.intp)
        iy = np.minimum(np.maximum(cells[:, 1] - shift[1], 0.0), ny - 1).astype(np.intp)
        ix *= ny
        ix += iy
        return values[ix]

    def _frame_objects(self, pose: Pose, objects: Objects) -> _FrameObjects:
        """Centres, orientations and half extents of the objects in the frame of ``pose``."""
        yaw = np.asarray(heading_to_frame_yaw(objects.heading, float(pose[2])), dtype=np.float64)
        hl, hw = 0.5 * objects.length, 0.5 * objects.width
        return _FrameObjects(world_to_frame(objects.xy, pose), np.cos(yaw), np.sin(yaw), hl, hw, np.hypot(hl, hw))

    def _cast(self, pose: Pose, tab: _GridTables, fo: _FrameObjects, occ: np.ndarray) -> _RayHits:
        """Cast the rays from the sensor (frame origin) against the building edges and the boxes ``occ``.

        Only edges facing the sensor are tested (from outside a simple polygon the first crossing of a ray
        always enters through such an edge), each only against the rays within its angular span.
        """
        front = np.einsum("ij,ij->i", np.asarray(pose[:2], dtype=np.float64) - self._bld_p, self._bld_n) > 0.0
        pq = world_to_frame(self._bld_pq[front], pose)  # (E, 2, 2)
        bp, be = pq[:, 0], pq[:, 1] - pq[:, 0]
        nb, m = len(bp), len(occ)
        row = np.zeros(nb, np.intp)  # hit table row of each edge: 0 buildings, 1 + slot for occluder slot
        if m:
            # Box corners counter-clockwise in the frame; an edge faces the origin when cross(p, e) < 0.
            c, ux, uy = fo.centre[occ], fo.fx[occ, None], fo.fy[occ, None]
            lx = fo.hl[occ, None] * self._corner_l
            ly = fo.hw[occ, None] * self._corner_w
            corners = np.stack([c[:, 0:1] + lx * ux - ly * uy, c[:, 1:2] + lx * uy + ly * ux], axis=-1)
            edges = corners[:, self._next_corner] - corners
            facing = corners[..., 0] * edges[..., 1] - corners[..., 1] * edges[..., 0] < 0.0
            bp = np.concatenate([bp, corners[facing]])
            be = np.concatenate([be, edges[facing]])
            row = np.concatenate([row, 1 + np.nonzero(facing)[0]])
        table = np.full((1 + m, self.n_rays), np.inf)
        if len(bp):
            # Only the rays whose angle lies within an edge's angular span can hit it (a ragged list of
            # (edge, ray) pairs, a few hundred in a typical scene instead of edges x rays).
            step = 2.0 * np.pi / self.n_rays
            a0 = np.arctan2(bp[:, 1], bp[:, 0])
            span = np.asarray(wrap_angle(np.arctan2(bp[:, 1] + be[:, 1], bp[:, 0] + be[:, 0]) - a0))
            lo = np.where(span >= 0.0, a0, a0 + span) + np.pi
            k0 = np.ceil(lo / step - 0.5).astype(np.intp)
            k1 = np.floor((lo + np.abs(span)) / step - 0.5).astype(np.intp)
            count = np.maximum(k1 - k0 + 1, 0)
            edge = np.repeat(np.arange(len(bp)), count)
            ray = (k0[edge] + np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)) % self.n_rays
            # Ray along d from the origin meets p + t e at distance s: s d - t e = p.
            dx, dy = self._ray_dx[ray], self._ray_dy[ray]
            px, py, ex, ey = bp[edge, 0], bp[edge, 1], be[edge, 0], be[edge, 1]
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / (dx * ey - dy * ex)
                dist = (px * ey - py * ex) * inv
                t = (px * dy - py * dx) * inv
            ok = (t >= -1e-9) & (t <= 1.0 + 1e-9) & (dist > 0.0)
            np.minimum.at(table, (row[edge[ok]], ray[ok]), dist[ok])
        if not m:
            return _RayHits(table[0], None, None, None)
        # Nearest and second-nearest object per ray, so that the first hit with any one occluder left out
        # is known without an (m, R) array per occluder.
        per_obj = table[1:]
        first_id = per_obj.argmin(axis=0)
        first = per_obj[first_id, self._ray_index]
        per_obj[first_id, self._ray_index] = np.inf
        return _RayHits(table[0], first_id, first, per_obj.min(axis=0))

    def _object_pixels(self, tab: _GridTables, fo: _FrameObjects, draw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat pixel indices and object ids of the pixels of the boxes ``draw``: every pixel whose centre
        lies inside a box, plus the pixel containing each box's centre (so that an object smaller than a
        pixel, e.g. a pedestrian between pixel centres, still shows as one pixel).

        Each object is tested on a fixed square of pixels around its centre (sized by the largest box),
        all objects at once.
        """
        grid = tab.grid
        empty = np.zeros(0, np.intp)
        if not len(draw):
            return empty, empty
        rc = grid.to_pixel(fo.centre[draw])
        rad_px = fo.half_diag[draw] / grid.res + 1.0
        height, width = tab.shape
        on_grid = (rc[:, 0] + rad_px >= 0) & (rc[:, 0] - rad_px < height)
        on_grid &= (rc[:, 1] + rad_px >= 0) & (rc[:, 1] - rad_px < width)
        draw, rc = draw[on_grid], rc[on_grid]
        if not len(draw):
            return empty, empty
        rad = int(math.ceil(fo.half_diag[draw].max() / grid.res)) + 1
        square = self._squares.get(rad)
        if square is None:
            off = np.arange(-rad, rad + 1)
            square = tuple(g.ravel() for g in np.meshgrid(off, off, indexing="ij"))
            self._squares[rad] = square
        rows = np.rint(rc[:, 0]).astype(np.intp)[:, None] + square[0]
        cols = np.rint(rc[:, 1]).astype(np.intp)[:, None] + square[1]
        rx = (grid.x_max - 0.5 * grid.res - fo.centre[draw, 0:1]) - rows * grid.res
        ry = (grid.y_max - 0.5 * grid.res - fo.centre[draw, 1:2]) - cols * grid.res
        fx, fy = fo.fx[draw, None], fo.fy[draw, None]
        inside = np.abs(rx * fx + ry * fy) <= fo.hl[draw, None]
        inside &= np.abs(ry * fx - rx * fy) <= fo.hw[draw, None]
        inside[:, len(square[0]) // 2] = True  # the pixel containing the centre: small VRUs never vanish
        inside &= (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
        k, q = np.nonzero(inside)
        return rows[k, q] * width + cols[k, q], draw[k]

    def _scene(
        self, pose: Pose, tab: _GridTables, objects: Objects, self_index: int | None, use_objects: bool
    ) -> _Scene:
        """Static layers, visibility and drawn object pixels of one view (the core of every public view)."""
        win = self._window
        origin = ((float(pose[0]) - win.x0) / win.res, (float(pose[1]) - win.y0) / win.res, float(pose[2]))
        cells = frame_to_world(tab.cell_offsets, origin)  # pixel centres in world-lattice cell units
        static = self._lookup(tab.static_code, cells, (0, 0), win.nx, win.ny)

        n = len(objects)
        fo = self._frame_objects(pose, objects)
        keep = np.ones(n, dtype=bool)
        if self_index is not None:
            keep[self_index] = False
        keep &= np.hypot(fo.centre[:, 0], fo.centre[:, 1]) - fo.half_diag <= tab.max_range
        if use_objects:
            # Other occluding objects block the view, except one whose box contains the sensor (an
            # overlap is a collision; it would otherwise black out the whole view).
            cx, cy = fo.centre[:, 0], fo.centre[:, 1]
            around_sensor = (np.abs(cx * fo.fx + cy * fo.fy) <= fo.hl) & (np.abs(cy * fo.fx - cx * fo.fy) <= fo.hw)
            occ = np.flatnonzero(keep & objects.occludes & ~around_sensor)
        else:
            occ = np.zeros(0, np.intp)
        hits = self._cast(pose, tab, fo, occ)
        visible = tab.dist < hits.all[tab.bin]
        sensor_cell = np.array([origin[:2]])
        if self._lookup(self._base_code_flat, sensor_cell, (0, 0), win.nx, win.ny)[0] & _BUILDING:
            visible[:] = False  # a sensor inside a building sees nothing (its walls are culled from inside)

        pix, obj = self._object_pixels(tab, fo, np.flatnonzero(keep))
        if hits.first is not None and len(pix):
            # An occluder does not hide its own footprint: a pixel inside occluder j is visible when no
            # other occluder (nor a building) blocks it; OR over the occluders containing the pixel.
            slot = np.full(n, -1, np.intp)
            slot[occ] = np.arange(len(occ))
            own = slot[obj]
            sel = own >= 0
            op, own = pix[sel], own[sel]
            b = tab.bin[op]
            others = np.where(hits.first_id[b] == own, hits.second[b], hits.first[b])
            seen = tab.dist[op] < np.minimum(others, hits.building[b])
            visible[op] = False
            visible[op[seen]] = True
        visible &= (static & _BUILDING) == 0
        if len(pix):
            shown = visible[pix]
            pix, obj = pix[shown], obj[shown]
        if self.vru_margin > 0.0 and len(pix):
            pix, obj = self._inflate_vrus(tab, fo, objects, visible, pix, obj)
        return _Scene(cells, static, visible, pix, obj)

    def _inflate_vrus(
        self,
        tab: _GridTables,
        fo: _FrameObjects,
        objects: Objects,
        visible: np.ndarray,
        pix: np.ndarray,
        obj: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Redraw each shown cyclist and pedestrian with its box grown by ``vru_margin`` on every side.

        A pedestrian is 0.6 m across: one pixel of the 1 m RSU raster, the one cue the RSU alone has on the
        ghost routes (results, session 33). Only VRUs already shown (a pixel of their true box visible) are
        grown, and only into visible pixels, so the margin makes a seen VRU larger but never reveals a
        hidden one.
        """
        seen = np.unique(obj[objects.is_vru[obj]])
        if not len(seen):
            return pix, obj
        m = self.vru_margin
        hl, hw = fo.hl.copy(), fo.hw.copy()
        hl[seen] += m
        hw[seen] += m
        grown = _FrameObjects(fo.centre, fo.fx, fo.fy, hl, hw, np.hypot(hl, hw))
        gpix, gobj = self._object_pixels(tab, grown, seen)
        keep = visible[gpix]
        rest = ~objects.is_vru[obj]
        return np.concatenate([pix[rest], gpix[keep]]), np.concatenate([obj[rest], gobj[keep]])

    def visibility(
        self,
        pose: Pose,
        grid: RasterGrid,
        objects: Objects,
        self_index: int | None = None,
        use_objects: bool = True,
    ) -> np.ndarray:
        """Bool ``(H, W)`` line-of-sight visibility on ``grid`` in the frame of ``pose``, sensor at the pose.

        Blocked by buildings and, when ``use_objects``, by the boxes of objects with ``occludes`` set
        (except ``self_index``, the sensor's own vehicle); an occluder's own footprint is visible where
        nothing else blocks it. Pixels inside buildings are never visible.
        """
        return self._scene(pose, self._grid_tables(grid), objects, self_index, use_objects).visible.reshape(grid.shape)

    def _paint(
        self,
        channels: Sequence[str],
        tab: _GridTables,
        scene: _Scene,
        pose: Pose,
        objects: Objects,
        route: np.ndarray | None,
        intents: np.ndarray | None = None,
    ) -> np.ndarray:
        """Assemble the uint8 ``(C, H, W)`` raster of ``channels`` from a computed scene; ``route`` and ``intents``
        are given (P,) layers, not perceived (None leaves them empty)."""
        height, width = tab.shape
        out = np.zeros((len(channels), height * width), dtype=np.uint8)
        veh = ~objects.is_vru[scene.obj]
        if len(scene.pix):
            v_code = encode_velocity(vector_to_frame(objects.velocity, float(pose[2])))[scene.obj]
        for i, name in enumerate(channels):
            row = out[i]
            if name == "drivable":
                row[(scene.static & _DRIVABLE) != 0] = ON
            elif name == "lane_lines":
                row[(scene.static & _LANE_LINE) != 0] = ON
            elif name == "route":
                if route is not None:
                    row[:] = route
            elif name == "intents":
                if intents is not None:
                    row[:] = intents.ravel()
            elif name == "vehicles":
                row[scene.pix[veh]] = ON
            elif name == "vrus":
                row[scene.pix[~veh]] = ON
            elif name == "visibility":
                row[scene.visible] = ON
            elif name in ("vx", "vy"):
                row[:] = VELOCITY_ZERO
                if len(scene.pix):
                    row[scene.pix] = v_code[:, 0 if name == "vx" else 1]
            else:
                raise ValueError(f"unknown channel {name!r}")
        return out.reshape(len(channels), height, width)

    def ego_view(
        self,
        pose: Pose,
        objects: Objects,
        self_index: int | None = None,
        route: RouteRaster | np.ndarray | None = None,
    ) -> np.ndarray:
        """uint8 ``(len(EGO_CHANNELS), H, W)`` view on ``ego_grid`` in the frame of ``pose``.

        ``self_index`` is the ego's row in ``objects`` (neither drawn nor occluding), ``None`` if absent.
        ``route`` is a :meth:`prepare_route` handle (preferred: rasterised once per episode) or a world
        polyline ``(K, 2)``, rasterised on first use and cached by content; ``None`` leaves it empty.
        """
        tab = self._tables[self.ego_grid]
        scene = self._scene(pose, tab, objects, self_index, use_objects=True)
        route_px = None
        if route is not None:
            h = self._route_handle(route)
            route_px = self._lookup(h.values, scene.cells, h.shift, h.window.nx, h.window.ny)
        return self._paint(spaces.EGO_CHANNELS, tab, scene, pose, objects, route_px)

    def intent_layers(self, pose: Pose, polylines: Sequence[np.ndarray], half_width: float,
                      scales: Sequence[float] | None = None) -> np.ndarray:
        """uint8 ``(len(polylines), Hr, Wr)``: each of ``polylines`` drawn on ``rsu_grid`` in the frame of ``pose`` (the
        ``intents`` channel is the maximum over the intents a receiver is sent).

        Each is a world polyline ``(K, 2)`` from the vehicle's position (its plan's waypoints, or points along
        its route); a pixel takes the value of :func:`band_values` (how soon the polyline comes within
        ``half_width`` [m] of it), times ``scales[i]`` (0-1, default 1) for polyline ``i``. Only the
        pixels in the polyline's bounding box (grown by ``half_width``) are tested.
        """
        tab = self._tables[self.rsu_grid]
        out = np.zeros((len(polylines), tab.shape[0] * tab.shape[1]), dtype=np.uint8)
        xy = tab.cell_offsets * self.world_res  # (P, 2) pixel centres in the frame
        for i, line in enumerate(polylines):
            p = world_to_frame(np.asarray(line, dtype=np.float64).reshape(-1, 2), pose)  # (K, 2)
            lo, hi = p.min(axis=0) - half_width, p.max(axis=0) + half_width
            near = np.flatnonzero(np.all((xy >= lo) & (xy <= hi), axis=1))
            if len(near):
                values = band_values(xy[near], p, half_width)
                out[i, near] = values if scales is None else np.rint(values * float(scales[i])).astype(np.uint8)
        return out.reshape(len(polylines), *tab.shape)  # (N, H, W)

    def rsu_view(self, pose: Pose, objects: Objects, intents: np.ndarray | None = None) -> np.ndarray:
        """uint8 ``(len(RSU_CHANNELS), Hr, Wr)`` view on ``rsu_grid`` in the frame of ``pose``; the
        mast-mounted sensor's line of sight is blocked by buildings only, so every object is drawn
        where a building does not hide it. ``intents`` ``(Hr, Wr)`` is the relayed ``intents`` layer
        (:meth:`intent_layers`; None leaves it empty)."""
        tab = self._tables[self.rsu_grid]
        scene = self._scene(pose, tab, objects, None, use_objects=False)
        return self._paint(spaces.RSU_CHANNELS, tab, scene, pose, objects, None, intents)
