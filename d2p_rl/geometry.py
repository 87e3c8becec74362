"""Frames and raster grids shared by the env and the planner.

World coordinates are highway-env's: metres, with headings measured from +x towards +y. highway-env
draws +y *down* the screen, so what a viewer sees as "left" of a vehicle heading ``h`` is the world
direction ``(sin h, -cos h)``. Every ego-frame quantity in this project (DESIGN section 3) uses
x forward, y to the visual left, yaw counter-clockwise as seen on screen; the functions below are the
one place that convention is written down.

A :class:`RasterGrid` maps a frame's metric coordinates to pixels: row ``r`` covers
``x = x_max - (r + 0.5) * res`` (forward is up) and column ``c`` covers ``y = y_max - (c + 0.5) * res``
(left is left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def world_to_frame(points: np.ndarray, pose: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """Map world points ``(..., 2)`` into the frame of ``pose = (x, y, heading)`` (world heading).

    Returns ``(..., 2)`` with x forward and y to the visual left.
    """
    px, py, h = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(h), math.sin(h)
    d = np.asarray(points, dtype=np.float64) - np.array([px, py])
    x = d[..., 0] * c + d[..., 1] * s
    y = d[..., 0] * s - d[..., 1] * c
    return np.stack([x, y], axis=-1)


def frame_to_world(points: np.ndarray, pose: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """Inverse of :func:`world_to_frame`."""
    px, py, h = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(h), math.sin(h)
    p = np.asarray(points, dtype=np.float64)
    wx = px + p[..., 0] * c + p[..., 1] * s
    wy = py + p[..., 0] * s - p[..., 1] * c
    return np.stack([wx, wy], axis=-1)


def heading_to_frame_yaw(heading: np.ndarray | float, frame_heading: np.ndarray | float) -> np.ndarray | float:
    """World heading -> yaw in a frame (counter-clockwise on screen, 0 = frame forward)."""
    return wrap_angle(-(np.asarray(heading) - frame_heading))


def relative_pose(target: tuple[float, float, float], frame: tuple[float, float, float]) -> np.ndarray:
    """Pose ``(x, y, yaw)`` of world pose ``target`` expressed in the frame of world pose ``frame``."""
    xy = world_to_frame(np.array(target[:2]), frame)
    return np.array([xy[0], xy[1], float(heading_to_frame_yaw(target[2], frame[2]))])


def poses_in_frame(poses: np.ndarray, frames: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """World poses ``(..., N, 3)`` (x, y, heading) as ``(x, y, yaw)`` in the frame of world pose ``frames``
    ``(..., 3)``: :func:`relative_pose` for many poses and frames at once (a vehicle's past poses in its current
    frame: the ``past_poses`` observation, which the env and the dataset loader both compute here, so bit for bit
    alike; the cosines run on contiguous arrays, which numpy computes alike at every length)."""
    p = np.asarray(poses, dtype=np.float64)
    f = np.asarray(frames, dtype=np.float64)
    h = np.ascontiguousarray(f[..., 2]).reshape(f.shape[:-1])  # (...,)
    c, s = np.cos(h)[..., None], np.sin(h)[..., None]  # (..., 1)
    dx, dy = p[..., 0] - f[..., 0:1], p[..., 1] - f[..., 1:2]  # (..., N)
    yaw = heading_to_frame_yaw(p[..., 2], f[..., 2:3])  # (..., N)
    return np.stack([dx * c + dy * s, dx * s - dy * c, yaw], axis=-1)  # (..., N, 3)


def vector_to_frame(vec: np.ndarray, frame_heading: float) -> np.ndarray:
    """Rotate world vectors ``(..., 2)`` (e.g. velocities) into a frame's axes."""
    c, s = math.cos(frame_heading), math.sin(frame_heading)
    v = np.asarray(vec, dtype=np.float64)
    return np.stack([v[..., 0] * c + v[..., 1] * s, v[..., 0] * s - v[..., 1] * c], axis=-1)


@dataclass(frozen=True)
class RasterGrid:
    """An axis-aligned metric window of a frame, rasterised at ``res`` metres per pixel."""

    x_min: float  # [m] behind
    x_max: float  # [m] ahead
    y_min: float  # [m] right
    y_max: float  # [m] left
    res: float  # [m/px]

    @property
    def height(self) -> int:
        return int(round((self.x_max - self.x_min) / self.res))

    @property
    def width(self) -> int:
        return int(round((self.y_max - self.y_min) / self.res))

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def cell_centres(self) -> np.ndarray:
        """``(H, W, 2)`` frame coordinates (x, y) of every pixel centre."""
        r = np.arange(self.height)
        c = np.arange(self.width)
        x = self.x_max - (r + 0.5) * self.res
        y = self.y_max - (c + 0.5) * self.res
        return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1)

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Frame coordinates ``(..., 2)`` -> continuous ``(row, col)``; pixel centres are integers."""
        xy = np.asarray(xy, dtype=np.float64)
        row = (self.x_max - xy[..., 0]) / self.res - 0.5
        col = (self.y_max - xy[..., 1]) / self.res - 0.5
        return np.stack([row, col], axis=-1)
