"""``d2p-rl`` command line: a registry of subcommands, each a thin call into a library function.

Every command has the same shape (DESIGN section 1)::

    d2p-rl CMD [--config NAME|PATH] [--out DIR] [key=value ...]

NAME is a YAML file under ``configs/<CMD>/`` (``default`` when omitted; every command ships ``smoke``),
and ``key=value`` overrides are checked against the command's typed schema. Commands with a target
(``bench env``, ``bench planner``) read ``configs/bench/<target>/``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from d2p_rl.config import CheckpointError, ConfigError, load_config
from d2p_rl.runtime import tune_allocator


@dataclass(frozen=True)
class Command:
    """A registered subcommand: its config schema and runner, as ``module:attribute`` paths.

    The runner is called as ``runner(cfg, out=Path | None, **flags)`` and returns a JSON-able summary;
    ``flags`` are the command's own options (``--resume``, ``--policy``...), given as argparse keyword
    arguments keyed by the flag name. Paths are imported lazily so that ``d2p-rl --help`` stays fast.
    """

    help: str
    schema: str
    runner: str
    config_dir: str
    flags: dict[str, dict[str, Any]] = field(default_factory=dict)


COMMANDS: dict[str, Command] = {
    "render": Command("write a GIF/MP4 of an episode (top-down view, optional rasters)",
                      "d2p_rl.envs.render:RenderConfig", "d2p_rl.envs.render:render_episode", "render",
                      flags={"--checkpoint": {"default": None,
                                              "help": "a planner checkpoint (.pt) to drive every vehicle with"}}),
    "collect": Command("roll out the expert and write an imitation dataset (memory-mapped TensorDict)",
                       "d2p_rl.imitation.collect:CollectConfig", "d2p_rl.imitation.collect:collect", "collect",
                       flags={"--resume": {"action": "store_true",
                                           "help": "continue an interrupted collection in --out (its "
                                           "config.yaml unless --config; overrides on top)"}}),
    "imitate": Command("train the planner by L1 imitation (collects its dataset first unless --data)",
                       "d2p_rl.imitation.train:ImitateConfig", "d2p_rl.imitation.train:imitate", "imitate",
                       flags={"--data": {"default": None, "help": "an existing dataset folder"},
                              "--resume": {"default": None, "help": "a run folder to continue from its last.pt, "
                                           "with its config.yaml and dataset (overrides on top)"}}),
    "finetune": Command("PPO fine-tuning of the AR decoder and MoE routers of a planner checkpoint (torchrl)",
                        "d2p_rl.finetune.config:FinetuneConfig", "d2p_rl.finetune.train:finetune", "finetune",
                        flags={"--algo": {"default": None, "help": "on-policy algorithm from the registry (ppo)"},
                               "--checkpoint": {"default": None, "help": "the planner checkpoint to start from"},
                               "--resume": {"default": None, "help": "a run folder to continue from its "
                                            "last.pt, with its config.yaml (overrides on top)"},
                               "--workers": {"default": None, "type": int,
                                             "help": "collector processes (MultiSyncCollector when > 1)"}}),
    "evaluate": Command("closed-loop benchmark of a policy: DS/RC/IS per scenario, summary.json, routes.csv",
                        "d2p_rl.evaluate:EvalConfig", "d2p_rl.evaluate:evaluate", "evaluate", flags={
                            "--policy": {"default": None, "help": "a scripted policy by its registry name, "
                                         "e.g. expert (a wrong name lists them all)"},
                            "--checkpoint": {"default": None, "help": "a planner checkpoint (.pt) to drive with"},
                            "--benchmark": {"default": None, "help": "benchmark name in configs/eval/ or a path"},
                            "--episodes": {"default": None, "type": int, "help": "repetitions of every route"},
                            "--workers": {"default": None, "type": int, "help": "parallel processes"},
                            "--resume": {"default": None, "help": "the --out folder of an interrupted evaluation "
                                         "to finish: its config.yaml and policy, its finished episodes kept"},
                        }),
    "probe": Command("how far a planner's plans move when the road users the RSU shows first are erased",
                     "d2p_rl.probe:ProbeConfig", "d2p_rl.probe:probe", "probe",
                     flags={"--checkpoint": {"default": None, "help": "the planner checkpoint (.pt) to probe"}}),
    "bench env": Command("steps/s of stock highway-env vs ours, with our per-step breakdown",
                         "d2p_rl.envs.bench:BenchEnvConfig", "d2p_rl.envs.bench:bench_env", "bench/env"),
    "bench planner": Command("per-stage planner latency and training samples/s per model config",
                             "d2p_rl.model.bench:BenchPlannerConfig", "d2p_rl.model.bench:bench_planner",
                             "bench/planner"),
}


def _resolve(path: str):
    module, attr = path.split(":")
    return getattr(importlib.import_module(module), attr)


def available_commands() -> dict[str, Command]:
    """Registered commands whose implementation is importable (only commands that work are listed)."""
    out = {}
    for name, cmd in COMMANDS.items():
        module = cmd.runner.split(":")[0]
        try:
            if importlib.util.find_spec(module) is not None:
                out[name] = cmd
        except ModuleNotFoundError:
            continue
    return out


def build_parser(commands: dict[str, Command]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="d2p-rl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="CMD")
    groups: dict[str, argparse._SubParsersAction] = {}
    for name, cmd in commands.items():
        head, _, target = name.partition(" ")
        if target:
            if head not in groups:
                p = sub.add_parser(head, help=f"{head} targets: see 'd2p-rl {head} -h'")
                groups[head] = p.add_subparsers(dest="target", metavar="TARGET")
            p = groups[head].add_parser(target, help=cmd.help)
        else:
            p = sub.add_parser(name, help=cmd.help)
        p.add_argument("--config", default=None, help="config NAME under configs/ or a YAML path "
                       "(default: default)")
        p.add_argument("--out", default=None, type=Path, help="output directory or file")
        for flag, kwargs in cmd.flags.items():
            p.add_argument(flag, **kwargs)
        p.add_argument("overrides", nargs="*", help="key=value overrides checked against the schema")
    return parser


def config_source(config: str | None, resume: Any = None) -> str | None:
    """The config a command loads: ``--config`` when given, else a resumed run's own ``RUN/config.yaml`` (so
    ``--resume RUN`` continues the run that was started, the command line's overrides on top of it), else the
    command's ``default``."""
    if config is None and isinstance(resume, (str, Path)) and (Path(resume) / "config.yaml").is_file():
        return str(Path(resume) / "config.yaml")
    return config


def run_command(name: str, config: str | None = None, overrides: Sequence[str] = (),
                out: Path | None = None, **flags: Any):
    """Load ``name``'s config and call its runner; what the CLI and tests both use."""
    cmd = COMMANDS[name]
    resume = flags.get("resume")
    run = out if resume is True else resume  # collect's --resume continues the dataset in --out
    cfg = load_config(_resolve(cmd.schema), cmd.config_dir, config_source(config, run), overrides)
    return _resolve(cmd.runner)(cfg, out=out, **flags)


def _flag_values(cmd: Command, args: argparse.Namespace) -> dict[str, Any]:
    return {flag.lstrip("-").replace("-", "_"): getattr(args, flag.lstrip("-").replace("-", "_"))
            for flag in cmd.flags}


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse ``argv`` with the ``key=value`` overrides allowed anywhere among the flags.

    argparse gives a ``nargs="*"`` positional only the first run of positionals, so ``imitate a=1 --data D b=2``
    would reject ``b=2``; the leftover ``key=value`` tokens are appended to the overrides in the order given (a
    later one wins, as on the command line), anything else is still an unrecognised argument."""
    args, extra = parser.parse_known_args(argv)
    stray = [tok for tok in extra if tok.startswith("-") or "=" not in tok]
    if stray or (extra and not hasattr(args, "overrides")):
        parser.error(f"unrecognized arguments: {' '.join(stray or extra)}")
    if extra:
        args.overrides = [*args.overrides, *extra]
    return args


def main(argv: Sequence[str] | None = None) -> int:
    commands = available_commands()
    parser = build_parser(commands)
    args = parse(parser, argv)
    if not args.command:
        parser.print_help()
        return 2
    name = args.command + (f" {args.target}" if getattr(args, "target", None) else "")
    if name not in commands:  # a command with targets, given none (exits 2 with the usage)
        targets = [n.partition(" ")[2] for n in commands if n.startswith(f"{args.command} ")]
        parser.error(f"'{args.command}' needs a target; choose one of: {', '.join(targets)}")
    try:
        tune_allocator()
        run_command(name, args.config, args.overrides, args.out, **_flag_values(commands[name], args))
    except ConfigError as err:
        print(f"d2p-rl {name}: config error: {err}", file=sys.stderr)
        return 2
    except CheckpointError as err:  # a missing, unreadable or mismatched checkpoint: its message, not a traceback
        print(f"d2p-rl {name}: checkpoint error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # an Interrupted run says what it saved and how to continue
        print(f"d2p-rl {name}: interrupted" + (f": {err}" if str(err) else ""), file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
