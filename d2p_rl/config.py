"""Typed configuration: YAML files under ``configs/`` merged into dataclass schemas with OmegaConf.

Every command reads ``configs/<command>/<NAME>.yaml`` (or a path), merges it onto the command's
structured schema, then applies ``key=value`` overrides from the command line. Unknown keys and wrong
types fail at once with a :class:`ConfigError` naming the key and what is allowed; value checks live in
each schema's ``__post_init__`` and fail the same way.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import os
import warnings
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException, ValidationError

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value, key or file is invalid; the message names it and what is allowed."""


class CheckpointError(ValueError):
    """A checkpoint cannot be used here; the message says why (e.g. which keys mismatch). Re-exported by
    :mod:`d2p_rl.checkpoint`; defined here, torch-free, so that the CLI can report it."""


def config_root() -> Path:
    """Folder holding ``<command>/<name>.yaml`` (the repo's ``configs/``, shipped as ``d2p_rl.configs``)."""
    return Path(str(importlib.resources.files("d2p_rl.configs")))


def available_configs(command: str) -> list[str]:
    """Names of the YAML configs shipped for ``command`` (e.g. ``"render"`` or ``"bench/env"``)."""
    folder = config_root() / command
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


def resolve_config_path(command: str, source: str | None) -> Path:
    """``source`` is a config NAME under ``configs/<command>/`` (default ``default``) or a YAML path."""
    source = source or "default"
    path = Path(source)
    if path.suffix in (".yaml", ".yml") or path.is_file():
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        return path
    candidate = config_root() / command / f"{source}.yaml"
    if not candidate.is_file():
        raise ConfigError(
            f"unknown config '{source}' for '{command}'; available: {', '.join(available_configs(command))}"
            " (or pass a path to a .yaml file)"
        )
    return candidate


def _allowed_keys(node: Any, full_key: str) -> list[str]:
    parent = node
    for part in full_key.split(".")[:-1]:
        if isinstance(parent, DictConfig) and part in parent:
            parent = parent[part]
        else:
            break
    return sorted(str(k) for k in parent) if isinstance(parent, DictConfig) else []


def _explain(err: OmegaConfBaseException, base: DictConfig, origin: str) -> ConfigError:
    key = getattr(err, "full_key", None) or "?"
    if isinstance(err, (ConfigKeyError, ConfigAttributeError)):
        allowed = _allowed_keys(base, key)
        return ConfigError(f"{origin}: unknown key '{key}'; allowed keys here: {', '.join(allowed)}")
    if isinstance(err, ValidationError):
        msg = str(err).splitlines()[0]
        return ConfigError(f"{origin}: invalid value for '{key}': {msg}")
    return ConfigError(f"{origin}: {str(err).splitlines()[0]} (key '{key}')")


def parse_overrides(overrides: Sequence[str]) -> list[str]:
    """Check that every override has the ``key=value`` form."""
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise ConfigError(f"override '{item}' is not of the form key=value (e.g. env.n_vehicles=3)")
    return list(overrides)


def merge_config(schema: type[T], data: dict | DictConfig | None = None, overrides: Sequence[str] = (),
                 origin: str = "config") -> T:
    """Merge ``data`` and dotted ``overrides`` onto ``schema`` and return a validated dataclass instance."""
    base = OmegaConf.structured(schema)
    try:
        merged = OmegaConf.merge(base, data) if data is not None else base
    except OmegaConfBaseException as err:
        raise _explain(err, base, origin) from None
    for item in parse_overrides(overrides):
        try:
            # ``key=`` sets an empty string (``eval_benchmark=`` skips the evaluation), not null
            dotted = f"{item}''" if item.endswith("=") else item
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist([dotted]))
        except OmegaConfBaseException as err:
            raise _explain(err, base, f"override '{item}'") from None
    try:
        obj = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        raise _explain(err, base, origin) from None
    except ConfigError:
        raise
    except ValueError as err:  # __post_init__ checks, whose messages start with the field: "dagger.rounds=11 ..."
        key = str(err).partition("=")[0]
        given = [item for item in overrides if item.partition("=")[0] == key]
        raise ConfigError(f"{err} (set by the override {given[-1]!r})" if given else f"{origin}: {err}") from None
    return obj  # type: ignore[return-value]


def load_config(schema: type[T], command: str, source: str | None = None, overrides: Sequence[str] = ()) -> T:
    """Load ``configs/<command>/<source>.yaml`` (or a path) onto ``schema``, then apply overrides."""
    path = resolve_config_path(command, source)
    try:
        data = OmegaConf.load(path)
    except Exception as err:  # yaml syntax errors
        raise ConfigError(f"{path}: cannot parse YAML: {err}") from None
    if data is None:
        data = OmegaConf.create({})
    return merge_config(schema, data, overrides, origin=str(path))


def to_yaml(cfg: Any) -> str:
    """Serialise a config dataclass (as written to a run's ``config.yaml``)."""
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def to_dict(cfg: Any) -> dict:
    """A config dataclass as a plain nested dict."""
    if dataclasses.is_dataclass(cfg):
        return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)  # type: ignore[return-value]
    return dict(cfg)


def check_choice(field: str, value: Any, allowed: Sequence[Any]) -> None:
    """Raise ValueError naming ``field`` when ``value`` is not one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{field}={value!r} is not allowed; choose one of: {', '.join(map(str, allowed))}")


def check_range(field: str, value: float, lo: float | None = None, hi: float | None = None) -> None:
    """Raise ValueError naming ``field`` when ``value`` lies outside ``[lo, hi]``."""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        lo_s = "-inf" if lo is None else lo
        hi_s = "inf" if hi is None else hi
        raise ValueError(f"{field}={value!r} is out of range; allowed: [{lo_s}, {hi_s}]")


def check_out_dir(out: Path | str | None, flag: str = "--out") -> None:
    """Raise ConfigError when ``out`` names an existing file: a command checks it before its work, which would
    otherwise fail only when it writes its results."""
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise ConfigError(f"{flag} {out} is a file, not a folder; choose another {flag}")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary sibling, then rename it over ``path``: a kill leaves the old file or the new
    one, never half of it (the text-file twin of ``checkpoint.save_checkpoint``)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config dict as ``{"dotted.key": value}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_changes(recorded: Mapping[str, Any], cfg: Any, free: Collection[str] = ()) -> list[str]:
    """Where ``cfg`` differs from a config recorded earlier (a run's ``config.yaml``, a dataset's manifest), as
    ``"key: old -> new"`` per dotted key outside ``free``, sorted. A field missing from the record (added to the
    schema after it was written) counts as its default, which keeps the old behaviour, so older runs and datasets
    stay comparable; values are compared as JSON stores them (tuples as lists)."""
    def flat(c: Any) -> dict[str, Any]:
        return flatten(json.loads(json.dumps(to_dict(c))))

    old = {**flat(type(cfg)()), **flatten(json.loads(json.dumps(dict(recorded))))}
    new = flat(cfg)
    keys = sorted(k for k in set(old) | set(new) if k not in free and old.get(k) != new.get(k))
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys]


def run_config(run: Path) -> dict[str, Any]:
    """The config a run was started with (``RUN/config.yaml``), as a plain dict; ConfigError when it is missing."""
    path = Path(run) / "config.yaml"
    if not path.is_file():
        raise ConfigError(f"--resume {run}: no config.yaml there (not a run folder, or its config was deleted)")
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True) or {}  # type: ignore[return-value]


def warn_resume_changes(run: Path, recorded: Mapping[str, Any], cfg: Any, free: Collection[str]) -> list[str]:
    """Warn, naming each key, when a resumed run continues with another config than the one it was started with
    (``recorded``, :func:`run_config`) outside ``free`` (budgets and resources, e.g. ``max_steps``, ``threads``):
    the result then equals an uninterrupted run of neither config. Continuing a run (or a copy of its finished
    rounds) with a changed loss is a way to branch it, so it is allowed, but never silent; ``d2p-rl CMD --resume
    RUN`` starts from ``RUN/config.yaml`` when no ``--config`` is given, so only the command line's overrides can
    differ. Returns the changes."""
    changes = config_changes(recorded, cfg, free)
    if changes:
        warnings.warn(f"--resume {run}: continuing with a config that differs from the run's "
                      f"({Path(run) / 'config.yaml'}): " + "; ".join(changes) + ". The result is not that of an "
                      f"uninterrupted run of either config (a resume may change {', '.join(sorted(free))} without "
                      "that)", UserWarning, stacklevel=3)
    return changes
