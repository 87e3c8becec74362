"""bench planner: the smoke config runs and returns the promised keys."""

import json
from pathlib import Path

from omegaconf import OmegaConf

from d2p_rl.model.bench import BenchPlannerConfig, bench_planner, trimmed_mean

BENCH_DIR = Path(__file__).resolve().parents[2] / "configs" / "bench" / "planner"


def _load(name: str) -> BenchPlannerConfig:
    merged = OmegaConf.merge(
        OmegaConf.structured(BenchPlannerConfig), OmegaConf.load(BENCH_DIR / f"{name}.yaml")
    )
    return OmegaConf.to_object(merged)


def test_trimmed_mean_drops_both_tails():
    assert trimmed_mean([100.0, 1.0, 2.0, 3.0, -50.0], 0.2) == 2.0
    assert trimmed_mean([1.0, 3.0], 0.0) == 2.0


def test_bench_yamls_match_the_dataclass():
    assert _load("default").models == ["default", "paper"]
    assert _load("smoke").models == ["tiny"]


def test_smoke_bench_returns_promised_keys(tmp_path: Path, capsys):
    out = tmp_path / "bench.json"
    result = bench_planner(_load("smoke"), out)
    printed = capsys.readouterr().out
    assert "MotionNet" in printed and "Planning total" in printed
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    r = result["models"]["tiny"]
    assert r["params"] > 0 and r["train_samples_per_s"] > 0
    for key in ("batch1_ms", "shared_road_ms", "per_vehicle_road_ms"):
        stages = r[key]
        assert {"motion", "tokenizer", "decoder", "total", "encoder", "planning_total"} <= set(stages)
        assert all(stages[s] > 0 for s in ("motion", "tokenizer", "decoder", "total"))
        parts = sum(stages[s] for s in ("encoder", "motion", "tokenizer", "decoder", "other"))
        assert abs(parts - stages["total"]) < 1e-6
        assert stages["planning_total"] < stages["total"]
    assert r["shared_road_ms"]["n_vehicles"] == 3
