"""Checkpoints: atomic writes, versions, and loading that names mismatched keys.

A checkpoint is a dict saved with ``torch.save``: ``model`` (state dict), ``model_config`` (plain dict
of the PlannerConfig), optimiser / scheduler state where training wrote them, counters, and
``versions``. Writes go to a temporary file in the same folder and are renamed into place, so a killed
run never leaves a truncated checkpoint.
"""

from __future__ import annotations

import os
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
from torch import nn

from d2p_rl.config import CheckpointError  # defined there, torch-free, so that the CLI can report it


def versions() -> dict[str, str]:
    """Versions of the packages a checkpoint depends on."""
    out = {}
    for name in ("d2p-rl", "torch", "torchrl", "tensordict", "highway-env", "pettingzoo", "gymnasium"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def save_checkpoint(path: Path | str, payload: dict[str, Any]) -> Path:
    """``torch.save`` to a temporary sibling, then ``os.replace``: atomic on POSIX filesystems."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        torch.save({**payload, "versions": versions()}, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Load a checkpoint onto the CPU."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # truncated or foreign files
        raise CheckpointError(f"cannot read checkpoint {path} (not a file torch.save wrote, or cut short): {err}"
                              ) from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path} holds a {type(ckpt).__name__}, not a checkpoint (a dict of weights, config...)")
    return ckpt


def load_state_strict(model: nn.Module, state: dict[str, torch.Tensor], what: str = "checkpoint") -> None:
    """``load_state_dict`` that fails with the names of missing, unexpected and reshaped keys."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    reshaped = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or reshaped:
        def show(keys: list[str]) -> str:
            return ", ".join(keys[:6]) + (f" (+{len(keys) - 6} more)" if len(keys) > 6 else "")

        parts = []
        if missing:
            parts.append(f"missing keys: {show(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {show(unexpected)}")
        if reshaped:
            parts.append("shape mismatch: " + show([f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
                                                    for k in reshaped]))
        raise CheckpointError(f"{what} does not match this model config; " + "; ".join(parts))
    model.load_state_dict(state)
