"""Typed configuration: YAML files under ``configs/`` merged into dataclass schemas with OmegaConf.

Every command reads ``configs/<command>/<NAME>.yaml`` (or a path), merges it onto the command's
structured schema, then applies ``key=value`` overrides from the command line. Unknown keys and wrong
types fail at once with a :class:`ConfigError` naming the key and what is allowed; value checks live in
each schema's ``__post_init__`` and fail the same way.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
from collections.abc import Sequence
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
    except ValueError as err:  # __post_init__ checks
        raise ConfigError(f"{origin}: {err}") from None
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
