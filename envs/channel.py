"""The V2X link from the RSU to each connected vehicle (DESIGN section 3).

Each policy step the RSU broadcasts its current raster, masked by its transmit mask (G x G cells; a
cell >= 0.5 is sent, others arrive as zeros). A vehicle receives the message captured ``latency``
steps earlier, unless it is dropped (independently per vehicle and message with ``packet_loss``) or the
vehicle is farther than ``comm_range``. The pose of the RSU in the ego frame, as the vehicle believes
it, carries Gaussian noise: ``pose_noise`` m on x and y and ``pose_noise`` degrees on yaw (CoDriving's
noise levels). Bytes are counted as the uint8 payload of the transmitted cells. A broadcast may give some
receivers their own copy of the frame (the env's ``intents`` layer leaves out the receiver's own intent); every
copy is masked alike and counted once.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from d2p_rl.envs.config import ChannelConfig


@dataclass
class Message:
    step: int
    frame: np.ndarray  # uint8 (C, H, W), untransmitted cells zeroed
    nbytes: int
    copies: dict[str, np.ndarray] = field(default_factory=dict)  # receiver -> its own frame, masked alike


def apply_transmit_mask(frame: np.ndarray, mask: np.ndarray, threshold: float = 0.5) -> tuple[np.ndarray, int]:
    """Zero the cells of ``frame`` (C, H, W) whose mask value (G, G) is below ``threshold``.

    Returns the transmitted frame and the number of cells sent.
    """
    C, H, W = frame.shape
    G = mask.shape[0]
    sent = np.asarray(mask) >= threshold  # (G, G)
    pixel_mask = np.repeat(np.repeat(sent, H // G, axis=0), W // G, axis=1)  # (H, W)
    return frame * pixel_mask[None].astype(frame.dtype), int(sent.sum())


class V2XChannel:
    """Latency buffer, per-receiver loss, range and pose noise; one instance per episode."""

    def __init__(self, cfg: ChannelConfig, receivers: list[str], frame_shape: tuple[int, int, int],
                 history: int, mask_grid: int, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.receivers = receivers
        self.frame_shape = frame_shape
        self.mask_grid = mask_grid
        self.rng = rng
        C, H, W = frame_shape
        if H % mask_grid or W % mask_grid:
            raise ValueError(f"RSU raster {H}x{W} is not divisible by the transmit mask grid {mask_grid}")
        self.cell_bytes = C * (H // mask_grid) * (W // mask_grid)  # uint8 payload per cell
        self._buffer: deque[Message] = deque(maxlen=cfg.latency_steps + 1)
        self._zeros = np.zeros(frame_shape, dtype=np.uint8)
        self.history = {r: deque([self._zeros] * history, maxlen=history) for r in receivers}
        self.valid = dict.fromkeys(receivers, 0.0)
        self.received_bytes = dict.fromkeys(receivers, 0)
        self.total_bytes = 0
        self.last_nbytes = 0
        self.last_comm_rate = 0.0

    def broadcast(self, step: int, frame: np.ndarray, mask: np.ndarray,
                  copies: Mapping[str, np.ndarray] | None = None) -> int:
        """The RSU sends ``frame`` (C, H, W) under ``mask`` (G, G), ``copies[r]`` instead of it to receiver ``r``;
        returns the bytes sent."""
        sent_frame, n_cells = apply_transmit_mask(frame, mask)
        sent_copies = {r: apply_transmit_mask(f, mask)[0] for r, f in (copies or {}).items()}
        nbytes = n_cells * self.cell_bytes
        self._buffer.append(Message(step, sent_frame, nbytes, sent_copies))
        self.total_bytes += nbytes
        self.last_nbytes = nbytes
        self.last_comm_rate = n_cells / self.mask_grid**2
        return nbytes

    def deliver(self, step: int, receiver: str, distance: float) -> None:
        """Deliver to ``receiver`` whatever reaches it at ``step`` and push it into its history."""
        wanted = step - self.cfg.latency_steps
        msg = self._buffer[0] if self._buffer and self._buffer[0].step == wanted else None
        lost = self.rng.random() < self.cfg.packet_loss  # drawn every step: same stream whatever happens
        ok = msg is not None and msg.nbytes > 0 and not lost and distance <= self.cfg.comm_range
        self.history[receiver].append(msg.copies.get(receiver, msg.frame) if ok else self._zeros)
        self.valid[receiver] = 1.0 if ok else 0.0
        self.received_bytes[receiver] = msg.nbytes if ok else 0

    def noisy_pose(self, true_pose: np.ndarray) -> np.ndarray:
        """``true_pose`` (x, y, yaw) plus N(0, pose_noise) on x, y [m] and yaw [deg]."""
        std = self.cfg.pose_noise
        noise = self.rng.normal(0.0, 1.0, size=3) * np.array([std, std, math.radians(std)])
        return (np.asarray(true_pose, dtype=np.float64) + noise).astype(np.float32)

    def stacked(self, receiver: str) -> np.ndarray:
        """The receiver's last ``history`` delivered frames, oldest first: (T, C, H, W) uint8."""
        return np.stack(self.history[receiver])

    @property
    def age(self) -> float:
        """[s] age of a frame at delivery."""
        return self.cfg.latency_ms / 1000.0
