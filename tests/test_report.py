"""The before/after table reads evaluate summaries and lists every scenario."""

import json

from d2p_rl.report import main, table


def test_table_rows(tmp_path, capsys):
    s = {"ds": 50.0, "rc": 80.0, "is": 0.7, "n_routes": 4, "completion_rate": 0.5, "collisions_vehicle": 1,
         "per_scenario": {"vru_emerging": {"ds": 40.0, "rc": 70.0, "is": 0.6, "n_routes": 2}}}
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "summary.json").write_text(json.dumps(s))
    assert main([f"before={tmp_path / 'a'}", "--out", str(tmp_path / "t.md")]) == 0
    out = capsys.readouterr().out
    assert "| before | **all** | 4 | 50.00 | 80.00 | 0.700 | 0.50 | 1 |" in out
    assert "vru_emerging" in out and (tmp_path / "t.md").read_text().strip() == table({"before": s}).strip()


def _write_eval(folder, rows):
    """An evaluate output folder: summary.json + routes.csv with the given (scenario, seed, vehicle, ds) rows."""
    import csv

    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"ds": 0.0, "rc": 0.0, "is": 1.0, "n_routes": len(rows)}))
    with open(folder / "routes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["scenario", "seed", "episode", "vehicle", "ds", "rc", "is", "error"])
        w.writeheader()
        for scen, seed, veh, ds, *err in rows:
            w.writerow({"scenario": scen, "seed": seed, "episode": 0, "vehicle": veh, "ds": ds, "rc": ds, "is": 1.0,
                        "error": err[0] if err else ""})


def test_paired_difference_matches_a_manual_computation(tmp_path):
    import math

    import pytest

    from d2p_rl.report import load_routes, paired_difference

    base = [("a", 1, "v0", 50.0), ("a", 1, "v1", 70.0), ("a", 2, "v0", 40.0), ("b", 3, "v0", 90.0),
            ("b", 4, "v0", 10.0, "RuntimeError: boom")]
    new = [("a", 1, "v0", 60.0), ("a", 1, "v1", 90.0), ("a", 2, "v0", 40.0), ("b", 3, "v0", 80.0),
           ("b", 4, "v0", 99.0)]
    _write_eval(tmp_path / "base", base)
    _write_eval(tmp_path / "new", new)
    diff = paired_difference(load_routes(tmp_path / "base" / "summary.json"),
                             load_routes(tmp_path / "new" / "summary.json"))
    # the failed route (b, 4) is left out on both sides; differences +10, +20, 0, -10 in 3 episodes
    d = [10.0, 20.0, 0.0, -10.0]
    mean = sum(d) / 4
    clusters = [10 + 20 - 2 * mean, 0 - mean, -10 - mean]  # episode (a, 1) holds two vehicles
    se = math.sqrt(sum(c * c for c in clusters) * 3 / 2) / 4
    assert diff["all"]["n"] == 4 and diff["all"]["episodes"] == 3
    assert diff["all"]["mean"] == pytest.approx(mean) and diff["all"]["se"] == pytest.approx(se)
    assert diff["all"]["base"] == pytest.approx(62.5) and diff["all"]["other"] == pytest.approx(67.5)
    assert diff["all"]["lo"] == pytest.approx(mean - 1.96 * se)
    assert diff["a"]["mean"] == pytest.approx(10.0) and diff["b"]["n"] == 1 and math.isnan(diff["b"]["se"])


def test_paired_needs_the_same_routes(tmp_path, capsys):
    import pytest

    _write_eval(tmp_path / "base", [("a", 1, "v0", 50.0), ("a", 2, "v0", 50.0)])
    _write_eval(tmp_path / "other", [("a", 1, "v0", 60.0), ("a", 3, "v0", 60.0)])
    with pytest.raises(SystemExit, match="same routes"):
        main([f"base={tmp_path / 'base'}", f"other={tmp_path / 'other'}", "--paired"])
    _write_eval(tmp_path / "same", [("a", 1, "v0", 60.0), ("a", 2, "v0", 70.0)])
    assert main([f"base={tmp_path / 'base'}", f"same={tmp_path / 'same'}", "--paired"]) == 0
    assert "| same | base | **all** | 2 | 50.00 | 65.00 | +15.00 |" in capsys.readouterr().out


def test_paired_metric_missing_from_routes_is_named(tmp_path):
    import pytest

    _write_eval(tmp_path / "base", [("a", 1, "v0", 50.0)])
    _write_eval(tmp_path / "other", [("a", 1, "v0", 60.0)])
    with pytest.raises(SystemExit, match=r"lacks the columns \['mean_speed'\]"):
        main([f"base={tmp_path / 'base'}", f"other={tmp_path / 'other'}", "--paired", "--metric", "mean_speed"])


def _write_outcomes(folder, rows):
    """An evaluate output folder whose routes.csv holds (scenario, seed, vehicle, status, connected, error) rows."""
    import csv

    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"ds": 0.0, "rc": 0.0, "is": 1.0, "n_routes": len(rows)}))
    with open(folder / "routes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["scenario", "seed", "episode", "vehicle", "ds", "status",
                                          "collisions_connected", "error"])
        w.writeheader()
        for scen, seed, veh, status, connected, err in rows:
            w.writerow({"scenario": scen, "seed": seed, "episode": 0, "vehicle": veh, "ds": 0.0, "status": status,
                        "collisions_connected": connected, "error": err})


def test_outcomes_count_every_ending_and_the_connected_crashes(tmp_path, capsys):
    import pytest

    from d2p_rl.report import OUTCOMES, load_routes, outcome_counts

    rows = [("a", 1, "v0", "arrived", 0, ""), ("a", 1, "v1", "crashed", 1, ""), ("a", 2, "v0", "blocked", 0, ""),
            ("b", 3, "v0", "crashed", 0, ""), ("b", 3, "v1", "timeout", 0, ""), ("b", 4, "v0", "", 0, "boom")]
    _write_outcomes(tmp_path / "run", rows)
    counts = outcome_counts(list(load_routes(tmp_path / "run" / "summary.json", "status").values()))
    assert counts["all"] == {"arrived": 1, "crashed": 2, "blocked": 1, "timeout": 1, "deviated": 0, "error": 1,
                             "connected": 1, "n": 6}
    assert counts["b"]["crashed"] == 1 and counts["b"]["connected"] == 0 and counts["b"]["error"] == 1
    for c in counts.values():  # every route is counted once: one ending or an error
        assert sum(c[o] for o in OUTCOMES) + c["error"] == c["n"]
    assert main([f"x={tmp_path / 'run'}", "--outcomes"]) == 0
    out = capsys.readouterr().out
    assert "| x | **all** | 6 | 1 | 2 | 1 | 1 | 0 | 1 | 1 |" in out
    assert "| x | b | 3 | 0 | 1 | 0 | 1 | 0 | 1 | 0 |" in out

    _write_outcomes(tmp_path / "odd", [("a", 1, "v0", "flying", 0, "")])
    with pytest.raises(SystemExit, match=r"status 'flying'.*arrived"):
        main([f"odd={tmp_path / 'odd'}", "--outcomes"])


def test_outcomes_are_the_scorers_route_endings():
    """report stays light (no env import), so it spells the endings out; they must be envs.scoring's."""
    from d2p_rl.envs.scoring import STATUS
    from d2p_rl.report import OUTCOMES

    assert set(OUTCOMES) == set(STATUS) - {"running"} and len(OUTCOMES) == len(set(OUTCOMES))


def test_seeds_average_the_paired_differences_with_a_t_interval_over_seeds(tmp_path, capsys):
    """--seeds: one paired difference per training seed, their mean, the SE over seeds (the seed is the unit) and
    a Student-t interval; one seed has no SE."""
    import math

    import pytest

    from d2p_rl.report import across_seeds

    shifts = [4.0, -2.0, 10.0]  # per seed: the other planner's DS minus the base's, on every route
    pairs = []
    for i, shift in enumerate(shifts):
        base = [("a", 1, "v0", 50.0 + i), ("a", 2, "v0", 70.0), ("b", 3, "v0", 40.0)]
        _write_eval(tmp_path / f"base{i}", base)
        _write_eval(tmp_path / f"new{i}", [(sc, sd, v, ds + shift + (5.0 if sc == "b" else 0.0))
                                          for sc, sd, v, ds in base])
        pairs.append((tmp_path / f"base{i}" / "summary.json", tmp_path / f"new{i}" / "summary.json"))
    out = across_seeds(pairs)
    a = out["a"]
    assert a["seeds"] == pytest.approx(shifts) and a["mean"] == pytest.approx(4.0)
    se = math.sqrt(((4 - 4) ** 2 + (-2 - 4) ** 2 + (10 - 4) ** 2) / 2 / 3)
    assert a["se"] == pytest.approx(se) and a["hi"] - a["mean"] == pytest.approx(4.302653 * se, rel=1e-5)
    assert out["b"]["mean"] == pytest.approx(9.0) and out["all"]["mean"] == pytest.approx(4.0 + 5.0 / 3)
    assert a["base"] == pytest.approx(sum(50.0 + i + 70.0 for i in range(3)) / 6)
    assert math.isnan(across_seeds(pairs[:1])["all"]["se"])

    lists = [f"base={','.join(str(tmp_path / f'base{i}') for i in range(3))}",
             f"new={','.join(str(tmp_path / f'new{i}') for i in range(3))}"]
    assert main([*lists, "--seeds"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| new | base | a |"))
    assert "| 3 |" in row and "+4.00" in row and "+4.00 / -2.00 / +10.00 |" in row
    with pytest.raises(SystemExit, match="new has 2 evaluations, base 3"):
        main([lists[0], f"new={tmp_path / 'new0'},{tmp_path / 'new1'}", "--seeds"])
    with pytest.raises(SystemExit):
        main([*lists, "--seeds", "--paired"])
    assert "--paired and --outcomes take one evaluation per label" in capsys.readouterr().err
