"""Auxiliary road-occupancy head: what the RSU sees, read back out of the road tokens (``PlannerConfig.road_aux``).

The planner's road tokens are the only place the decoder can learn of a road user that the ego's own sensor
does not see (the pedestrian behind a parked car of ``ghost_pedestrian``). Trained on the plan loss alone,
the road stream does not keep such a pedestrian (results, sessions 7 and 11). This head asks the road tokens,
exactly as they enter the decoder, to say which cells of the ego motion grid hold the RSU's current-frame
objects: a linear read-out, so the tokens themselves must carry them (an auxiliary BEV perception loss in the
spirit of TransFuser, Chitta et al. 2022). The target is built from the same observation the planner reads:
the RSU raster's object layers, warped into the ego grid with the observed ``rsu_pose`` (the warp the road
features go through) and max-pooled to the head's cells.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from d2p_rl import spaces
from d2p_rl.model.fusion import rsu_link
from d2p_rl.model.warp import PoseWarp


def occupancy_target(rsu_bev: torch.Tensor, pose: torch.Tensor, index: torch.Tensor, size: tuple[int, int],
                     warp: PoseWarp) -> torch.Tensor:
    """(B, n, h, w) float in {0, 1}: which cells of the ego grid at ``size`` hold a set pixel of the RSU layers
    ``index`` (n,) in the newest RSU frame of ``rsu_bev`` (B, T, C, H, W) uint8, warped with ``pose`` (B, 3)
    (``rsu_pose``) into the ego raster grid (``warp``: nearest) and max-pooled to ``size`` (which must divide
    the ego raster: :class:`RoadOccupancyHead` checks it when built)."""
    B = rsu_bev.shape[0]
    frame = rsu_bev[:, -1].index_select(1, index).float()  # (B, n, H_r, W_r)
    H, W = spaces.EGO_GRID.height, spaces.EGO_GRID.width
    ego = warp(frame, pose.float(), (H, W))  # (B, n, H, W) in the ego raster grid
    h, w = size
    return (F.max_pool2d(ego, (H // h, W // w)) > 0).to(frame.dtype).reshape(B, -1, h, w)  # (B, n, h, w)


class OccupancyReadout(nn.Module):
    """Tokens (B, k, d) -> occupancy logits (B, n, h, w) over ``size`` (h, w) cells of the ego raster: one linear
    read-out of all k tokens together, so the tokens themselves must say where the objects are. The base of the
    road (:class:`RoadOccupancyHead`) and ego (``d2p_rl.model.ego_aux.EgoOccupancyHead``) heads: ``channels`` are
    names in ``channel_names`` (the raster the head's target is built from), kept as the ``index`` buffer;
    ``owner`` names the config field in the error of a size that does not divide the ego raster."""

    def __init__(self, channels: Sequence[str], channel_names: Sequence[str], n_tokens: int, d: int,
                 size: tuple[int, int], owner: str) -> None:
        super().__init__()
        H, W = spaces.EGO_GRID.height, spaces.EGO_GRID.width
        if H % size[0] or W % size[1]:
            raise ValueError(f"{owner}: the {size[0]} x {size[1]} ego motion grid must divide the "
                             f"{H} x {W} ego raster; pick ego_encoder / ego_motion strides that do")
        self.size = tuple(size)
        self.n = len(channels)
        self.register_buffer(
            "index", torch.tensor([list(channel_names).index(c) for c in channels], dtype=torch.long),
            persistent=False,
        )
        self.readout = nn.Linear(n_tokens * d, self.n * self.size[0] * self.size[1])

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        B, k, d = tokens.shape
        logits = self.readout(tokens.reshape(B, k * d))  # (B, n*h*w)
        return logits.reshape(B, self.n, *self.size)  # (B, n, h, w)


class RoadOccupancyHead(OccupancyReadout):
    """Road tokens (B, k_r, d) -> occupancy logits (B, n, h, w) of the RSU's objects in the ego grid.

    ``channels``: names in ``spaces.RSU_CHANNELS``; ``size``: the (h, w) cells (the ego motion grid).
    """

    def __init__(self, channels: Sequence[str], n_tokens: int, d: int, size: tuple[int, int]) -> None:
        super().__init__(channels, spaces.RSU_CHANNELS, n_tokens, d, size, "PlannerConfig.road_aux")
        self.warp = PoseWarp(spaces.RSU_GRID, spaces.EGO_GRID, "nearest")

    def target(self, rsu_bev: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """The head's label for a batch: :func:`occupancy_target` of its RSU layers at its cells."""
        return occupancy_target(rsu_bev, pose, self.index, self.size, self.warp)

    def label(self, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(target (B, n, h, w), valid (B,)) of a batch of observations, from the RSU link the road tokens were
        made from (``rsu_link``: the pose zeroed where the message is invalid); the loss and validation use it."""
        valid, pose = rsu_link(obs)
        return self.target(obs["rsu_bev"], pose), valid
