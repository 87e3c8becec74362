"""Shared fixtures."""

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from d2p_rl.runtime import tune_allocator  # noqa: E402

tune_allocator()  # the suite's training steps run as fast as the CLI's (d2p_rl.runtime)


@pytest.fixture(scope="session")
def repo_root():
    from pathlib import Path

    return Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="session")
def sigint_as_in_a_terminal():
    """SIGINT with Python's default handler, as a terminal's foreground job has it. A suite started in the background
    (``nohup ... &``, some CI runners) inherits SIGINT ignored, which ``d2p_rl.signals.StopRequest`` leaves ignored by
    design, so the tests that send themselves Ctrl-C would see nothing; the one test of that case sets it itself."""
    import signal

    before = signal.getsignal(signal.SIGINT)
    if before is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def _live_members(pgid: int) -> list[int]:
    """The processes of group ``pgid`` that are still running (not zombies), from /proc."""
    from pathlib import Path

    live = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            live.append(int(stat.parent.name))
    return live


@pytest.fixture
def group_sigterm(tmp_path):
    """``run(args, cwd, ready)``: start ``python -m d2p_rl ARGS`` in its own process group (as a batch job is), wait
    until ``ready()`` holds, send SIGTERM to the whole group (a scheduler's pre-emption reaches the workers too)
    and return the command's stderr once it has exited 130 leaving no process of its group running (Linux: /proc)."""
    import signal
    import subprocess
    import sys
    import time

    if not os.path.isdir("/proc/self"):
        pytest.skip("the process-group checks read /proc")

    def run(args: list[str], cwd, ready, timeout: float = 180.0) -> str:
        log = tmp_path / f"stderr_{time.monotonic_ns()}.txt"  # a file, not a pipe: a long progress bar never blocks
        with open(log, "w") as err_file:
            proc = subprocess.Popen([sys.executable, "-m", "d2p_rl", *args], start_new_session=True, cwd=cwd,
                                    stdout=subprocess.DEVNULL, stderr=err_file)
        try:
            deadline = time.monotonic() + timeout
            while not ready():
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"never ready (exit {proc.poll()}): {log.read_text()[-2000:]}")
                time.sleep(0.05)
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=120)
            err = log.read_text()
            assert proc.returncode == 130, err[-3000:]
            assert "Traceback" not in err, err[-3000:]
            deadline = time.monotonic() + 10
            while _live_members(proc.pid) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not _live_members(proc.pid)  # no worker left behind (zombies wait for their reaper, not on us)
            return err
        finally:
            if _live_members(proc.pid):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()

    return run
