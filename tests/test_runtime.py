"""The allocator tuning (d2p_rl.runtime): freed heap memory is kept for the next step, opt-outs are honoured,
a bad value is refused naming the variable. Each case runs in a fresh interpreter: the setting is per process."""

import ctypes.util
import os
import platform
import subprocess
import sys

import pytest

from d2p_rl.cli import main

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# 1024 blocks of 64 KiB (below glibc's 128 KiB mmap threshold: they come from the heap), all freed; then
# mallinfo2().arena = bytes the heap still holds from the kernel
_PROBE = """
import ctypes, ctypes.util, sys
from d2p_rl.runtime import tune_allocator
tuned = tune_allocator()
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]
libc.mallinfo2.restype = Info
blocks = [libc.malloc(64 << 10) for _ in range(1024)]
ctypes.memset(blocks[-1], 1, 64 << 10)
for b in reversed(blocks):
    libc.free(b)
print(int(tuned), libc.mallinfo2().arena)
"""


def _probe(**env: str) -> tuple[bool, int]:
    clean = {k: v for k, v in os.environ.items() if k not in ("D2P_RL_MALLOC", "MALLOC_TOP_PAD_", "GLIBC_TUNABLES")}
    out = subprocess.run([sys.executable, "-c", _PROBE], env={**clean, **env}, capture_output=True, text=True,
                         check=True).stdout.split()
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


def test_bad_allocator_mode_is_refused_naming_the_variable(monkeypatch, capsys):
    monkeypatch.setenv("D2P_RL_MALLOC", "jemalloc")
    assert main(["bench", "planner", "--config", "smoke"]) == 2
    err = capsys.readouterr().err
    assert "D2P_RL_MALLOC='jemalloc'" in err and "'tuned', 'system'" in err
