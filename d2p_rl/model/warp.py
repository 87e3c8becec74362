"""Warping road-frame maps into the ego frame from ``rsu_pose`` (affine_grid + grid_sample).

Conventions (``d2p_rl.geometry``): ``rsu_pose = (x, y, yaw)`` is the RSU frame's origin and heading in
the ego frame, x forward, y left, yaw counter-clockwise; a point p_rsu maps to
p_ego = t + R(yaw) p_rsu. In a :class:`~d2p_rl.geometry.RasterGrid`, row r covers
x = x_max - (r + 0.5) res and column c covers y = y_max - (c + 0.5) res. A feature map made by
:func:`~d2p_rl.model.layers.conv_stage` strides spans the same metric window at a coarser res, so the
affine map between normalised coordinates does not depend on the map's resolution.

With ``align_corners=False``, pixel centres sit at normalised u = (2 c + 1) / W - 1 (columns) and
v = (2 r + 1) / H - 1 (rows), so in metres x = x_c - v h_x and y = y_c - u h_y, where (x_c, y_c) is the
grid's centre and (h_x, h_y) its half extents. Cells of the ego grid outside the RSU window read zeros.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from d2p_rl import spaces
from d2p_rl.geometry import RasterGrid


def _normalised_to_metric(grid: RasterGrid) -> torch.Tensor:
    """3x3 matrix: (u, v, 1) normalised grid coordinates -> (x, y, 1) metres in the grid's frame."""
    xc, yc = (grid.x_max + grid.x_min) / 2, (grid.y_max + grid.y_min) / 2
    hx, hy = (grid.x_max - grid.x_min) / 2, (grid.y_max - grid.y_min) / 2
    return torch.tensor([[0.0, -hx, xc], [-hy, 0.0, yc], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _metric_to_normalised(grid: RasterGrid) -> torch.Tensor:
    """Inverse of :func:`_normalised_to_metric`: u = (y_c - y) / h_y, v = (x_c - x) / h_x."""
    xc, yc = (grid.x_max + grid.x_min) / 2, (grid.y_max + grid.y_min) / 2
    hx, hy = (grid.x_max - grid.x_min) / 2, (grid.y_max - grid.y_min) / 2
    return torch.tensor(
        [[0.0, -1.0 / hy, yc / hy], [-1.0 / hx, 0.0, xc / hx], [0.0, 0.0, 1.0]], dtype=torch.float64
    )


def pose_to_theta(pose: torch.Tensor, src: RasterGrid, dst: RasterGrid) -> torch.Tensor:
    """``affine_grid`` matrices (B, 2, 3): dst-grid normalised coords -> src-grid normalised coords.

    pose: (B, 3) the src frame's (x, y, yaw) in the dst frame (for the RSU: ``rsu_pose``).
    """
    B = pose.shape[0]
    p = pose.double()
    c, s = torch.cos(p[:, 2]), torch.sin(p[:, 2])  # (B,)
    tx, ty = p[:, 0], p[:, 1]
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    # dst metres -> src metres: p_src = R(yaw)^T (p_dst - t)
    to_src = torch.stack(
        [
            torch.stack([c, s, -(c * tx + s * ty)], dim=-1),
            torch.stack([-s, c, s * tx - c * ty], dim=-1),
            torch.stack([zero, zero, one], dim=-1),
        ],
        dim=1,
    )  # (B, 3, 3)
    dst_in = _normalised_to_metric(dst).to(p.device)  # (3, 3)
    src_out = _metric_to_normalised(src).to(p.device)  # (3, 3)
    theta = src_out @ to_src @ dst_in  # (B, 3, 3)
    return theta[:, :2].to(pose.dtype).reshape(B, 2, 3)  # (B, 2, 3)


def pose_in_frame(pose: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """(..., 3) the pose of frame A in frame G, from ``pose`` (..., 3) = A's (x, y, yaw) in a frame O and ``frame``
    (..., 3) = G's in O: p_G = R(yaw_G)^T (p_O - t_G). The RSU's pose in the ego frame of an older history frame
    is ``pose_in_frame(rsu_pose, past_poses[:, k])``. The yaw is not wrapped (it is read through cos and sin), so a
    zero ``frame`` returns ``pose`` unchanged, bit for bit."""
    c, s = torch.cos(frame[..., 2]), torch.sin(frame[..., 2])  # (...,)
    dx, dy = pose[..., 0] - frame[..., 0], pose[..., 1] - frame[..., 1]  # (...,)
    return torch.stack([c * dx + s * dy, c * dy - s * dx, pose[..., 2] - frame[..., 2]], dim=-1)  # (..., 3)


def sampling_grid(pose: torch.Tensor, src: RasterGrid, dst: RasterGrid, size: tuple[int, int]) -> torch.Tensor:
    """(B, H, W, 2) ``grid_sample`` grid (``align_corners=False``): for each cell of a ``size`` map spanning the
    dst grid, where it lies in the src map's normalised coordinates, given the (B, 3) poses."""
    return F.affine_grid(pose_to_theta(pose, src, dst), [pose.shape[0], 1, *size], align_corners=False)


class PoseWarp(nn.Module):
    """Resamples src-frame maps (B or 1, C, h, w) into the dst grid (B, C, H, W) given (B, 3) poses.

    A batch of one src map is shared by every pose (one RSU message reused for several vehicles).
    """

    def __init__(self, src: RasterGrid, dst: RasterGrid, mode: str = "bilinear") -> None:
        super().__init__()
        self.src, self.dst, self.mode = src, dst, mode

    def forward(self, x: torch.Tensor, pose: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        B = pose.shape[0]
        Bx, C, h, w = x.shape
        grid = sampling_grid(pose, self.src, self.dst, size)  # (B, H, W, 2)
        x = x.expand(B, C, h, w) if Bx != B else x  # (B, C, h, w): one message shared by all poses
        return F.grid_sample(x, grid, mode=self.mode, padding_mode="zeros", align_corners=False)


def nearest_source_index(pose: torch.Tensor, valid: torch.Tensor, src: RasterGrid, dst: RasterGrid) -> torch.Tensor:
    """(B, H*W) long: for each dst-grid cell, the flat index ``row * w + col`` of the src-grid pixel that
    ``grid_sample(mode="nearest", padding_mode="zeros", align_corners=False)`` reads there, or ``h * w`` where
    it reads the zero padding (outside the src window, or the whole row when ``valid`` is False).

    The same ``affine_grid`` and the same float ops as ATen's CPU kernel (``(g + 1) * size / 2 - 0.5``, rounded
    half to even), so gathering a src map with it gives ``grid_sample``'s nearest warp bit for bit, on any
    dtype: the late merge warps the uint8 RSU object layers this way (``d2p_rl.model.fusion.ObjectMerge``).
    The grid is computed in fp32 under autocast too: in bf16 a 64-pixel coordinate is off by up to a quarter pixel.
    """
    B = pose.shape[0]
    (h, w), (H, W) = src.shape, dst.shape
    with torch.autocast(pose.device.type, enabled=False):
        grid = sampling_grid(pose.float(), src, dst, (H, W))  # (B, H, W, 2)
    col = ((grid[..., 0] + 1) * (w / 2) - 0.5).round()  # (B, H, W) src column, float
    row = ((grid[..., 1] + 1) * (h / 2) - 0.5).round()  # (B, H, W) src row, float
    inside = (col > -1) & (col < w) & (row > -1) & (row < h) & valid.reshape(B, 1, 1)  # (B, H, W)
    index = torch.where(inside, row * w + col, torch.full_like(row, h * w))  # (B, H, W)
    return index.long().reshape(B, H * W)  # (B, H*W)


def latency_shift(layers: torch.Tensor, age: torch.Tensor, n_obj: int, grid: RasterGrid,
                  velocity_scale: float = spaces.VELOCITY_SCALE) -> torch.Tensor:
    """Object layers moved to where their objects are now: every object pixel of an RSU frame received
    ``age`` seconds after it was drawn moves by its own velocity times ``age`` (constant-velocity latency
    compensation, as delay-aware V2X fusion does; CoDriving / V2X-ViT compensate the same delay in features).

    layers: (B, T, n, H, W) uint8, ``n_obj`` object layers (0 / 255) then the (vx, vy) codes
    ``128 + v * 127 / velocity_scale`` [m/s] in the frame's axes (``d2p_rl.spaces``); age: (B,) [s]. Each frame
    of the history moves by the same ``age``: the env's latency is constant over an episode, so every frame was
    captured that long before the ego frame it stands beside (a link with jitter would need one age per frame).
    The pixels of one object share one velocity, so an object moves rigidly by a whole number of pixels;
    where two objects land on one pixel the object layers keep their max and the velocity is the later one's (in
    row-major order of the source pixels), so the result is deterministic. ``age = 0`` returns the layers.
    """
    B, T, n, H, W = layers.shape
    occupied = layers[:, :, :n_obj].amax(2) > spaces.OBJECT_HALF  # (B, T, H, W): x / 255 > 0.5
    b, t, i, j = occupied.nonzero(as_tuple=True)  # (K,) each
    values = layers[b, t, :, i, j]  # (K, n)
    v = values[:, n_obj:].float() - spaces.VELOCITY_CODE_ZERO  # (K, 2) codes
    v = v * (velocity_scale / spaces.VELOCITY_CODE_RANGE)  # (K, 2) [m/s]
    dt = age.float().reshape(B)[b]  # (K,) [s]
    # row = (x_max - x) / res - 0.5 and col = (y_max - y) / res - 0.5: +x is up a row, +y left a column
    i2 = i - torch.round(v[:, 0] * dt / grid.res).long()  # (K,)
    j2 = j - torch.round(v[:, 1] * dt / grid.res).long()  # (K,)
    inside = (i2 >= 0) & (i2 < H) & (j2 >= 0) & (j2 < W)  # (K,): moved out of the window: gone
    out = layers.clone()
    out[b, t, :n_obj, i, j] = 0
    out[b, t, n_obj:, i, j] = spaces.VELOCITY_CODE_ZERO  # v = 0, as on every pixel without an object
    b, t, i2, j2, values = b[inside], t[inside], i2[inside], j2[inside], values[inside]
    flat = ((b * T + t) * H + i2) * W + j2  # (K',) index into (B*T*H*W)
    obj = out[:, :, :n_obj].permute(0, 1, 3, 4, 2).reshape(B * T * H * W, n_obj)  # (B*T*H*W, n_obj) copy
    obj = obj.scatter_reduce(0, flat[:, None].expand(-1, n_obj), values[:, :n_obj], reduce="amax")  # (B*T*H*W, n_obj)
    out[:, :, :n_obj] = obj.reshape(B, T, H, W, n_obj).permute(0, 1, 4, 2, 3)  # (B, T, n_obj, H, W)
    flat, order = torch.sort(flat, stable=True)  # (K',): a velocity pixel written twice would be a race
    last = torch.ones_like(flat, dtype=torch.bool)  # (K',)
    last[:-1] = flat[1:] != flat[:-1]  # the last object (in nonzero order) landing on a pixel gives its velocity
    pick = order[last]  # (K'',) one source per target pixel
    out[b[pick], t[pick], n_obj:, i2[pick], j2[pick]] = values[pick, n_obj:]
    return out
