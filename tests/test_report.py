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
