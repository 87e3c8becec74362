"""Stopping a long run without losing its work: SIGINT (Ctrl-C) and SIGTERM (``kill``, a batch scheduler's
pre-emption) become a request that the training loop honours at the next step boundary, where it writes
``last.pt`` and stops, instead of dying between two checkpoints (``checkpoint_every`` steps apart) or in the
middle of an optimiser update.

A second signal while a stop is pending raises :class:`KeyboardInterrupt` at once (the user insists). A signal
the process was started ignoring (SIGINT in a job a non-interactive shell put in the background) stays ignored,
as the shell intended. Handlers can only be set in the main thread; elsewhere the request never fires and the
signals keep what they had.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType, TracebackType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """A run that stopped on request after writing what resumes it; the message says where and how."""


class StopRequest:
    """While installed (:meth:`install`, or as a context), :data:`STOP_SIGNALS` set :attr:`signum` instead of
    ending the process; the loop polls :attr:`pending` between steps. :meth:`restore` gives the previous handlers
    back."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    @property
    def pending(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def install(self) -> StopRequest:
        """Take over :data:`STOP_SIGNALS` (those not ignored, in the main thread only); returns ``self``."""
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                previous = signal.getsignal(s)
                if previous is signal.SIG_IGN:
                    continue
                self._previous[s] = previous
                signal.signal(s, self._handle)
        return self

    def restore(self) -> None:
        """Give the signals their previous handlers back."""
        for s, previous in self._previous.items():
            signal.signal(s, previous)  # type: ignore[arg-type]
        self._previous.clear()

    def __enter__(self) -> StopRequest:
        return self.install()

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.restore()


def ignore_stop_signals(*_: object) -> None:
    """For worker processes of a loop that honours a :class:`StopRequest` (a DataLoader's ``worker_init_fn``):
    they share the terminal's process group, so Ctrl-C reaches them too; the main process decides when to stop
    and ends them itself."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
