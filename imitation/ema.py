"""An exponential moving average of the planner's weights (Polyak averaging), for ``d2p-rl imitate``.

Every optimiser step the average moves towards the live weights, ``avg <- avg + (1 - d_t) * (w - avg)``, with the
warmed-up decay ``d_t = min(decay, (1 + t) / (10 + t))`` (``t`` the step count of the training run), so the average
follows the weights closely early on and settles to a window of about ``1 / (1 - decay)`` steps. The average carries
less of the last mini-batches' noise; it is what validation scores, ``best.pt`` stores and the DAgger rounds drive
(``d2p-rl imitate ema=DECAY``, off by default). With the default cosine schedule it validates far better early in
training but drives like the live weights at the end (README, session 13).

Only parameters are averaged; buffers (masks, rotary tables, raster constants) are taken from the live module.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


def ema_decay(step: int, decay: float) -> float:
    """The decay used at step ``step`` (0-based): ``min(decay, (1 + step) / (10 + step))``."""
    return min(decay, (1.0 + step) / (10.0 + step))


class WeightAverage:
    """The average of ``module``'s named parameters (frozen ones included: they simply stay put)."""

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay = decay
        self.names = [n for n, _ in module.named_parameters()]
        self.avg = [p.detach().clone() for _, p in module.named_parameters()]

    @torch.no_grad()
    def update(self, module: nn.Module, step: int) -> None:
        """One step of the average towards ``module``'s current weights (call after ``optimizer.step()``)."""
        live = [p.detach() for p in module.parameters()]
        torch._foreach_lerp_(self.avg, live, 1.0 - ema_decay(step, self.decay))

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The averaged parameters by name (the ``ema`` entry of a checkpoint)."""
        return {n: a.clone() for n, a in zip(self.names, self.avg)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = sorted(set(self.names) - set(state))
        if missing:
            raise KeyError(f"weight average lacks {len(missing)} parameters: {', '.join(missing[:5])}")
        with torch.no_grad():
            for n, a in zip(self.names, self.avg):
                a.copy_(state[n])

    def module_state(self, module: nn.Module) -> dict[str, torch.Tensor]:
        """``module.state_dict()`` with the averaged parameters in place of the live ones."""
        return {**module.state_dict(), **self.state_dict()}

    @contextmanager
    def applied(self, module: nn.Module) -> Iterator[nn.Module]:
        """``module`` with the averaged weights for the duration of the block (validation), then its own again."""
        params = list(module.parameters())
        live = [p.detach().clone() for p in params]
        with torch.no_grad():
            torch._foreach_copy_([p.data for p in params], self.avg)
        try:
            yield module
        finally:
            with torch.no_grad():
                torch._foreach_copy_([p.data for p in params], live)
