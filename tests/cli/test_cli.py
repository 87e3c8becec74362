"""Smoke runs of every registered command through the real CLI entry point."""

import json
import subprocess
import sys

import pytest

from d2p_rl.cli import COMMANDS, available_commands, main


def test_registry_lists_only_importable_commands():
    cmds = available_commands()
    assert {"render", "bench env"} <= set(cmds)
    assert set(cmds) <= set(COMMANDS)


def test_render_smoke_writes_gif(tmp_path):
    assert main(["render", "--config", "smoke", "--out", str(tmp_path)]) == 0
    gif = tmp_path / "episode.gif"
    assert gif.is_file() and gif.stat().st_size > 1000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames"] >= 2
    assert (tmp_path / "config.yaml").read_text().startswith("env:")
    import imageio.v2 as imageio

    frames = imageio.mimread(gif)
    assert len(frames) == summary["frames"]
    assert frames[0].shape[1] > frames[0].shape[0]  # rasters panel beside the scene


def test_bench_env_smoke_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "env", "--config", "smoke", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    for key in ("stock_steps_per_s", "ours_steps_per_s", "speedup", "ours_ms_per_step"):
        assert key in result
    assert result["speedup"] == pytest.approx(result["ours_steps_per_s"] / result["stock_steps_per_s"])
    assert set(result["ours_ms_per_step"]) >= {"simulation", "regulation", "rasterisation", "channel"}


def test_bad_override_is_a_clear_error(capsys):
    assert main(["render", "--config", "smoke", "env.n_vehicels=2"]) == 2
    err = capsys.readouterr().err
    assert "env.n_vehicels" in err and "n_vehicles" in err
    assert main(["render", "--config", "nosuchconfig"]) == 2
    assert "available: default, smoke" in capsys.readouterr().err


def test_console_script_help():
    out = subprocess.run([sys.executable, "-m", "d2p_rl", "--help"], capture_output=True, text=True, check=True)
    assert "render" in out.stdout and "bench" in out.stdout


def test_overrides_may_follow_flags(monkeypatch):
    """``key=value`` overrides before and after ``--config`` / ``--out`` all reach the config, in order."""
    import d2p_rl.cli as cli

    seen = {}
    monkeypatch.setattr(cli, "run_command", lambda name, config, overrides, out, **flags: seen.update(
        name=name, config=config, overrides=list(overrides), out=out))
    assert main(["render", "env.n_vehicles=2", "--config", "smoke", "--out", "x", "env.n_vehicles=3",
                 "seed=1"]) == 0
    assert seen["overrides"] == ["env.n_vehicles=2", "env.n_vehicles=3", "seed=1"]
    assert seen["config"] == "smoke" and str(seen["out"]) == "x"


def test_stray_argument_is_still_rejected(capsys):
    with pytest.raises(SystemExit):
        main(["render", "--config", "smoke", "--bogus", "1"])
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["render", "a=1", "--config", "smoke", "stray"])
    assert "unrecognized arguments: stray" in capsys.readouterr().err
