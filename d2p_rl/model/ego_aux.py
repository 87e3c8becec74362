"""Auxiliary ego-occupancy head: where the ego stream's input shows objects, read back out of the ego tokens
(``PlannerConfig.ego_aux``).

Whether the imitation-trained planner's plan reacts to a pedestrian in its own raster at all is decided by its
weight init during behaviour cloning: at 2 of 5 seeds it hardly moves when every pedestrian is erased (results,
session 37). The tokenizer pools the 4 x 4 cells of its map by attention that starts uniform, so a pedestrian
(a few pixels of one 6 m cell) reaches the tokens diluted, and the plan loss alone need not pull it out. This
head asks the ego tokens, exactly as they enter the decoder, to say which cells of the ego motion grid hold the
objects of its channels in the newest frame of the ego stream's input (for the late-merging fusions, the raster
with the RSU's objects drawn in, so the label is what the tokens were made from): a linear read-out, trained
beside the plan loss (an auxiliary BEV perception loss, as TransFuser, Chitta et al. 2022).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from d2p_rl import spaces
from d2p_rl.model.road_aux import OccupancyReadout


def ego_occupancy_target(frame: torch.Tensor, index: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, n, h, w) float in {0, 1}: which of the ``size`` cells hold a set pixel (> 0.5) of the layers ``index``
    (n,) of ``frame`` (B, C, H, W) float, an ego-grid raster frame; ``size`` must divide (H, W)."""
    B, C, H, W = frame.shape
    layers = frame.index_select(1, index).float()  # (B, n, H, W)
    h, w = size
    return (F.max_pool2d(layers, (H // h, W // w)) > 0.5).to(layers.dtype).reshape(B, -1, h, w)  # (B, n, h, w)


class EgoOccupancyHead(OccupancyReadout):
    """Ego tokens (B, k_e, d) -> occupancy logits (B, n, h, w) of the ego input's objects in the ego grid.

    ``channels``: names in ``spaces.EGO_CHANNELS``; ``size``: the (h, w) cells (the ego motion grid).
    """

    def __init__(self, channels: Sequence[str], n_tokens: int, d: int, size: tuple[int, int]) -> None:
        super().__init__(channels, spaces.EGO_CHANNELS, n_tokens, d, size, "PlannerConfig.ego_aux")

    def target(self, frame: torch.Tensor) -> torch.Tensor:
        """The head's label for a batch: :func:`ego_occupancy_target` of the newest input frame (B, C, H, W)."""
        return ego_occupancy_target(frame, self.index, self.size)
