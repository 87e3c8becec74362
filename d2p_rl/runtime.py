"""Process-level tuning that changes how fast the code runs, never what it computes.

glibc's allocator gives the top of its heap back to the kernel whenever more than ``M_TRIM_THRESHOLD``
(128 KiB to 64 MiB, adapted at run time) lies free there. A training step of the planner allocates and frees
a few hundred MB of activations, so every step shrinks the heap and the next one grows it again, page by
page: on the 2-core CPU box the default training step spent a third of its time in the kernel (1.6 M minor
page faults in 20 steps of ``d2p-rl bench planner``). Keeping ``M_TOP_PAD`` bytes at the top of the heap
when trimming removes that churn: 207-216 -> 327-353 training samples/s at batch 64, peak RSS 759 -> 770 MB
(results, session 20). The pad is address space, not memory: pages are only resident once a step has used
them, and the heap never keeps more than it held at its peak.

Requests of 32 MiB and more get their own mapping (``M_MMAP_THRESHOLD``), so long-lived data such as an
in-memory dataset loaded between DAgger rounds does not take the free top of the heap and push the next
steps' activations out to fresh mappings (the pad alone: 328 samples/s before the first round, 240 after).

``D2P_RL_MALLOC=system`` leaves the allocator as it is (to measure the difference); the user's own
``MALLOC_TOP_PAD_`` / ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` or ``GLIBC_TUNABLES`` are
respected. Elsewhere than glibc (macOS, musl, Windows) nothing is done.

:func:`worker_init` also sets up the worker processes the CLI spawns (threads, and SIGINT left to the parent), and
:func:`run_pooled` runs independent episodes (``evaluate``'s, ``collect``'s) in them so that a stop request or a
killed worker ends the run with what it finished instead of hanging it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing as mp
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from d2p_rl.config import ConfigError

M_TOP_PAD, M_MMAP_THRESHOLD = -2, -3  # mallopt parameter numbers (glibc malloc.h)
TOP_PAD = 1 << 30  # [bytes] kept at the heap top when trimming; 256 MiB already suffices at batch 64
# [bytes] requests at least this large get their own mapping (glibc's maximum on 64-bit): long-lived data
# (an in-memory dataset) stays out of the heap instead of taking its free top, and a step's activations keep
# coming from the heap when it has to grow (with a fixed pad glibc no longer raises the 128 KiB default itself)
MMAP_THRESHOLD = 32 << 20

USER_SETTINGS = ("MALLOC_TOP_PAD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")  # glibc's own variables
ALLOCATOR_MODES = ("tuned", "system")  # D2P_RL_MALLOC: tuned (default) or glibc's own behaviour

_tuned = False


def _glibc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
    except OSError:
        return None
    return libc if hasattr(libc, "gnu_get_libc_version") and hasattr(libc, "mallopt") else None


def tune_allocator() -> bool:
    """Keep ``TOP_PAD`` bytes at the top of glibc's heap when it trims and give requests of ``MMAP_THRESHOLD``
    bytes and more their own mapping; returns whether glibc took both.

    Called once per process by the CLI and by the worker processes it spawns (:func:`worker_init`); calling it
    again is a no-op. Results are bit-identical either way: only where the
    allocator takes memory from changes.
    """
    global _tuned
    mode = os.environ.get("D2P_RL_MALLOC", "tuned")
    if mode not in ALLOCATOR_MODES:
        raise ConfigError(f"environment variable D2P_RL_MALLOC={mode!r}: allowed values are "
                          f"{', '.join(map(repr, ALLOCATOR_MODES))}")
    if mode == "system":
        return False
    if _tuned:
        return True
    if any(k in os.environ for k in USER_SETTINGS) or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    libc = _glibc()
    if libc is None:
        return False
    _tuned = bool(libc.mallopt(ctypes.c_int(M_MMAP_THRESHOLD), ctypes.c_int(MMAP_THRESHOLD))) and \
        bool(libc.mallopt(ctypes.c_int(M_TOP_PAD), ctypes.c_int(TOP_PAD)))
    return _tuned


def worker_init(threads: int = 1) -> None:
    """Set up a process the CLI spawns (evaluation and collection pool workers, fine-tuning env workers): the
    allocator as in the parent (a spawned process starts with glibc's defaults) and ``threads`` intra-op threads
    (one by default, since the workers already use the cores; 0 leaves torch's own choice).

    In a process ``multiprocessing`` started, SIGINT is ignored: Ctrl-C reaches the terminal's whole process
    group, and the parent decides what a stop means (``imitate`` and ``finetune`` finish their step and write
    ``last.pt``, ``collect`` keeps the episodes in progress). A worker that died of it would leave a pool's task
    unanswered (``multiprocessing.Pool`` does not notice, CPython issue 22393) or a collector's batch
    unfinished. SIGTERM keeps its default: the pools stop their workers with it. Called in the parent
    (``finetune`` with one worker builds its env there), it leaves the signals alone."""
    import torch

    tune_allocator()
    if threads:
        torch.set_num_threads(threads)
    if mp.parent_process() is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


class WorkerDied(RuntimeError):
    """A pool's worker process ended without answering (killed by a signal or the OOM killer): the pool cannot
    finish its jobs."""


def stop_workers(pool: ProcessPoolExecutor) -> None:
    """End a pool's worker processes now (what ``multiprocessing.Pool.terminate`` does): an error or a second
    signal must not wait for the jobs under way. ``terminate_workers`` is public from Python 3.14."""
    if hasattr(pool, "terminate_workers"):
        pool.terminate_workers()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        if process.is_alive():
            process.terminate()


STOP_GRACE_S = 1.0  # [s] a broken pool waits this long for the stop request of the signal that broke it


def run_pooled(fn: Callable[[Any], Any], jobs: Mapping[int, Any], workers: int,
               record: Callable[[int, Any], None], asked: Callable[[], bool], what: str = "worker") -> None:
    """``fn(job)`` for each of ``jobs`` (by index) in ``workers`` spawned processes (:func:`worker_init`), one job
    in flight per worker, ``record(index, result)`` as each finishes. Once ``asked()`` turns true no job starts
    and those under way finish and are recorded.

    A worker that dies (a group-wide SIGTERM, the OOM killer) breaks the pool instead of leaving its job
    unanswered (``multiprocessing.Pool`` waits for it forever, CPython issue 22393): after a stop request (one
    that arrives within :data:`STOP_GRACE_S`, for a scheduler that signals the workers before the parent) that is
    the stop (return), otherwise :class:`WorkerDied` naming ``what`` ("an evaluation worker"). An exception
    of ``fn`` or of ``record``, or a second signal (``KeyboardInterrupt``), ends the workers at once and is
    raised."""
    queue = deque(jobs.items())
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=worker_init) as pool:
        try:
            pending: dict = {}
            while queue or pending:
                while queue and len(pending) < workers and not asked():
                    i, job = queue.popleft()
                    pending[pool.submit(fn, job)] = i
                if not pending:
                    break
                finished, _ = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)  # short: polls for a stop
                for future in finished:  # the finished results first, then a failure
                    i = pending.pop(future)
                    if future.exception() is None:
                        record(i, future.result())
                failed = next((f.exception() for f in finished if f.exception() is not None), None)
                if isinstance(failed, BrokenProcessPool):
                    deadline = time.monotonic() + STOP_GRACE_S  # a scheduler may signal the workers first
                    while not asked() and time.monotonic() < deadline:
                        time.sleep(0.05)
                    if asked():
                        return
                    raise WorkerDied(f"{what} process died (killed by a signal or out of memory)") from failed
                if failed is not None:
                    raise failed
        except BaseException:
            stop_workers(pool)
            raise
