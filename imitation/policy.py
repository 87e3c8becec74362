"""A trained planner as an env policy: batched observations of the live vehicles in, waypoints out
(fused over time by :class:`~d2p_rl.imitation.ensemble.PlanEnsemble` when asked)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch

from d2p_rl import spaces as S
from d2p_rl.checkpoint import load_checkpoint, load_state_strict
from d2p_rl.config import CheckpointError, ConfigError, merge_config
from d2p_rl.envs.world import pose_of
from d2p_rl.imitation.ensemble import EnsembleConfig, PlanEnsemble
from d2p_rl.model import build_planner
from d2p_rl.model.config import PlannerConfig

E = TypeVar("E")

# How the rasters a planner reads are drawn (the env keys that change observations, not the scene): recorded
# in every planner checkpoint from its training data; checkpoints written before it was recorded drew them so.
# intent is the env's default, which datasets that do not set it were collected with (those older than the
# `intents` channel have one RSU channel fewer and do not load).
DEFAULT_OBSERVATION: dict[str, float | str] = {"vru_margin": 0.0, "route_priority": 0.0,  # [m], [0-1]
                                               "intent": "none", "intent_horizon": 30.0, "intent_width": 2.0}  # [m]


def observation_value(key: str, value: object) -> float | str:
    """``value`` of observation setting ``key`` as its ``DEFAULT_OBSERVATION`` type (floats for sizes, names)."""
    return type(DEFAULT_OBSERVATION[key])(value)


def format_observation(value: float | str) -> str:
    """An observation setting as a config override reads it (``1`` for 1.0, names as they are)."""
    return f"{value:g}" if isinstance(value, float) else str(value)


def observation_settings(ckpt: dict) -> dict[str, float | str]:
    """The env settings a checkpoint's planner was trained to read (``DEFAULT_OBSERVATION`` keys)."""
    unknown = sorted(set(ckpt.get("observation", {})) - set(DEFAULT_OBSERVATION))
    if unknown:
        raise CheckpointError(f"the checkpoint's planner was trained on rasters drawn with {', '.join(unknown)}, which "
                              f"this version does not draw (it knows {', '.join(DEFAULT_OBSERVATION)})")
    return {**DEFAULT_OBSERVATION, **{k: observation_value(k, v) for k, v in ckpt.get("observation", {}).items()}}


def _mismatch(observation: dict[str, float | str], env_config) -> dict[str, float | str]:
    """The keys of ``observation`` that ``env_config`` draws otherwise, with the env's value."""
    def differs(have: float | str, want: float | str) -> bool:
        return abs(have - want) > 1e-9 if isinstance(want, float) else have != want
    have = {k: observation_value(k, getattr(env_config, k)) for k in observation}
    return {k: have[k] for k, want in observation.items() if differs(have[k], want)}


def check_observation(observation: dict[str, float | str], env_config, what: str) -> None:
    """Raise when ``env_config`` draws rasters other than those ``observation`` describes: a planner trained
    on pedestrians drawn 2.6 m wide would read a 0.6 m one as nothing."""
    bad = _mismatch(observation, env_config)
    if bad:
        key, have = next(iter(bad.items()))
        want = format_observation(observation[key])
        raise ConfigError(f"{what} was trained on rasters drawn with env.{key}={want}; this env draws "
                         f"env.{key}={format_observation(have)} (pass env.{key}={want})")


def drawn_for(env_config: E, observation: dict[str, float | str], what: str) -> E:
    """``env_config`` drawing the rasters as ``observation`` says (the env a planner trained on them must drive
    in); says so on stdout when that changes a setting."""
    if not _mismatch(observation, env_config):
        return env_config
    print(f"{what} was trained on rasters drawn with "
          + ", ".join(f"env.{k}={format_observation(v)}" for k, v in observation.items()) + "; the env draws them so")
    return replace(env_config, **observation)


def planner_from_checkpoint(path: Path | str) -> tuple[torch.nn.Module, dict]:
    """Rebuild the planner a checkpoint was trained with and load its weights."""
    ckpt = load_checkpoint(path)
    if "model" not in ckpt or "model_config" not in ckpt:
        raise CheckpointError(f"{path} is not a planner checkpoint (needs 'model' and 'model_config')")
    planner = build_planner(merge_config(PlannerConfig, ckpt["model_config"], origin=f"{path}: model_config"))
    load_state_strict(planner, ckpt["model"], what=str(path))
    planner.eval()
    return planner, ckpt


def batch_observations(obs: dict[str, dict[str, np.ndarray]], agents: list[str],
                       device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Stack the vehicle observations of ``agents`` into (B, ...) tensors."""
    return {k: torch.as_tensor(np.stack([obs[a][k] for a in agents])).to(device) for k in S.VEHICLE_OBS_KEYS}


class PlannerPolicy:
    """Drives every live vehicle with one planner (deterministic: the predicted waypoints, fused over time
    when ``ensemble`` is enabled)."""

    def __init__(self, planner: torch.nn.Module, device: torch.device | str = "cpu",
                 ensemble: EnsembleConfig | None = None, observation: dict[str, float | str] | None = None,
                 name: str = "the planner") -> None:
        self.planner = planner.to(device).eval()
        self.device = device
        self.ensemble = PlanEnsemble(ensemble) if ensemble is not None and ensemble.enabled else None
        self.observation = dict(DEFAULT_OBSERVATION if observation is None else observation)
        self.name = name

    @classmethod
    def from_checkpoint(cls, path: Path | str, device: str = "cpu",
                        ensemble: EnsembleConfig | None = None) -> PlannerPolicy:
        planner, ckpt = planner_from_checkpoint(path)
        return cls(planner, device, ensemble, observation_settings(ckpt), name=str(path))

    def reset(self, env) -> None:
        check_observation(self.observation, env.config, self.name)
        if self.ensemble is not None:
            self.ensemble.reset()

    @torch.no_grad()
    def act(self, env, observations: dict) -> dict[str, np.ndarray]:
        agents = [a for a in env.agents if a in env.vehicles and a in observations]
        if not agents:
            return {}
        out = self.planner(batch_observations(observations, agents, self.device))
        wps = out.waypoints.float().cpu().numpy().astype(np.float32)
        limit = 0.99 * env.action_space(agents[0]).high.max()
        if not np.all(np.isfinite(wps)) or np.abs(wps).max() > limit:
            raise ValueError(f"planner produced waypoints outside the action space (max |w| = "
                             f"{np.nanmax(np.abs(wps)):.1f} m, limit {limit:.0f} m)")
        if self.ensemble is None:
            return dict(zip(agents, wps))
        return {a: self.ensemble(a, env.step_count, w, pose_of(env.vehicles[a].ego)) for a, w in zip(agents, wps)}


class CheckpointPolicyFactory:
    """Picklable factory (for evaluation worker processes) of a :class:`PlannerPolicy`."""

    def __init__(self, path: Path | str, ensemble: EnsembleConfig | None = None) -> None:
        self.path = str(path)
        self.ensemble = ensemble
        # fail here, in the parent process, on a bad checkpoint
        self.observation = observation_settings(planner_from_checkpoint(self.path)[1])

    def __call__(self) -> PlannerPolicy:
        return PlannerPolicy.from_checkpoint(self.path, ensemble=self.ensemble)
