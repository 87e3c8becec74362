"""`d2p-rl render` writes trace.csv: every connected vehicle's state at every step of the rendered episode."""

import csv
import json
import math

import pytest

from d2p_rl.cli import main
from d2p_rl.config import load_config
from d2p_rl.envs.core import V2XParallelEnv
from d2p_rl.envs.render import TRACE_FIELDS, RenderConfig, render_episode


def _render(tmp_path, *overrides: str) -> tuple[list[dict], dict]:
    assert main(["render", "--config", "smoke", "--out", str(tmp_path), *overrides]) == 0
    with open(tmp_path / "trace.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == TRACE_FIELDS
        rows = list(reader)
    return rows, json.loads((tmp_path / "summary.json").read_text())


def test_trace_follows_every_vehicle_step_by_step(tmp_path):
    rows, summary = _render(tmp_path)
    cfg = load_config(RenderConfig, "render", "smoke")
    agents = [f"vehicle_{i}" for i in range(cfg.env.n_vehicles)]
    assert summary["trace"] == str(tmp_path / "trace.csv")
    for a in agents:
        mine = [r for r in rows if r["agent"] == a]
        steps = [int(r["step"]) for r in mine]
        assert steps == list(range(len(steps))) and len(steps) == summary["frames"]  # no step missing
        assert math.isnan(float(mine[0]["plan_length"]))  # no plan before the first action
        assert all(float(r["plan_length"]) > 0 for r in mine[1:])  # the route follower plans ahead
        assert mine[-1]["status"] == summary["routes"][a]["status"]
    # step 0 is the reset state of the same seed
    env = V2XParallelEnv(cfg.env, cfg.channel)
    env.reset(seed=cfg.seed)
    for r in (r for r in rows if r["step"] == "0"):
        ego = env.vehicles[r["agent"]].ego
        assert float(r["x"]) == float(ego.position[0]) and float(r["y"]) == float(ego.position[1])
        assert float(r["speed"]) == float(ego.speed)
    # the pose moves as fast as the speed says (0.2 s policy steps, within the follower's acceleration)
    first = [r for r in rows if r["agent"] == agents[0]]
    for r0, r1 in zip(first, first[1:]):
        moved = math.hypot(float(r1["x"]) - float(r0["x"]), float(r1["y"]) - float(r0["y"]))
        mean_speed = 0.5 * (float(r0["speed"]) + float(r1["speed"]))
        assert abs(moved - mean_speed * 0.2) < 0.5


def test_trace_shows_whether_the_rsu_message_arrived(tmp_path):
    cut, _ = _render(tmp_path / "cut", "channel.packet_loss=1.0")
    assert {r["rsu_valid"] for r in cut} == {"0"} and {float(r["rsu_age"]) for r in cut} == {0.0}
    link, _ = _render(tmp_path / "link", "channel.packet_loss=0.0", "channel.latency_ms=0")
    assert {r["rsu_valid"] for r in link if int(r["step"]) > 0} == {"1"}


def test_a_killed_render_keeps_the_steps_it_ran(tmp_path, monkeypatch):
    step = V2XParallelEnv.step
    calls = []

    def dies_on_the_fourth_step(self, actions):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return step(self, actions)

    monkeypatch.setattr(V2XParallelEnv, "step", dies_on_the_fourth_step)
    cfg = load_config(RenderConfig, "render", "smoke")
    with pytest.raises(KeyboardInterrupt):
        render_episode(cfg, tmp_path)
    with open(tmp_path / "trace.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted({int(r["step"]) for r in rows}) == [0, 1, 2, 3]
    assert len(rows) == 4 * cfg.env.n_vehicles
