"""Fixtures of the imitation tests."""

import pytest
import torch

from d2p_rl.checkpoint import save_checkpoint
from d2p_rl.config import load_config, to_dict
from d2p_rl.imitation.collect import CollectConfig, collect
from d2p_rl.model import build_planner, load_planner_config


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """An untrained ``tiny`` planner saved as a checkpoint (seeded): something that drives, fast."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("driver") / "planner.pt"
    mcfg = load_planner_config("tiny")
    save_checkpoint(path, {"model": build_planner(mcfg).state_dict(), "model_config": to_dict(mcfg)})
    return path


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    """The smoke expert dataset (``configs/collect/smoke.yaml``), collected once for the training tests."""
    root = tmp_path_factory.mktemp("data")
    collect(load_config(CollectConfig, "collect", "smoke"), out=root)
    return root
