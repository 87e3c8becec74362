"""``d2p-rl finetune --algo ppo``: closed-loop RL fine-tuning of the planner's AR decoder and MoE routers.

One linear loop in the style of CleanRL / torchrl's ``mappo_ippo``, with its builders beside it:

    env (PettingZooWrapper + frozen planner features) -> actor (Gaussian over the planner's waypoints) ->
    critic -> collector (Collector, or MultiSyncCollector with --workers N) -> algorithm (--algo, e.g.
    ClipPPOLoss + GAE) -> loop: collect, update, log, checkpoint, evaluate on held-out routes.

Only the decoder, the routers and the waypoint log-std train (plus the critic); every other planner
weight has ``requires_grad = False`` before the loss is built and the optimiser only sees the trainable
ones. The run folder has the files of an imitation run: ``config.yaml``, ``metrics.csv`` (one row per
iteration), TensorBoard events (``tb/``), ``last.pt`` (every ``checkpoint_every`` iterations, atomic),
``best.pt`` (highest closed-loop DS on the evaluation benchmark, the imitation policy included as
iteration 0), ``eval/summary.json`` (the evaluation of ``best.pt``; each evaluation in ``eval/iter_NNNN``),
``summary.json`` and ``learning_curve.png``. Checkpoints hold ``model`` and ``model_config`` like imitation
checkpoints, so ``d2p-rl evaluate --checkpoint`` and :class:`~d2p_rl.imitation.policy.PlannerPolicy` drive
with them (deterministically: the mean waypoints).

Metric namespaces: ``rollout/`` (return and DS / RC / IS of the routes that finished in the batch),
``losses/`` (policy, value, entropy, approx_kl, clipfrac, explained_variance, grad_norm, anchor),
``policy/`` (log-std), ``moe/<tokenizer>/`` (router load per expert, entropy, coefficient of variation on
the batch's live vehicles), ``charts/`` (SPS = env steps per second of collection + update, collect_fps,
timings), ``eval/`` (closed-loop DS / RC / IS on the held-out benchmark).
"""

from __future__ import annotations

import copy
import csv
import json
import math
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm import tqdm

from d2p_rl.checkpoint import CheckpointError, save_checkpoint
from d2p_rl.config import (
    ConfigError,
    check_out_dir,
    load_config,
    merge_config,
    run_config,
    to_dict,
    to_yaml,
    warn_resume_changes,
)
from d2p_rl.envs.scoring import STATUS
from d2p_rl.evaluate import PARTIAL
from d2p_rl.finetune.algorithms import AlgoContext, OnPolicyAlgorithm, build_algorithm
from d2p_rl.finetune.config import FinetuneConfig
from d2p_rl.finetune.env import EnvFactory, check_disjoint_seeds
from d2p_rl.finetune.features import GROUP, PlannerSplit, freeze_for_finetuning
from d2p_rl.finetune.modules import build_actor, build_critic, build_policy, uses_held_noise
from d2p_rl.imitation.losses import router_stats
from d2p_rl.imitation.policy import drawn_for, observation_settings, planner_from_checkpoint
from d2p_rl.imitation.train import MetricsLog
from d2p_rl.model.planner import Planner
from d2p_rl.runtime import WorkerDied
from d2p_rl.signals import Interrupted, StopRequest

REQUIRED_METRICS = (
    "rollout/return", "rollout/ds", "rollout/rc", "rollout/is", "losses/policy", "losses/value", "losses/entropy",
    "losses/approx_kl", "losses/clipfrac", "losses/explained_variance", "charts/SPS", "losses/grad_norm",
    "policy/log_std",
)
"""Columns every ``metrics.csv`` row has (plus ``moe/<tokenizer>/...`` for each MoE tokenizer)."""


# --------------------------------------------------------------------------------------------------------
# builders


def apply_flags(cfg: FinetuneConfig, **flags: Any) -> FinetuneConfig:
    """Command-line flags (``algo``, ``checkpoint``, ``workers``) override the config fields of the same name;
    the result is re-validated."""
    updates = {k: v for k, v in flags.items() if v is not None}
    if not updates:
        return cfg
    return merge_config(FinetuneConfig, {**asdict(cfg), **updates}, origin="finetune flags")


load_planner = planner_from_checkpoint  # a planner checkpoint (imitation or fine-tuning) -> (planner, checkpoint)


def trainable_names(planner: Planner) -> list[str]:
    """Names of the parameters fine-tuning trains (after :func:`freeze_for_finetuning`)."""
    return [n for n, p in planner.named_parameters() if p.requires_grad]


def env_factories(cfg: FinetuneConfig, planner: Planner, model_config: dict, round_: int) -> list[EnvFactory]:
    """One env constructor per collector worker; each draws its episode seeds from its own stream."""
    state = {k: v.detach().clone() for k, v in planner.state_dict().items()}
    threads = cfg.worker_threads if cfg.workers > 1 else 0
    hold = cfg.ppo.noise_hold if uses_held_noise(cfg.ppo.exploration) else 0
    return [EnvFactory(to_dict(cfg.env), to_dict(cfg.channel), model_config, state,
                       (cfg.train_seed_start, cfg.train_seed_end), cfg.seed, worker=w, round=round_, threads=threads,
                       noise_hold=hold)
            for w in range(cfg.workers)]


def killed_workers(collector: Collector | MultiSyncCollector) -> list[int]:
    """The exit codes of the collector's worker processes that a signal ended (negative; none in-process)."""
    codes = []
    for p in getattr(collector, "procs", []):
        try:
            code = p.exitcode
        except ValueError:  # closed: torchrl ends and closes the others once one has died
            continue
        if code is not None and code < 0:
            codes.append(code)
    return codes


def build_collector(cfg: FinetuneConfig, factories: list[EnvFactory], policy) -> Collector | MultiSyncCollector:
    """``Collector`` in this process (``workers = 1``) or ``MultiSyncCollector`` over spawned workers."""
    if cfg.workers == 1:
        return Collector(factories[0](), policy, frames_per_batch=cfg.frames_per_batch, total_frames=-1,
                         auto_register_policy_transforms=False)
    # atomic: workers keep a private copy of the weights and see an update only after update_policy_weights_()
    return MultiSyncCollector(factories, policy, frames_per_batch=cfg.frames_per_batch, total_frames=-1,
                              cat_results="stack", num_threads=cfg.threads or None,
                              num_sub_threads=max(1, cfg.worker_threads),
                              weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})


# --------------------------------------------------------------------------------------------------------
# metrics


def route_metrics(batch: TensorDictBase) -> dict[str, float]:
    """Return and DS / RC / IS (leaderboard style: means over routes) of the vehicle routes that ended in
    the batch: steps where a vehicle was alive when it acted and is done after it."""
    alive = batch.get((GROUP, "mask")).reshape(-1)
    done = batch.get(("next", GROUP, "done")).reshape(-1)
    end = alive & done
    info = batch.get(("next", GROUP, "info"))

    def pick(key: str) -> torch.Tensor:
        return info.get(key).reshape(-1)[end].float()

    n = int(end.sum())
    out = {"rollout/routes": float(n)}
    if n == 0:
        out.update({k: math.nan for k in ("rollout/return", "rollout/ds", "rollout/rc", "rollout/is",
                                          "rollout/arrived", "rollout/crashed")})
        return out
    ret = batch.get(("next", GROUP, "episode_reward")).reshape(-1)[end]
    status = pick("status")
    out.update({"rollout/return": float(ret.mean()), "rollout/ds": float(pick("ds").mean()),
                "rollout/rc": float(pick("rc").mean()), "rollout/is": float(pick("is").mean()),
                "rollout/arrived": float((status == STATUS["arrived"]).float().mean()),
                "rollout/crashed": float((status == STATUS["crashed"]).float().mean())})
    return out


@torch.no_grad()
def router_metrics(split: PlannerSplit, batch: TensorDictBase) -> dict[str, float]:
    """Router load per expert, entropy and coefficient of variation per tokenizer, over the live vehicles of
    the batch with the routers as they are now (``moe/<tokenizer>/...``, as ``d2p-rl imitate`` logs)."""
    if not split.moe_names:
        return {}
    alive = batch.get((GROUP, "mask")).reshape(-1)
    feats = batch.get((GROUP, "features"))
    if not alive.any():
        return {}
    flat = {k: v.reshape(-1, *v.shape[batch.ndim + 1:])[alive] for k, v in feats.items()}
    out = split.head_from(flat)
    return router_stats(out.expert_indices, out.router_logits)


def plot_learning_curve(metrics_csv: Path, out_png: Path) -> None:
    """``learning_curve.png`` from ``metrics.csv``: training return / DS, held-out eval DS, PPO diagnostics and
    router balance against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(metrics_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return

    def series(key: str) -> tuple[np.ndarray, np.ndarray]:
        xs, ys = [], []
        for r in rows:
            v = r.get(key, "")
            if v not in ("", "nan") and r.get("charts/frames", "") != "":
                xs.append(float(r["charts/frames"]))
                ys.append(float(v))
        return np.asarray(xs), np.asarray(ys)

    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    ax = axes[0, 0]
    for key, label in (("rollout/ds", "train routes DS"), ("eval/ds", "held-out eval DS")):
        x, y = series(key)
        if len(x):
            ax.plot(x, y, "o-" if key.startswith("eval") else "-", label=label, alpha=0.9)
    ax.set_title("driving score")
    ax.set_xlabel("env steps")
    ax.legend()
    ax = axes[0, 1]
    x, y = series("rollout/return")
    if len(x):
        ax.plot(x, y)
    ax.set_title("mean return of finished routes")
    ax.set_xlabel("env steps")
    ax = axes[1, 0]
    for key in ("losses/approx_kl", "losses/clipfrac", "losses/explained_variance"):
        x, y = series(key)
        if len(x):
            ax.plot(x, y, label=key.split("/")[1])
    ax.set_title("PPO diagnostics")
    ax.set_xlabel("env steps")
    ax.legend()
    ax = axes[1, 1]
    for key in sorted({k for r in rows for k in r if k.startswith("moe/") and k.endswith("/cv")}):
        x, y = series(key)
        if len(x):
            ax.plot(x, y, label=f"{key.split('/')[1]} load CV")
    for key in sorted({k for r in rows for k in r if k.startswith("moe/") and k.endswith("/entropy")
                       and "token" not in k}):
        x, y = series(key)
        if len(x):
            ax.plot(x, y, "--", label=f"{key.split('/')[1]} router entropy")
    ax.set_title("router load balance")
    ax.set_xlabel("env steps")
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------------
# evaluation and checkpoints


def closed_loop_eval(cfg: FinetuneConfig, checkpoint: Path, out: Path, stop: StopRequest | None = None,
                     resume_hint: str | None = None) -> dict:
    """Evaluate the planner of ``checkpoint`` (deterministic) on the held-out benchmark; summary into ``out``. An
    unfinished evaluation of the same checkpoint in ``out`` (the run was stopped in it) is finished; ``stop`` ends it
    after the episodes under way (:func:`~d2p_rl.evaluate.evaluate_into`)."""
    from d2p_rl.evaluate import EvalConfig, evaluate_into

    ecfg = load_config(EvalConfig, "evaluate", cfg.eval_config,
                       [f"benchmark={cfg.eval_benchmark}", f"workers={cfg.eval_workers}"])
    return evaluate_into(ecfg, checkpoint, out, f"finetune {checkpoint.name}", stop, resume_hint)


def _eval_episodes(cfg: FinetuneConfig) -> int:
    from d2p_rl.evaluate import EvalConfig

    return load_config(EvalConfig, "evaluate", cfg.eval_config).episodes


def _default_out() -> Path:
    return Path("runs/finetune") / datetime.now().strftime("%Y%m%d-%H%M%S")


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state()}


# --------------------------------------------------------------------------------------------------------
# the run


# what a resumed run may change without a warning (RUN/config.yaml holds the rest): its budget, its resources, how
# often it saves, and eval_at_start (the run's starting policy was evaluated when it started)
RESUME_MAY_CHANGE = ("total_frames", "max_minutes", "workers", "threads", "worker_threads", "eval_workers",
                     "checkpoint_every", "eval_at_start")


def finetune(cfg: FinetuneConfig, out: Path | None = None, algo: str | None = None, checkpoint: str | None = None,
             resume: str | None = None, workers: int | None = None) -> dict:
    """Fine-tune a planner checkpoint in closed loop; see the module docstring. Returns the run summary.

    ``algo``, ``checkpoint`` and ``workers`` override the config fields of the same name; ``resume`` is a
    run folder to continue from its ``last.pt``, with the run's config (``RUN/config.yaml``) but for
    :data:`RESUME_MAY_CHANGE` (other changes are warned about).
    """
    cfg = apply_flags(cfg, algo=algo, checkpoint=checkpoint, workers=workers)
    if resume is not None:
        out = Path(resume)
        if not (out / "last.pt").is_file():
            raise CheckpointError(f"--resume {out}: no last.pt there")
        warn_resume_changes(out, run_config(out), cfg, RESUME_MAY_CHANGE)
    elif not cfg.checkpoint:
        raise ConfigError("finetune needs a starting planner: --checkpoint PATH (or checkpoint=PATH)")
    check_out_dir(out)
    out = Path(out) if out is not None else _default_out()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    if cfg.eval_benchmark:
        check_disjoint_seeds((cfg.train_seed_start, cfg.train_seed_end), cfg.eval_benchmark, _eval_episodes(cfg))

    # planner: frozen trunk, trainable decoder + routers; the imitation policy as the anchor's reference ------
    planner, ckpt = load_planner(out / "last.pt" if resume is not None else cfg.checkpoint)
    last = ckpt if resume is not None else None  # the run's own state: one read of last.pt
    out.mkdir(parents=True, exist_ok=True)  # once the inputs are good: a bad checkpoint leaves no run folder
    (out / "config.yaml").write_text(to_yaml(cfg))
    model_config = ckpt["model_config"]
    observation = observation_settings(ckpt)
    cfg = replace(cfg, env=drawn_for(cfg.env, observation, f"finetune: {cfg.checkpoint or out}"))
    init_checkpoint = last.get("init_checkpoint", "") if last is not None else cfg.checkpoint
    reference_planner = copy.deepcopy(planner)
    policy_params = freeze_for_finetuning(planner)
    names = trainable_names(planner)
    if last is not None:
        ref_state = reference_planner.state_dict()
        ref_state.update(last["reference"])
        reference_planner.load_state_dict(ref_state)
    for p in reference_planner.parameters():
        p.requires_grad_(False)
    reference = PlannerSplit(reference_planner)
    split = PlannerSplit(planner)

    # actor, critic, algorithm -------------------------------------------------------------------------
    actor = build_actor(split, cfg.ppo.init_std, cfg.ppo.learn_std, cfg.ppo.exploration)
    critic = build_critic(split, cfg.ppo.critic_hidden, cfg.ppo.critic_layers)
    policy = build_policy(actor)
    ctx = AlgoContext(actor=actor, critic=critic, split=split, reference=reference, policy_params=policy_params,
                      init_std=cfg.ppo.init_std)
    algorithm: OnPolicyAlgorithm = build_algorithm(cfg.algo, cfg, ctx)
    iteration, frames, best_ds, baseline_ds, elapsed = 0, 0, -math.inf, math.nan, 0.0
    if last is not None:
        if last.get("algo") != cfg.algo:
            raise CheckpointError(f"--resume {out}: last.pt was trained with algo {last.get('algo')!r}, "
                                  f"not {cfg.algo!r}")
        algorithm.load_state_dict(last["algo_state"])
        iteration, frames, best_ds = last["iteration"], last["frames"], last["best_ds"]
        baseline_ds, elapsed = last["baseline_ds"], last["elapsed_s"]
        torch.set_rng_state(last["rng"]["torch"])
        np.random.set_state(last["rng"]["numpy"])

    def payload() -> dict:
        named = dict(reference_planner.named_parameters())
        return {"model": planner.state_dict(), "model_config": model_config, "config": to_dict(cfg),
                "kind": "finetune", "algo": cfg.algo, "algo_state": algorithm.state_dict(),
                "reference": {n: named[n].detach().clone() for n in names}, "iteration": iteration,
                "frames": frames, "best_ds": best_ds, "baseline_ds": baseline_ds, "elapsed_s": elapsed,
                "init_checkpoint": init_checkpoint, "rng": _rng_state(), "observation": observation}

    log = MetricsLog(out, True)
    log.truncate(iteration)
    eval_dir = out / "eval"

    def evaluate(tag: int, resave: bool = True) -> dict[str, float]:
        """Closed-loop DS of the current planner (written as last.pt first, unless ``resave`` is off: a resumed run
        finishing the evaluation it was stopped in); keeps best.pt. Returns eval/ metrics. A stop ends it after
        the episodes under way; the resumed run finishes it."""
        nonlocal best_ds
        if resave:
            save_checkpoint(out / "last.pt", payload())
        res = closed_loop_eval(cfg, out / "last.pt", eval_dir / f"iter_{tag:04d}", stop,
                               f"d2p-rl finetune --resume {out}")
        if res["ds"] > best_ds:
            best_ds = res["ds"]
            save_checkpoint(out / "best.pt", {**payload(), "best_ds": best_ds})
            (eval_dir / "best.json").write_text(json.dumps({"iteration": tag, "frames": frames, **res}, indent=2))
        tqdm.write(f"iteration {tag}: held-out DS {res['ds']:.2f} (best {best_ds:.2f})")
        return {"eval/ds": res["ds"], "eval/rc": res["rc"], "eval/is": res["is"], "eval/n_routes": res["n_routes"],
                "eval/n_failed": res["n_failed"], "eval/best_ds": best_ds}

    # SIGINT / SIGTERM: the iteration under way (collection, update) finishes, last.pt is written and the run stops
    # as interrupted; --resume continues it (d2p_rl/signals.py). An evaluation stops after its episodes under way and
    # the resumed run finishes it. The collector's and the evaluation's worker processes leave Ctrl-C to this one
    # (d2p_rl.runtime.worker_init); a group-wide SIGTERM kills them, and the run stops at the last boundary.
    stop = StopRequest().install()

    def halt_if_asked() -> None:
        if stop.pending:  # written again even if the iteration just saved: an evaluation's last.pt predates best_ds
            save_checkpoint(out / "last.pt", payload())
            raise Interrupted(f"stopped by {stop.name} after iteration {iteration}; {out / 'last.pt'} holds it: "
                              "continue the run with --resume")

    budget_s = cfg.max_minutes * 60.0

    def finished() -> bool:
        return bool((cfg.total_frames and frames >= cfg.total_frames) or (budget_s and elapsed >= budget_s))

    # a resumed run stopped in an evaluation (its routes.jsonl is there) finishes it first, from last.pt as it was
    cut = last is not None and bool(cfg.eval_benchmark) and (eval_dir / f"iter_{iteration:04d}" / PARTIAL).is_file()

    def batches(collector: Collector | MultiSyncCollector) -> Iterator[TensorDictBase]:
        """The collector's batches. A worker that a signal killed (a group-wide SIGTERM, the OOM killer; torchrl says
        "At least one process failed") ends the run at the last iteration's boundary, last.pt written: the stop
        the signal asked for, or else :class:`WorkerDied` naming --resume."""
        it = iter(collector)
        while True:
            try:
                batch = next(it)
            except StopIteration:
                return
            except RuntimeError as err:
                if not killed_workers(collector):
                    raise
                halt_if_asked()
                save_checkpoint(out / "last.pt", payload())
                raise WorkerDied(f"a collector worker process died (exit codes {killed_workers(collector)}: killed "
                                 f"by a signal or out of memory); {out / 'last.pt'} holds iteration {iteration}: "
                                 "continue the run with --resume") from err
            yield batch

    collector: Collector | MultiSyncCollector | None = None
    bar = None
    try:
        if cfg.eval_benchmark and ((cfg.eval_at_start and last is None) or (cut and iteration == 0)):
            start = evaluate(0, resave=not cut)
            baseline_ds = start["eval/ds"]
            log.log(0, {**start, "charts/frames": 0, "charts/iteration": 0})
        elif cut:
            log.amend(iteration, evaluate(iteration, resave=False))
        halt_if_asked()
        if not finished():  # a resumed run that had used its budget only writes its closing files
            factories = env_factories(cfg, planner, model_config, round_=iteration)
            collector = build_collector(cfg, factories, policy)
            bar = tqdm(total=cfg.total_frames or None, initial=frames, desc=f"finetune {cfg.algo}", unit="frame")
            t_collect = time.perf_counter()
            for batch in batches(collector):
                collect_s = time.perf_counter() - t_collect
                iteration += 1
                n_frames = batch.numel()
                frames += n_frames
                metrics: dict[str, float] = route_metrics(batch)
                metrics.update(router_metrics(split, batch))
                t_update = time.perf_counter()
                metrics.update(algorithm.update(batch, iteration - 1))
                if not stop.pending:  # no next batch after a stop (and dead workers would not answer for a minute)
                    collector.update_policy_weights_()
                update_s = time.perf_counter() - t_update
                elapsed += collect_s + update_s
                metrics.update({"charts/SPS": frames / max(elapsed, 1e-9), "charts/collect_fps": n_frames / collect_s,
                                "charts/collect_s": collect_s, "charts/update_s": update_s, "charts/frames": frames,
                                "charts/iteration": iteration, "charts/workers": cfg.workers})
                done = finished()
                log.log(iteration, metrics)  # before an evaluation: a stop in it keeps the iteration's metrics
                if cfg.eval_benchmark and ((cfg.eval_every and iteration % cfg.eval_every == 0) or done):
                    log.amend(iteration, evaluate(iteration))
                elif iteration % cfg.checkpoint_every == 0 or done:
                    save_checkpoint(out / "last.pt", payload())
                bar.update(n_frames)
                bar.set_postfix(ds=f"{metrics['rollout/ds']:.1f}", kl=f"{metrics['losses/approx_kl']:.4f}",
                                sps=f"{metrics['charts/SPS']:.1f}")
                if done:
                    break
                halt_if_asked()
                t_collect = time.perf_counter()
    finally:
        stop.restore()
        if bar is not None:
            bar.close()
        if collector is not None:
            collector.shutdown()
        log.close()
    save_checkpoint(out / "last.pt", payload())
    if not cfg.eval_benchmark or not (out / "best.pt").is_file():
        shutil.copyfile(out / "last.pt", out / "best.pt")
    summary: dict[str, Any] = {"out": str(out), "algo": cfg.algo, "iterations": iteration, "frames": frames,
                               "train_s": elapsed, "sps": frames / max(elapsed, 1e-9), "workers": cfg.workers,
                               "baseline_ds": baseline_ds, "best_ds": best_ds if math.isfinite(best_ds) else None,
                               "init_checkpoint": init_checkpoint}
    if (eval_dir / "best.json").is_file():
        best = json.loads((eval_dir / "best.json").read_text())
        (eval_dir / "summary.json").write_text(json.dumps({**best, "baseline_ds": baseline_ds}, indent=2))
        summary["best_iteration"] = best["iteration"]
        summary["eval"] = {k: best[k] for k in ("ds", "rc", "is", "n_routes", "n_failed")}
    plot_learning_curve(out / "metrics.csv", out / "learning_curve.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary
