"""The allocator tuning (d2p_rl.runtime): freed heap memory is kept for the next step, opt-outs are honoured,
a bad value is refused naming the variable. Each case runs in a fresh interpreter: the setting is per process."""

import ctypes.util
import os
import platform
import signal
import subprocess
import sys

import pytest

from d2p_rl.cli import main
from d2p_rl.runtime import USER_SETTINGS

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# 1024 blocks of 64 KiB (below glibc's 128 KiB mmap threshold: they come from the heap), all freed; then
# mallinfo2().arena = bytes the heap still holds from the kernel
_LIBC = """
import ctypes, ctypes.util, resource, sys
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]
libc.mallinfo2.restype = Info
"""

_PROBE = _LIBC + """
from d2p_rl.runtime import tune_allocator
tuned = tune_allocator()
blocks = [libc.malloc(64 << 10) for _ in range(1024)]
ctypes.memset(blocks[-1], 1, 64 << 10)
for b in reversed(blocks):
    libc.free(b)
print(int(tuned), libc.mallinfo2().arena)
"""


def _run(code: str, *args: str, **env: str) -> list[str]:
    """``code`` in a fresh interpreter with none of the allocator variables set but ``env``; its stdout words."""
    clean = {k: v for k, v in os.environ.items() if k != "D2P_RL_MALLOC" and k not in USER_SETTINGS
             and k != "GLIBC_TUNABLES"}
    return subprocess.run([sys.executable, "-c", code, *args], env={**clean, **env}, capture_output=True, text=True,
                          check=True).stdout.split()


def _probe(**env: str) -> tuple[bool, int]:
    out = _run(_PROBE, **env)
    return bool(int(out[0])), int(out[1])


@pytest.mark.skipif(not GLIBC or not hasattr(ctypes.CDLL(ctypes.util.find_library("c")), "mallinfo2"),
                    reason="glibc >= 2.33 only (mallopt / mallinfo2)")
def test_tuned_heap_keeps_freed_memory_and_system_gives_it_back():
    tuned, kept = _probe()
    assert tuned and kept >= 64 << 20  # the 64 MiB freed stay in the heap for the next training step
    tuned, kept = _probe(D2P_RL_MALLOC="system")
    assert not tuned and kept < 8 << 20  # glibc's default trims the heap top back to the kernel
    tuned, _ = _probe(MALLOC_TOP_PAD_="0")  # the user's own setting wins
    assert not tuned


# A long-lived allocation takes all but 16 MiB of the heap's free top (as an in-memory dataset loaded between
# DAgger rounds can); then three passes of "training steps" allocate, touch and free 10 blocks of 8 MiB. Prints
# the minor page faults of the last pass (0 when the steps' memory is reused). "pad_only" is the pad without the
# mmap threshold: the blocks no longer fit in the top and every pass maps them afresh.
_CHURN = _LIBC + """
if sys.argv[1] == "pad_only":
    assert libc.mallopt(-2, 1 << 30)
else:
    from d2p_rl.runtime import tune_allocator
    assert tune_allocator()
def step():
    blocks = [libc.malloc(8 << 20) for _ in range(10)]
    for b in blocks:
        ctypes.memset(b, 1, 8 << 20)
    for b in reversed(blocks):
        libc.free(b)
step()
kept = libc.malloc(libc.mallinfo2().keepcost - (16 << 20))
for _ in range(3):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    step()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


@pytest.mark.skipif(not GLIBC or not hasattr(ctypes.CDLL(ctypes.util.find_library("c")), "mallinfo2"),
                    reason="glibc >= 2.33 only (mallopt / mallinfo2)")
def test_tuned_steps_reuse_their_memory_after_a_long_lived_allocation():
    def faults(mode: str) -> int:
        return int(_run(_CHURN, mode)[0])

    pages = 10 * (8 << 20) // 4096  # what one pass touches
    assert faults("tuned") < 0.02 * pages
    assert faults("pad_only") > 0.5 * pages  # the construction does push the blocks out of the heap


def test_bad_allocator_mode_is_refused_naming_the_variable(monkeypatch, capsys):
    monkeypatch.setenv("D2P_RL_MALLOC", "jemalloc")
    assert main(["bench", "planner", "--config", "smoke"]) == 2
    err = capsys.readouterr().err
    assert "D2P_RL_MALLOC='jemalloc'" in err and "'tuned', 'system'" in err


def _worker_sees_sigint_ignored(_: int) -> bool:
    return signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def test_spawned_workers_leave_ctrl_c_to_their_parent():
    """Pool workers set up by worker_init ignore SIGINT (the parent decides what a stop means; a worker that died
    of it would leave its pool waiting); the parent's own handler is untouched by the same call."""
    import multiprocessing as mp

    from d2p_rl.runtime import worker_init

    before = signal.getsignal(signal.SIGINT)
    worker_init(0)  # finetune with one worker builds its env in this process
    assert signal.getsignal(signal.SIGINT) is before
    with mp.get_context("spawn").Pool(1, initializer=worker_init) as pool:
        assert pool.map(_worker_sees_sigint_ignored, [0]) == [True]
