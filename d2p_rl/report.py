"""Side-by-side table of closed-loop evaluation summaries (``summary.json`` files of ``d2p-rl evaluate``).

``python -m d2p_rl.report LABEL=PATH [LABEL=PATH ...] [--out FILE.md]`` prints a Markdown table of DS,
RC, IS, completion rate and collisions overall and per scenario; ``make demo`` uses it for the
before/after (imitation vs PPO fine-tuning) table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def load_summaries(items: list[str]) -> dict[str, dict]:
    out = {}
    for item in items:
        label, sep, path = item.partition("=")
        if not sep:
            label, path = Path(item).parent.name, item
        p = Path(path)
        if p.is_dir():
            p = p / "summary.json"
        if not p.is_file():
            raise SystemExit(f"report: no summary at {p}")
        out[label] = json.loads(p.read_text())
    return out


def table(summaries: dict[str, dict]) -> str:
    """Markdown: one row per (label, scenario) plus the overall row of each label."""
    lines = ["| policy | scenario | routes | DS | RC | IS | completion | collisions |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]

    def row(label: str, scenario: str, b: dict) -> str:
        coll = b.get("collisions_vehicle", 0) + b.get("collisions_vru", 0) + b.get("collisions_static", 0)
        return (f"| {label} | {scenario} | {b['n_routes']} | {b['ds']:.2f} | {b['rc']:.2f} | {b['is']:.3f} | "
                f"{b.get('completion_rate', float('nan')):.2f} | {coll} |")

    for label, s in summaries.items():
        lines.append(row(label, "**all**", s))
        for scen, b in s.get("per_scenario", {}).items():
            lines.append(row(label, scen, b))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m d2p_rl.report", description=__doc__.splitlines()[0])
    parser.add_argument("summaries", nargs="+", help="LABEL=PATH to a summary.json (or its folder)")
    parser.add_argument("--out", type=Path, default=None, help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    text = table(load_summaries(args.summaries))
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
