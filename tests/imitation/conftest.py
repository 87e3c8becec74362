"""Fixtures of the imitation tests."""

import pytest
import torch

from d2p_rl.checkpoint import save_checkpoint
from d2p_rl.config import to_dict
from d2p_rl.model import build_planner, load_planner_config


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """An untrained ``tiny`` planner saved as a checkpoint (seeded): something that drives, fast."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("driver") / "planner.pt"
    mcfg = load_planner_config("tiny")
    save_checkpoint(path, {"model": build_planner(mcfg).state_dict(), "model_config": to_dict(mcfg)})
    return path
