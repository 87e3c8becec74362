"""``d2p-rl probe``: erasure of one kind of road user, and the plan response it measures."""

import json

import numpy as np
import pytest
import torch

from d2p_rl import spaces as S
from d2p_rl.checkpoint import save_checkpoint
from d2p_rl.cli import main
from d2p_rl.config import ConfigError, load_config, merge_config, to_dict
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.probe import ProbeConfig, erase_layer, probe


def _checkpoint(path, *names):
    torch.manual_seed(0)
    mcfg = load_planner_config(*names)
    return save_checkpoint(path, {"model": build_planner(mcfg).state_dict(), "model_config": to_dict(mcfg)})


def test_erase_layer_clears_the_kind_and_its_velocities_only():
    rng = np.random.default_rng(0)
    raster = rng.integers(0, 255, (2, len(S.RSU_CHANNELS), 8, 8), dtype=np.uint8)
    vrus = S.RSU_CHANNELS.index("vrus")
    raster[:, vrus] = 0
    raster[1, vrus, 2:4, 5] = 255  # a pedestrian in the newest frame
    out = erase_layer(raster, S.RSU_CHANNELS, "vrus")
    assert out[:, vrus].max() == 0
    for name in ("vx", "vy"):
        c = S.RSU_CHANNELS.index(name)
        assert (out[1, c, 2:4, 5] == 0).all()
        shown = np.zeros((2, 8, 8), bool)
        shown[1, 2:4, 5] = True
        np.testing.assert_array_equal(out[:, c][~shown], raster[:, c][~shown])  # elsewhere untouched
    for name in ("drivable", "lane_lines", "vehicles", "visibility"):
        c = S.RSU_CHANNELS.index(name)
        np.testing.assert_array_equal(out[:, c], raster[:, c])
    assert raster[1, vrus, 2, 5] == 255  # the input is not modified


def test_single_planner_never_responds_to_what_only_the_rsu_shows(tmp_path):
    """The baseline has no RSU stream: erasing the RSU's pedestrian moves its plan by exactly 0; D2P's plan
    reads the RSU rasters, so on the same steps its plan moves (if only by float-sized amounts when untrained)."""
    cfg = load_config(ProbeConfig, "probe", "smoke")
    single = probe(cfg, tmp_path / "single", _checkpoint(tmp_path / "single.pt", "tiny", "single"))
    st = single["rsu_only"]["all"]
    assert st["steps"] > 0, "the ghost route's RSU shows the pedestrian before the vehicles see it"
    assert st["change_max"] == 0.0 and st["reach_mean"] == 0.0
    d2p = probe(cfg, tmp_path / "d2p", _checkpoint(tmp_path / "d2p.pt", "tiny"))
    assert d2p["rsu_only"]["all"]["steps"] > 0
    assert 0.0 < d2p["rsu_only"]["all"]["change_max"] < np.inf  # untrained: tiny, but the RSU's pedestrian reaches it
    written = json.loads((tmp_path / "d2p" / "summary.json").read_text())
    assert written["rsu_only"]["ghost_pedestrian"] == d2p["rsu_only"]["ghost_pedestrian"]


def test_probe_config_and_cli_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="kind"):
        merge_config(ProbeConfig, {"kind": "trucks"})
    with pytest.raises(ValueError, match="scenarios"):
        merge_config(ProbeConfig, {"scenarios": ["nowhere"]})
    with pytest.raises(ConfigError, match="scenarios is empty"):
        merge_config(ProbeConfig, {"scenarios": []})
    assert main(["probe", "--config", "smoke", "--out", str(tmp_path)]) == 2
    assert "needs --checkpoint" in capsys.readouterr().err
    ckpt = _checkpoint(tmp_path / "d2p.pt", "tiny")
    assert main(["probe", "--config", "smoke", "--checkpoint", str(ckpt), "benchmark=smoke",
                 "scenarios=[ghost_pedestrian]", "--out", str(tmp_path / "p")]) == 2
    assert "has no ghost_pedestrian route" in capsys.readouterr().err
