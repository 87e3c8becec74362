"""Side-by-side table of closed-loop evaluation summaries (``summary.json`` files of ``d2p-rl evaluate``).

``python -m d2p_rl.report LABEL=PATH [LABEL=PATH ...] [--out FILE.md]`` prints a Markdown table of DS,
RC, IS, completion rate and collisions overall and per scenario; ``make demo`` uses it for the
before/after (imitation vs PPO fine-tuning) table.

``--paired`` adds, for every policy after the first, its per-route difference from the first on the same
routes (from the ``routes.csv`` beside each summary): mean, standard error and 95 % interval, overall and
per scenario. Two planners on one benchmark share every route's seed, so the paired difference cancels
the route-to-route spread that dominates the standard error of each DS on its own. The vehicles of one
episode share a scene, so the standard error is clustered by episode rather than treating every vehicle as
independent.

``--seeds`` compares planners over training seeds: each PATH is a comma-separated list of evaluations, one per
training seed, in the same seed order for every label (``single=s0,s1,s2 d2p=d0,d1,d2``). For every policy after the
first it gives the paired difference at each seed and their mean, with the standard error over seeds and a
Student-t 95 % interval: the training seed, not the route, is the unit, since two runs of one recipe differ by more
than the route-to-route spread of one evaluation (results, sessions 23-46: -7.8 to +10.1 DS between seeds, against a
per-seed SE of 2.4-3.2). A claim that one recipe beats another is a claim about this mean.

``--outcomes`` adds how the routes ended (``routes.csv``): how many arrived, crashed, stood blocked, timed out or
deviated, and on how many a connected vehicle was in a collision with another connected vehicle, overall and per
scenario. Two planners with the same DS can lose it in opposite ways (jams at the give-way line or crashes
between copies of the planner, results sessions 40-44); the DS alone does not say which.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections import defaultdict
from pathlib import Path

ROUTE_KEY = ("scenario", "seed", "episode", "vehicle")
"""Columns of ``routes.csv`` that name one vehicle route of a benchmark."""
SUMMARY_KEYS = ("n_routes", "ds", "rc", "is")
"""What the table reads of a ``d2p-rl evaluate`` summary.json."""


def summary_path(item: str) -> tuple[str, Path]:
    """``LABEL=PATH`` (or ``PATH``, labelled by its folder) -> (label, path to summary.json)."""
    label, sep, path = item.partition("=")
    p = Path(path if sep else item)
    if not sep:
        label = p.name if p.is_dir() else p.parent.name
    return label, p / "summary.json" if p.is_dir() else p


def load_summaries(items: list[str]) -> dict[str, dict]:
    out = {}
    for item in items:
        label, p = summary_path(item)
        if not p.is_file():
            raise SystemExit(f"report: no summary at {p}")
        try:
            summary = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise SystemExit(f"report: {p} is not JSON ({err})") from None
        missing = [k for k in SUMMARY_KEYS if not isinstance(summary, dict) or k not in summary]
        if missing:
            nested = p.parent / "eval" / "summary.json"  # an imitate run's closing evaluation
            hint = f"; its closing evaluation is {nested}" if nested.is_file() else ""
            raise SystemExit(f"report: {p} is not a `d2p-rl evaluate` summary (no {', '.join(missing)}){hint}")
        out[label] = summary
    return out


def load_routes(summary: Path, metric: str = "ds") -> dict[tuple[str, ...], dict[str, str]]:
    """The ``routes.csv`` beside ``summary`` keyed by (scenario, seed, episode, vehicle); it must hold ``metric``."""
    path = summary.parent / "routes.csv"
    if not path.is_file():
        raise SystemExit(f"report: no routes.csv beside {summary} (--paired and --outcomes read it)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    missing = [k for k in (*ROUTE_KEY, metric) if rows and k not in rows[0]]
    if missing:
        raise SystemExit(f"report: {path} lacks the columns {missing}")
    return {tuple(r[k] for k in ROUTE_KEY): r for r in rows}


def paired_difference(base: dict[tuple[str, ...], dict[str, str]], other: dict[tuple[str, ...], dict[str, str]],
                      metric: str = "ds") -> dict[str, dict[str, float]]:
    """Per-route ``other - base`` of ``metric`` over the routes both ran without error, overall (``"all"``) and
    per scenario: ``n`` routes, ``base`` and ``other`` means, ``mean`` difference, its standard error clustered
    by episode (the vehicles of one scene are not independent) and the 95 % normal interval ``lo``-``hi``.

    Both evaluations must cover the same routes (the same benchmark, episodes and vehicles): a difference over
    different routes is not paired, so a mismatch raises and names the routes only one side has.
    """
    only = sorted(set(base) ^ set(other))
    if only:
        raise ValueError(f"paired comparison needs the same routes on both sides; {len(only)} route(s) are on one "
                         f"side only, e.g. {only[:3]} (same benchmark and episodes?)")
    groups: dict[str, list[tuple[tuple[str, ...], float, float]]] = defaultdict(list)
    for key in sorted(base):
        a, b = base[key], other[key]
        if a.get("error") or b.get("error"):
            continue
        x, y = float(a[metric]), float(b[metric])
        groups["all"].append((key, x, y))
        groups[key[0]].append((key, x, y))
    out = {}
    for name, items in groups.items():
        n = len(items)
        d = [y - x for _, x, y in items]
        mean = sum(d) / n
        clusters: dict[tuple[str, ...], float] = defaultdict(float)
        for (key, _, _), di in zip(items, d):
            clusters[key[:3]] += di - mean  # one cluster per episode: (scenario, seed, episode)
        c = len(clusters)
        se = math.sqrt(sum(v * v for v in clusters.values()) * c / (c - 1)) / n if c > 1 else math.nan
        out[name] = {"n": n, "episodes": c, "base": sum(x for _, x, _ in items) / n,
                     "other": sum(y for _, _, y in items) / n, "mean": mean, "se": se,
                     "lo": mean - 1.96 * se, "hi": mean + 1.96 * se}
    return out


def scenario_rows(per_scenario: dict[str, dict]) -> list[tuple[str, dict]]:
    """``(row name, value)`` of a per-scenario mapping with an ``"all"`` key: the overall row first (named
    ``**all**``), then the scenarios in name order; the row order of the paired and outcome tables."""
    return [("**all**", per_scenario["all"]), *sorted((k, v) for k, v in per_scenario.items() if k != "all")]


def paired_table(items: list[str], metric: str = "ds") -> str:
    """Markdown: the paired difference of every policy after the first from the first, overall and per scenario."""
    (base_label, base_path), *others = [summary_path(i) for i in items]
    if not others:
        raise SystemExit("report --paired: give at least two summaries (the first is the baseline)")
    base = load_routes(base_path, metric)
    lines = [f"| policy | vs | scenario | routes | {metric} base | {metric} policy | difference | SE | 95 % interval |",
             "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    for label, path in others:
        try:
            diff = paired_difference(base, load_routes(path, metric), metric)
        except ValueError as err:
            raise SystemExit(f"report --paired: {label} vs {base_label}: {err}") from None
        for name, r in scenario_rows(diff):
            lines.append(f"| {label} | {base_label} | {name} | {r['n']} | {r['base']:.2f} | {r['other']:.2f} | "
                         f"{r['mean']:+.2f} | {r['se']:.2f} | [{r['lo']:+.2f}, {r['hi']:+.2f}] |")
    return "\n".join(lines)


def across_seeds(pairs: list[tuple[Path, Path]], metric: str = "ds") -> dict[str, dict]:
    """The paired difference ``other - base`` of each training seed's evaluations (``pairs``: one (base, other)
    summary pair per seed), overall (``"all"``) and per scenario: ``seeds`` (the per-seed means), their
    ``mean``, the standard error over seeds ``se`` and the Student-t 95 % interval ``lo``-``hi`` (``nan`` with one
    seed), and the ``base`` / ``other`` means over seeds."""
    from scipy.stats import t as student_t

    per_seed = [paired_difference(load_routes(b, metric), load_routes(o, metric), metric) for b, o in pairs]
    names = set(per_seed[0])
    if any(set(p) != names for p in per_seed):
        raise ValueError(f"every seed's evaluations must hold the same scenarios; they hold "
                         f"{[sorted(p) for p in per_seed]}")
    out = {}
    for name in names:
        d = [p[name]["mean"] for p in per_seed]
        n = len(d)
        mean = sum(d) / n
        se = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1) / n) if n > 1 else math.nan
        half = float(student_t.ppf(0.975, n - 1)) * se if n > 1 else math.nan
        out[name] = {"seeds": d, "mean": mean, "se": se, "lo": mean - half, "hi": mean + half,
                     "base": sum(p[name]["base"] for p in per_seed) / n,
                     "other": sum(p[name]["other"] for p in per_seed) / n}
    return out


def seeds_table(items: list[str], metric: str = "ds") -> str:
    """Markdown: for every policy after the first, its paired difference from the first at each training seed and
    over seeds (:func:`across_seeds`); each item is ``LABEL=PATH,PATH,...``, one evaluation per seed."""
    runs = []
    for item in items:
        label, _, paths = item.partition("=")
        runs.append((label, [summary_path(p)[1] for p in paths.split(",") if p]))
    (base_label, base), *others = runs
    if not others or any(not paths for _, paths in runs):
        raise SystemExit("report --seeds: give LABEL=PATH,PATH,... for at least two policies (the first is the "
                         "baseline)")
    lines = [f"| policy | vs | scenario | seeds | {metric} base | {metric} policy | difference | SE over seeds | "
             "95 % interval (t) | per seed |", "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- | --- |"]
    for label, paths in others:
        if len(paths) != len(base):
            raise SystemExit(f"report --seeds: {label} has {len(paths)} evaluations, {base_label} {len(base)}; "
                             "give one per training seed, in the same order")
        try:
            diff = across_seeds(list(zip(base, paths)), metric)
        except ValueError as err:
            raise SystemExit(f"report --seeds: {label} vs {base_label}: {err}") from None
        for name, r in scenario_rows(diff):
            lines.append(f"| {label} | {base_label} | {name} | {len(r['seeds'])} | {r['base']:.2f} | {r['other']:.2f} "
                         f"| {r['mean']:+.2f} | {r['se']:.2f} | [{r['lo']:+.2f}, {r['hi']:+.2f}] | "
                         f"{' / '.join(f'{x:+.2f}' for x in r['seeds'])} |")
    return "\n".join(lines)


OUTCOMES = ("arrived", "crashed", "blocked", "timeout", "deviated")
"""The route endings of ``envs.scoring`` (``STATUS`` less ``running``), in the order the outcome table lists them."""


def outcome_counts(routes: list[dict[str, str]]) -> dict[str, dict[str, int]]:
    """Per scenario and overall (``"all"``): routes per ending (``OUTCOMES``), routes that ended in error, the
    route count, and ``connected``, the routes with a collision between two connected vehicles."""
    out: dict[str, dict[str, int]] = defaultdict(lambda: dict.fromkeys((*OUTCOMES, "error", "connected", "n"), 0))
    for r in routes:
        for name in ("all", r["scenario"]):
            c = out[name]
            c["n"] += 1
            if r.get("error"):
                c["error"] += 1
                continue
            if r["status"] not in OUTCOMES:
                raise ValueError(f"routes.csv: status {r['status']!r} of {tuple(r[k] for k in ROUTE_KEY)} is not one "
                                 f"of {list(OUTCOMES)}")
            c[r["status"]] += 1
            c["connected"] += float(r.get("collisions_connected") or 0) > 0
    return dict(out)


def outcome_table(items: list[str]) -> str:
    """Markdown: how each evaluation's routes ended, overall and per scenario (``outcome_counts``)."""
    lines = [f"| policy | scenario | routes | {' | '.join(OUTCOMES)} | error | connected crash |",
             "| --- | --- | ---: |" + " ---: |" * (len(OUTCOMES) + 2)]
    for label, path in (summary_path(i) for i in items):
        routes = list(load_routes(path, "status").values())
        try:
            counts = outcome_counts(routes)
        except ValueError as err:
            raise SystemExit(f"report --outcomes: {label}: {err}") from None
        for name, c in scenario_rows(counts):
            lines.append(f"| {label} | {name} | {c['n']} | {' | '.join(str(c[o]) for o in OUTCOMES)} | {c['error']} | "
                         f"{c['connected']} |")
    return "\n".join(lines)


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
    parser.add_argument("--paired", action="store_true",
                        help="add the per-route difference of every policy from the first (routes.csv beside each)")
    parser.add_argument("--metric", default="ds", choices=["ds", "rc", "is", "mean_speed", "time_s"],
                        help="metric of --paired and --seeds (mean_speed [m/s] and time_s [s] need evaluations made "
                             "since they were added to routes.csv)")
    parser.add_argument("--outcomes", action="store_true",
                        help="add how the routes ended: arrived / crashed / blocked / timeout / deviated, and the "
                             "routes with a crash between connected vehicles (routes.csv beside each)")
    parser.add_argument("--seeds", action="store_true",
                        help="each PATH is PATH,PATH,...: one evaluation per training seed, in the same order for "
                             "every label; prints the paired difference from the first at each seed and over seeds")
    args = parser.parse_args(argv)
    if args.seeds:
        if args.outcomes or args.paired:
            parser.error("--seeds prints its own table; --paired and --outcomes take one evaluation per label")
        text = seeds_table(args.summaries, args.metric)
    else:
        text = table(load_summaries(args.summaries))
        if args.outcomes:
            text += "\n\n" + outcome_table(args.summaries)
        if args.paired:
            text += "\n\n" + paired_table(args.summaries, args.metric)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
