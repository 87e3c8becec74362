"""Closed-loop evaluation on a benchmark: ``d2p-rl evaluate`` (DESIGN section 7).

A benchmark is a YAML file (``configs/eval/<name>.yaml`` or a path) of the form::

    routes: [{scenario: NAME, seed: INT}, ...]
    env: {...}        # optional env overrides
    channel: {...}    # optional V2X-link overrides

Each entry is one episode; every connected vehicle in it drives (and is scored on) its own route, so a
benchmark of E entries with N vehicles scores E x N routes per repetition. Metrics follow the CARLA
leaderboard: DS, RC and IS are means over routes of each. A route whose episode raises is reported as
failed with its error and the others continue.

With ``--out DIR`` each finished episode's rows are appended to ``DIR/routes.jsonl`` as it ends, so a killed
evaluation loses only the episodes under way and a stopped one nothing (SIGINT / SIGTERM cancel the episodes not
started and let those under way finish):
``d2p-rl evaluate --resume DIR`` runs the others with the recorded config and policy and writes the summary an
uninterrupted run would have written (every episode is seeded, so its rows do not depend on when it ran).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import OmegaConf
from tqdm import tqdm

from d2p_rl.config import (
    ConfigError,
    check_choice,
    check_out_dir,
    check_range,
    config_changes,
    config_root,
    merge_config,
    run_config,
    to_dict,
    to_yaml,
    write_text_atomic,
)
from d2p_rl.envs.config import ChannelConfig, EnvConfig
from d2p_rl.envs.core import COUNT_KEYS
from d2p_rl.envs.policies import POLICIES, MixedPolicy
from d2p_rl.envs.scenarios import SCENARIOS
from d2p_rl.envs.scoring import STATUS, aggregate
from d2p_rl.imitation.ensemble import EnsembleConfig
from d2p_rl.runtime import WorkerDied, run_pooled
from d2p_rl.signals import Interrupted, StopRequest

STATUS_NAMES = {v: k for k, v in STATUS.items()}


@dataclass
class BenchmarkRoute:
    scenario: str
    seed: int


@dataclass
class Benchmark:
    routes: list[BenchmarkRoute] = field(default_factory=list)
    env: dict[str, Any] = field(default_factory=dict)
    channel: dict[str, Any] = field(default_factory=dict)


@dataclass
class EvalConfig:
    """``d2p-rl evaluate``: which benchmark, which policy, how many repetitions and processes."""

    benchmark: str = "default"  # a name in configs/eval/ or a path to a YAML benchmark
    policy: str = "expert"  # a name in d2p_rl.envs.POLICIES
    episodes: int = 1  # repetitions of every benchmark route (episode e uses seed + e * SEED_STRIDE)
    workers: int = 1  # processes running routes in parallel
    env: EnvConfig = field(default_factory=EnvConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)  # trained planners only (--checkpoint)
    # a policy name (d2p_rl.envs.POLICIES) that drives every connected vehicle but `vehicle_0` (each scenario's
    # subject), which the evaluated policy or checkpoint then drives alone: "" = it drives them all. With traffic
    # the rows and scores are `vehicle_0`'s only: what one planner makes of what it sees, without the crashes
    # between copies of itself that do not coordinate (envs.policies.MixedPolicy)
    traffic: str = ""

    def __post_init__(self) -> None:
        check_range("episodes", self.episodes, 1)
        check_range("workers", self.workers, 1)
        check_choice("policy", self.policy, list(POLICIES))
        if self.traffic:
            check_choice("traffic", self.traffic, list(POLICIES))


SEED_STRIDE = 100_003  # seed offset between repetitions of a route
PROTAGONIST = "vehicle_0"  # each scenario's subject (envs.scenarios): its own summary block; with EvalConfig.traffic
# the one vehicle the evaluated policy drives


def load_benchmark(source: str) -> Benchmark:
    """A benchmark by name (``configs/eval/NAME.yaml``) or path, validated."""
    path = Path(source)
    if not (path.suffix in (".yaml", ".yml") or path.is_file()):
        path = config_root() / "eval" / f"{source}.yaml"
        if not path.is_file():
            names = sorted(p.stem for p in (config_root() / "eval").glob("*.yaml"))
            raise ConfigError(f"unknown benchmark '{source}'; available: {', '.join(names)} (or a YAML path)")
    elif not path.is_file():
        raise ConfigError(f"benchmark file not found: {path}")
    bench = merge_config(Benchmark, OmegaConf.load(path), origin=str(path))
    if not bench.routes:
        raise ConfigError(f"{path}: 'routes' is empty")
    for i, r in enumerate(bench.routes):
        if r.scenario not in SCENARIOS:
            raise ConfigError(f"{path}: routes[{i}].scenario='{r.scenario}' is not one of {', '.join(SCENARIOS)}")
    return bench


def resolve_env(cfg: EvalConfig, bench: Benchmark) -> tuple[dict, dict]:
    """Env and channel settings: the config's, then the benchmark's overrides (validated)."""
    env = {**to_dict(cfg.env), **bench.env}
    channel = {**to_dict(cfg.channel), **bench.channel}
    merge_config(EnvConfig, env, origin="benchmark env")
    merge_config(ChannelConfig, channel, origin="benchmark channel")
    return env, channel


PolicyFactory = Callable[[], Any]


def run_route(job: dict) -> list[dict]:
    """One benchmark episode; returns one row per vehicle route (`vehicle_0`'s only with traffic; or one failed row)."""
    from d2p_rl.envs import parallel_env

    base = {"scenario": job["scenario"], "seed": job["seed"], "episode": job["episode"]}
    try:
        env = parallel_env(channel=job["channel"], **{**job["env"], "scenario": job["scenario"]})
        policy = job["policy_factory"]()
        tested = {PROTAGONIST} if job.get("traffic") else None  # None: the policy drives every vehicle
        if tested is not None:
            policy = MixedPolicy(policy, POLICIES[job["traffic"]](), tested)
        obs, _ = env.reset(seed=job["seed"])
        policy.reset(env)
        comm = []
        while env.agents:
            obs, _, _, _, infos = env.step(policy.act(env, obs))
            if "rsu_0" in infos:
                comm.append(infos["rsu_0"]["comm_rate"])
        rows = []
        for a, v in env.vehicles.items():
            if tested is not None and a not in tested:
                continue
            sc = v.score
            rows.append({**base, "vehicle": a, "ds": sc.ds, "rc": sc.rc, "is": sc.infraction_score,
                         "status": sc.status, "distance_m": sc.distance_driven, "time_s": sc.time_s,
                         "mean_speed": sc.mean_speed,
                         **{f"collisions_{k}": sc.count(f"collision_{k}") for k in ("vehicle", "vru", "static")},
                         "offroad": sc.count("offroad"),
                         "collisions_passive": sc.passive_collisions,
                         "collisions_connected": sc.connected_collisions,
                         "comm_rate": float(np.mean(comm)) if comm else 0.0, "error": ""})
        return rows
    except Exception as err:  # a failing route is reported, the benchmark goes on
        return [{**base, "vehicle": "", "ds": math.nan, "rc": math.nan, "is": math.nan, "status": "failed",
                 "distance_m": 0.0, "time_s": 0.0, "mean_speed": 0.0, **dict.fromkeys(COUNT_KEYS, 0), "comm_rate": 0.0,
                 "error": f"{type(err).__name__}: {err} | {traceback.format_exc(limit=3)!r}"}]


PARTIAL = "routes.jsonl"  # an unfinished evaluation: a header line, then one line per finished episode
RESUME_MAY_CHANGE = ("workers",)  # config keys a resumed evaluation may change (the rows do not depend on them)


def read_partial(path: Path) -> tuple[dict, dict[int, list[dict]], float]:
    """An unfinished evaluation's ``routes.jsonl``: its header, the rows of each finished episode by job index and
    the wall seconds spent so far. A torn last line (the process killed while writing it) is dropped: that episode
    runs again."""
    lines = path.read_text().splitlines()
    try:
        header = json.loads(lines[0])["header"]
    except (IndexError, ValueError, KeyError, TypeError):
        raise ConfigError(f"{path} is not an evaluation's {PARTIAL} (no header line)") from None
    done: dict[int, list[dict]] = {}
    wall = 0.0
    for n, line in enumerate(lines[1:], start=2):
        try:
            entry = json.loads(line)
        except ValueError:
            if n == len(lines):
                break
            raise ConfigError(f"{path}: line {n} is not JSON (only the last line may be torn)") from None
        done[entry["job"]] = entry["rows"]
        wall = entry["wall_s"]
    return header, done, wall


class OtherEvaluation(ConfigError):
    """The unfinished evaluation in a folder is not the one asked for (another planner, config or episode list)."""


def _resume_state(out: Path, cfg: EvalConfig, header: dict) -> tuple[dict, dict[int, list[dict]], float]:
    """The recorded header, finished episodes and wall seconds of the evaluation in ``out``, after checking that
    it is this one: the same policy (a checkpoint by its contents), the same config but :data:`RESUME_MAY_CHANGE`,
    the same episodes on the same env and channel settings (the benchmark file's included)."""
    path = out / PARTIAL
    if not path.is_file():
        finished = (out / "summary.json").is_file()
        raise ConfigError(f"--resume {out}: " + ("the evaluation there finished (summary.json); nothing to resume"
                                                 if finished else f"no {PARTIAL} there (not an evaluation folder)"))
    recorded, done, wall = read_partial(path)
    if "sha256" in header and "sha256" in recorded:  # first: another planner also draws other rasters (env.*)
        if recorded["sha256"] != header["sha256"]:
            raise OtherEvaluation(f"--resume {out}: the checkpoint {header['checkpoint']} is not the file it "
                                  f"evaluated ({recorded['checkpoint']}): another file's contents (sha256 "
                                  f"{header['sha256'][:12]} against {recorded['sha256'][:12]})")
    elif recorded.get("policy") != header["policy"] or "sha256" in header or "sha256" in recorded:
        raise OtherEvaluation(f"--resume {out}: it evaluated {recorded.get('policy')!r}, not {header['policy']!r}")
    changes = config_changes(run_config(out), cfg, RESUME_MAY_CHANGE)
    if changes:
        raise OtherEvaluation(f"--resume {out}: the config differs from the one the evaluation started with ("
                              + "; ".join(changes) + f"); only {', '.join(RESUME_MAY_CHANGE)} may change")
    for key in ("jobs", "env", "channel"):
        if recorded.get(key) != json.loads(json.dumps(header[key])):
            what = "episodes" if key == "jobs" else f"{key} settings"
            raise OtherEvaluation(f"--resume {out}: the benchmark's {what} differ from the ones recorded in {path} "
                                  f"(benchmark={cfg.benchmark}: was its file edited?)")
    return recorded, done, wall


def summarise(rows: list[dict]) -> dict:
    """Leaderboard aggregation overall and per scenario, plus infractions per km."""
    ok = [r for r in rows if r["status"] != "failed"]

    def block(rs: list[dict]) -> dict:
        agg = aggregate(rs)
        metres, seconds = sum(r["distance_m"] for r in rs), sum(r["time_s"] for r in rs)
        km = metres / 1000.0
        counts = {k: int(sum(r[k] for r in rs)) for k in COUNT_KEYS}
        infractions = counts["collisions_vehicle"] + counts["collisions_vru"] + counts["collisions_static"] + \
            counts["offroad"]
        return {**agg, "n_routes": len(rs), **counts, "km": km,
                "infractions_per_km": infractions / km if km > 0 else 0.0,
                # [m/s] distance over time driven, all routes pooled: how fast (or cautious) the planner drives
                "mean_speed": metres / seconds if seconds > 0 else 0.0,
                "completion_rate": float(np.mean([r["status"] == "arrived" for r in rs])) if rs else 0.0,
                "comm_rate": float(np.mean([r["comm_rate"] for r in rs])) if rs else 0.0}

    summary = block(ok)
    summary["n_failed"] = len(rows) - len(ok)
    summary["per_scenario"] = {s: block([r for r in ok if r["scenario"] == s])
                               for s in sorted({r["scenario"] for r in ok})}
    summary[PROTAGONIST] = block([r for r in ok if r["vehicle"] == PROTAGONIST])
    return summary


def print_table(summary: dict) -> None:
    head = (f"{'scenario':<20}{'routes':>7}{'DS':>8}{'RC':>8}{'IS':>7}{'compl.':>8}{'coll.':>7}{'passive':>8}"
            f"{'conn.':>7}{'inf/km':>8}{'m/s':>6}")
    print(head)
    print("-" * len(head))

    def row(name: str, b: dict) -> None:
        coll = b["collisions_vehicle"] + b["collisions_vru"] + b["collisions_static"]
        print(f"{name:<20}{b['n_routes']:>7}{b['ds']:>8.2f}{b['rc']:>8.2f}{b['is']:>7.3f}"
              f"{b['completion_rate']:>8.2f}{coll:>7}{b['collisions_passive']:>8}{b['collisions_connected']:>7}"
              f"{b['infractions_per_km']:>8.2f}{b['mean_speed']:>6.2f}")

    for name, b in summary["per_scenario"].items():
        row(name, b)
    print("-" * len(head))
    row("all", summary)
    if summary.get("traffic"):
        print(f"traffic: {summary['traffic']} drives every connected vehicle but {PROTAGONIST}; the rows are "
              f"{PROTAGONIST}'s")
    else:
        row(f"{PROTAGONIST} only", summary[PROTAGONIST])
    if summary["n_failed"]:
        print(f"{summary['n_failed']} route(s) failed: see routes.csv")
    if summary.get("ensemble"):
        e = summary["ensemble"]
        print(f"plans fused over time: window {e['window']}, decay {e['decay']}, fusion {e['fusion']} "
              "(ensemble.window=1 turns it off)")


def _ensemble_of(policy_factory: PolicyFactory) -> dict | None:
    """The temporal ensembling a policy factory drives with (recorded in the summary), None when none."""
    ens = getattr(policy_factory, "ensemble", None)
    return asdict(ens) if isinstance(ens, EnsembleConfig) and ens.enabled else None


def evaluate_policy(cfg: EvalConfig, policy_factory: PolicyFactory, out: Path | None = None,
                    label: str | None = None, resume: bool = False, stop: StopRequest | None = None,
                    source: dict[str, str] | None = None, resume_hint: str | None = None) -> dict:
    """Run the benchmark with any policy factory; write ``summary.json`` and ``routes.csv`` to ``out``.

    With ``out`` the finished episodes go to ``out/routes.jsonl`` as they end (removed once the summary is
    written); ``resume`` continues from it (:func:`_resume_state` checks that it is the same evaluation; the
    summary keeps the recorded policy label). ``stop`` (installed by the caller) ends the run when a signal asks:
    no episode starts after it, those under way finish and are kept; ``source`` identifies the policy in that
    file beyond ``label`` (a checkpoint's ``sha256``); ``resume_hint`` is how the stopped run goes on (by default
    ``d2p-rl evaluate --resume OUT``; ``imitate`` names its own run)."""
    check_out_dir(out)
    bench = load_benchmark(cfg.benchmark)
    env, channel = resolve_env(cfg, bench)
    jobs = [{"scenario": r.scenario, "seed": r.seed + e * SEED_STRIDE, "episode": e, "env": env,
             "channel": channel, "policy_factory": policy_factory, "traffic": cfg.traffic}
            for e in range(cfg.episodes) for r in bench.routes]
    label = label or cfg.policy
    header = {"policy": label, **(source or {}), "env": env, "channel": channel,
              "jobs": [[j["scenario"], j["seed"], j["episode"]] for j in jobs]}
    done: dict[int, list[dict]] = {}
    prior_s = 0.0
    log = None
    if out is not None:
        out = Path(out)
        if resume:
            recorded, done, prior_s = _resume_state(out, cfg, header)
            label = header["policy"] = recorded["policy"]  # e.g. the checkpoint as first spelt
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.yaml").write_text(to_yaml(cfg))
        lines = [{"header": header}, *({"job": i, "rows": r, "wall_s": prior_s} for i, r in sorted(done.items()))]
        write_text_atomic(out / PARTIAL, "".join(json.dumps(x) + "\n" for x in lines))  # a torn last line dropped
        log = open(out / PARTIAL, "a")  # noqa: SIM115 (closed below, also when stopped)
    elif resume:
        raise ConfigError("--resume needs the evaluation's folder")
    todo = [i for i in range(len(jobs)) if i not in done]

    def kept(what: str) -> str:
        """Where ``what`` (the finished episodes) is kept, and how to go on."""
        hint = resume_hint or f"d2p-rl evaluate --resume {out}"
        return f"{out / PARTIAL} holds {what}: continue with {hint}" if out is not None \
            else "nothing was written (no --out)"

    t0 = time.perf_counter()

    def record(i: int, r: list[dict]) -> None:
        done[i] = r
        if log is not None:
            log.write(json.dumps({"job": i, "rows": r, "wall_s": prior_s + time.perf_counter() - t0}) + "\n")
            log.flush()
        bar.update()

    def asked() -> bool:
        return stop is not None and stop.pending

    try:
        with tqdm(total=len(jobs), initial=len(done), desc=f"evaluate {label}", unit="route") as bar:
            if cfg.workers > 1 and todo:
                run_pooled(run_route, {i: jobs[i] for i in todo}, cfg.workers, record, asked,
                           what="an evaluation worker")
            else:
                for i in todo:
                    if asked():
                        break
                    record(i, run_route(jobs[i]))
    except KeyboardInterrupt:  # a second signal: stopped at once, the finished episodes kept all the same
        raise Interrupted(f"stopped at once after {len(done)} of {len(jobs)} episodes; {kept('them')}") from None
    except WorkerDied as err:
        raise WorkerDied(f"{err}; {kept('the finished episodes')}") from None
    finally:
        if log is not None:
            log.close()
    if len(done) < len(jobs):
        raise Interrupted(f"stopped by {stop.name if stop else 'request'} after {len(done)} of {len(jobs)} "
                          f"episodes; {kept('them')}")
    rows = [r for i in range(len(jobs)) for r in done[i]]
    summary = summarise(rows)
    summary.update({"benchmark": cfg.benchmark, "policy": label, "episodes": cfg.episodes,
                    "n_vehicles": env["n_vehicles"], "wall_s": prior_s + time.perf_counter() - t0,
                    "channel": channel, "ensemble": _ensemble_of(policy_factory), "traffic": cfg.traffic or None})
    print_table(summary)
    if out is not None:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        with open(out / "routes.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        (out / PARTIAL).unlink()
        print(f"wrote {out / 'summary.json'} and {out / 'routes.csv'}")
    return summary


def evaluate(cfg: EvalConfig, out: Path | None = None, policy: str | None = None, checkpoint: str | None = None,
             benchmark: str | None = None, episodes: int | None = None, workers: int | None = None,
             resume: str | None = None) -> dict:
    """``d2p-rl evaluate``: flags override the config's fields of the same name; ``checkpoint`` drives the
    vehicles with a trained planner instead of a scripted policy; ``resume`` is the folder of an interrupted
    evaluation to finish (its config.yaml, which the CLI loads, and its policy or checkpoint). SIGINT / SIGTERM
    stop the run after the episodes under way, keeping every finished one in ``--out``; a second signal at once."""
    if policy is not None and checkpoint is not None:
        raise ConfigError(f"--policy {policy} and --checkpoint {checkpoint}: give one (a scripted policy or a "
                          "planner checkpoint drives the vehicles)")
    if resume is not None:
        if out is not None and Path(out).resolve() != Path(resume).resolve():
            raise ConfigError(f"--resume {resume} continues the evaluation in that folder; --out {out} names another")
        out = Path(resume)
        if checkpoint is None and policy is None and (out / PARTIAL).is_file():
            checkpoint = read_partial(out / PARTIAL)[0].get("checkpoint")  # the recorded planner drives on
    updates = {k: v for k, v in {"policy": policy, "benchmark": benchmark, "episodes": episodes,
                                 "workers": workers}.items() if v is not None}
    if updates:
        cfg = merge_config(EvalConfig, {**asdict(cfg), **updates}, origin="evaluate flags")
    with StopRequest() as stop:
        if checkpoint is not None:
            return evaluate_checkpoint(cfg, checkpoint, out, label=f"checkpoint {checkpoint}",
                                       resume=resume is not None, stop=stop)
        return evaluate_policy(cfg, POLICIES[cfg.policy], out, resume=resume is not None, stop=stop)


def file_sha256(path: Path | str) -> str:
    """The hex SHA-256 of a file's bytes: which checkpoint an evaluation ran, whatever its path."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def evaluate_checkpoint(cfg: EvalConfig, checkpoint: Path | str, out: Path | None = None,
                        label: str | None = None, resume: bool = False, stop: StopRequest | None = None,
                        resume_hint: str | None = None) -> dict:
    """Run the benchmark with a trained planner driving every vehicle, its plans fused as ``cfg.ensemble`` says."""
    from d2p_rl.imitation.policy import CheckpointPolicyFactory, drawn_for

    factory = CheckpointPolicyFactory(checkpoint, cfg.ensemble)
    cfg = replace(cfg, env=drawn_for(cfg.env, factory.observation, f"evaluate: {checkpoint}"))
    source = ({"checkpoint": str(Path(checkpoint).resolve()), "sha256": file_sha256(checkpoint)}
              if out is not None else None)
    return evaluate_policy(cfg, factory, out, label=label, resume=resume, stop=stop, source=source,
                           resume_hint=resume_hint)


def evaluate_into(cfg: EvalConfig, checkpoint: Path | str, out: Path, label: str, stop: StopRequest | None = None,
                  resume_hint: str | None = None) -> dict:
    """:func:`evaluate_checkpoint` into ``out`` for a run that evaluates its own checkpoints (``imitate``'s closing
    evaluation, ``finetune``'s): the evaluation ``out`` holds unfinished (the run was stopped in it) is finished
    when it is this one, and started afresh when it is another (a resumed run given another benchmark; its
    ``routes.jsonl`` is then replaced)."""
    if (Path(out) / PARTIAL).is_file():
        try:
            return evaluate_checkpoint(cfg, checkpoint, out, label=label, resume=True, stop=stop,
                                       resume_hint=resume_hint)
        except OtherEvaluation as err:
            warnings.warn(f"{Path(out) / PARTIAL} is another evaluation ({err}): evaluating afresh", stacklevel=2)
    return evaluate_checkpoint(cfg, checkpoint, out, label=label, stop=stop, resume_hint=resume_hint)
