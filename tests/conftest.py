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
