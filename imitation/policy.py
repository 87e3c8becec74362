"""A trained planner as an env policy: batched observations of the live vehicles in, waypoints out
(fused over time by :class:`~d2p_rl.imitation.ensemble.PlanEnsemble` when asked)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from d2p_rl import spaces as S
from d2p_rl.checkpoint import load_checkpoint, load_state_strict
from d2p_rl.config import merge_config
from d2p_rl.envs.world import pose_of
from d2p_rl.imitation.ensemble import EnsembleConfig, PlanEnsemble
from d2p_rl.model import build_planner
from d2p_rl.model.config import PlannerConfig


def planner_from_checkpoint(path: Path | str) -> tuple[torch.nn.Module, dict]:
    """Rebuild the planner a checkpoint was trained with and load its weights."""
    ckpt = load_checkpoint(path)
    if "model" not in ckpt or "model_config" not in ckpt:
        raise ValueError(f"{path} is not a planner checkpoint (needs 'model' and 'model_config')")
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
                 ensemble: EnsembleConfig | None = None) -> None:
        self.planner = planner.to(device).eval()
        self.device = device
        self.ensemble = PlanEnsemble(ensemble) if ensemble is not None and ensemble.enabled else None

    @classmethod
    def from_checkpoint(cls, path: Path | str, device: str = "cpu",
                        ensemble: EnsembleConfig | None = None) -> PlannerPolicy:
        return cls(planner_from_checkpoint(path)[0], device, ensemble)

    def reset(self, env) -> None:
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
        planner_from_checkpoint(self.path)  # fail here, in the parent process, on a bad checkpoint

    def __call__(self) -> PlannerPolicy:
        return PlannerPolicy.from_checkpoint(self.path, ensemble=self.ensemble)
