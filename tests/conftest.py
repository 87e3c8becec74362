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
