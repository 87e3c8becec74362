"""An exponential moving average of the planner's weights (Polyak averaging), for ``d2p-rl imitate``.

Every optimiser step the average moves towards the live weights, ``avg <- avg + (1 - d_t) * (w - avg)``, with the
warmed-up decay ``d_t = min(decay, (1 + t) / (10 + t))`` (``t`` the step count of the training run), so the average
follows the weights closely early on and settles to a window of about ``1 / (1 - decay)`` steps. The average carries
less of the last mini-batches' noise; it is what validation scores, ``best.pt`` stores and the DAgger rounds drive
(``d2p-rl imitate ema=DECAY``, off by default). With the default cosine schedule it validates far better early in
training but drives like the live weights at the end (results, session 13).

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
    """The average of ``module``'s named parameters (frozen ones included: they simply stay put). It is bound to
    the module it was built from: the parameter list is taken once, not on every update."""

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.module, self.decay = module, decay
        self.params = dict(module.named_parameters())  # the live tensors, updated in place by the optimiser
        self.avg = {n: p.detach().clone() for n, p in self.params.items()}

    @torch.no_grad()
    def update(self, step: int) -> None:
        """One step of the average towards the current weights (call after ``optimizer.step()``)."""
        torch._foreach_lerp_(list(self.avg.values()), list(self.params.values()), 1.0 - ema_decay(step, self.decay))

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The averaged parameters by name (the ``ema`` entry of a checkpoint)."""
        return {n: a.clone() for n, a in self.avg.items()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = sorted(set(self.avg) - set(state))
        if missing:
            raise KeyError(f"weight average lacks {len(missing)} parameters: {', '.join(missing[:5])}")
        with torch.no_grad():
            for n, a in self.avg.items():
                a.copy_(state[n])

    def module_state(self) -> dict[str, torch.Tensor]:
        """The module's ``state_dict()`` with the averaged parameters in place of the live ones."""
        return {**self.module.state_dict(), **self.state_dict()}

    @contextmanager
    def applied(self) -> Iterator[nn.Module]:
        """The module with the averaged weights for the duration of the block (validation), then its own again."""
        live = [p.detach().clone() for p in self.params.values()]
        with torch.no_grad():
            torch._foreach_copy_(list(self.params.values()), list(self.avg.values()))
        try:
            yield self.module
        finally:
            with torch.no_grad():
                torch._foreach_copy_(list(self.params.values()), live)
