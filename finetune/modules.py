"""torchrl modules of fine-tuning: the Gaussian planner actor, the vehicle critic and the scripted RSU.

- Actor: ``ProbabilisticActor`` with ``IndependentNormal`` over the (T_f, 2) waypoints of each vehicle:
  loc = the planner's waypoints (recomputed from the frozen features by the trainable head, see
  :mod:`d2p_rl.finetune.features`), scale = exp(log_std) with a learnable state-independent log-std of
  shape (T_f, 2) initialised to ``log(init_std)``. ``event_dim=2`` makes one log-prob per vehicle (the
  sum over the 20 coordinates); ``tanh_loc=False``: waypoints reach ~20 m and must not be squashed.
  In deterministic mode the action is the mean, i.e. exactly the planner's waypoints (what
  ``PlannerPolicy`` and ``d2p-rl evaluate`` drive with).
- Exploration (``ppo.exploration``, :data:`EXPLORATION`; default ``held``): ``iid`` draws fresh noise at every policy
  step; ``held`` adds noise that the env draws once per ``ppo.noise_hold`` steps
  (:class:`~d2p_rl.finetune.env.HeldNoise`) and the actor reads from ``("vehicle", "noise")``
  (:class:`HeldNoiseNormal`). The follower low-pass filters a plan: it reads a speed from waypoints 1-3 and tracks it
  with a PID, so i.i.d. 0.2 s noise averages out before it changes where the car goes and the return hardly depends on
  it (the policy gradient is mostly noise). Held noise is a sustained perturbation (a plan ~0.35 m/s faster or slower,
  aimed a little aside, for 2 s) whose effect on the route shows in the return: temporally correlated exploration, as
  gSDE (Raffin et al. 2022) holds its noise matrix for n steps. The log-prob is the per-step marginal N(loc, scale),
  as in gSDE, so the PPO ratio, KL and the anchor are unchanged; the deterministic mode is the mean either way.
- Critic (:class:`VehicleCritic`): a small MLP of its own over the frozen planner features, not the
  planner's weights, so value learning cannot disturb the policy and the critic's input is stationary
  while the routers and decoder change. Input per vehicle: the masked mean of the frozen context tokens,
  the target token, and privileged training-time route state from the env infos (RC, IS, elapsed time,
  speed, remaining route length). The critic is used for training only, never at deployment, so
  privileged inputs are allowed (as in MAPPO's centralised critics) and make the DS-delta return
  predictable (it depends on how much of the route is left). GAE evaluates it on ``("next", ...)`` too:
  the env writes the same features and infos there, including a route's final observation.
- RSU (:class:`ScriptedRSU`): the env's scripted default, transmit every cell (an all-ones mask).
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor

from d2p_rl import spaces as S
from d2p_rl.config import check_choice
from d2p_rl.finetune.features import CONTEXT_KEY, GROUP, MASK_KEY, RSU_GROUP, PlannerSplit, moe_key

LOC_KEY = (GROUP, "loc")
NOISE_KEY = (GROUP, "noise")
SCALE_KEY = (GROUP, "scale")
ACTION_KEY = (GROUP, "action")
LOG_PROB_KEY = (GROUP, "action_log_prob")
VALUE_KEY = (GROUP, "state_value")
CRITIC_INFO = ("rc", "is", "time", "speed", "progress", "route_length")
"""Env info keys the critic reads (flat floats per vehicle, see ``d2p_rl.envs.core.INFO_KEYS``)."""
ROUTE_STATE_DIM = 6  # features of VehicleCritic.route_state
LOC_LIMIT = 50.0  # [m] the mean is clamped inside the env's +-60 m waypoint box (WAYPOINT_LIMIT)
LOG_STD_RANGE = (math.log(0.01), math.log(2.0))  # [log m]


def feature_keys(split: PlannerSplit) -> list[tuple[str, ...]]:
    """The td keys of the head's inputs, in the order of :class:`GaussianWaypoints`' arguments."""
    return [CONTEXT_KEY, MASK_KEY] + [moe_key(n) for n in split.moe_names]


class GaussianWaypoints(nn.Module):
    """Features -> (loc, scale) of the waypoint distribution: loc = trainable head's waypoints,
    scale = exp(log_std) broadcast to loc."""

    def __init__(self, split: PlannerSplit, init_std: float, learn_std: bool = True) -> None:
        super().__init__()
        self.split = split
        self.log_std = nn.Parameter(torch.full((S.T_FUTURE, 2), math.log(init_std)), requires_grad=learn_std)

    def forward(self, context: torch.Tensor, context_mask: torch.Tensor, *moe_inputs: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.split.head(context, context_mask, dict(zip(self.split.moe_names, moe_inputs)))
        loc = out.waypoints.clamp(-LOC_LIMIT, LOC_LIMIT)
        scale = self.log_std.clamp(*LOG_STD_RANGE).exp().expand_as(loc)
        return loc, scale


class HeldNoiseNormal(IndependentNormal):
    """``IndependentNormal`` whose random sample is ``loc + scale * noise`` for a standard-normal ``noise`` drawn
    outside (held by the env for several steps); density, entropy and mean are the Normal's."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, noise: torch.Tensor, **kwargs) -> None:
        super().__init__(loc, scale, **kwargs)
        if noise.shape != loc.shape:
            raise ValueError(f"held exploration noise has shape {tuple(noise.shape)}, the waypoint mean "
                             f"{tuple(loc.shape)}")
        self.noise = noise

    def rsample(self, sample_shape: torch.Size | tuple = ()) -> torch.Tensor:
        if tuple(sample_shape):
            raise ValueError("HeldNoiseNormal draws one sample (the env holds the noise); got sample_shape "
                             f"{tuple(sample_shape)}")
        base = self.base_dist
        return base.loc + base.scale * self.noise.to(base.loc.dtype)

    def sample(self, sample_shape: torch.Size | tuple = ()) -> torch.Tensor:
        with torch.no_grad():
            return self.rsample(sample_shape)


EXPLORATION: dict[str, tuple[type, dict[str, tuple[str, ...]]]] = {
    "iid": (IndependentNormal, {}),
    "held": (HeldNoiseNormal, {"noise": NOISE_KEY}),
}
"""Exploration name -> (distribution class, extra distribution inputs read from the td)."""


def uses_held_noise(exploration: str) -> bool:
    """Whether the env must write ``("vehicle", "noise")`` (:class:`~d2p_rl.finetune.env.HeldNoise`)."""
    return NOISE_KEY in EXPLORATION[exploration][1].values()


def build_actor(split: PlannerSplit, init_std: float, learn_std: bool = True, exploration: str = "iid"
                ) -> ProbabilisticActor:
    """The vehicle group's stochastic policy over the planner (see the module docstring)."""
    check_choice("exploration", exploration, sorted(EXPLORATION))
    dist_class, extra = EXPLORATION[exploration]
    net = GaussianWaypoints(split, init_std, learn_std)
    module = TensorDictModule(net, in_keys=feature_keys(split), out_keys=[LOC_KEY, SCALE_KEY])
    return ProbabilisticActor(
        module,
        in_keys={"loc": LOC_KEY, "scale": SCALE_KEY, **extra},
        out_keys=[ACTION_KEY],
        distribution_class=dist_class,
        distribution_kwargs={"event_dim": 2, "tanh_loc": False},
        return_log_prob=True,
        log_prob_key=LOG_PROB_KEY,
    )


def waypoint_net(actor: ProbabilisticActor) -> GaussianWaypoints:
    """The :class:`GaussianWaypoints` inside an actor built by :func:`build_actor`."""
    return actor.module[0].module


class VehicleCritic(nn.Module):
    """[masked mean of context tokens; target token; route state] -> LayerNorm -> MLP -> V (one per vehicle)."""

    def __init__(self, d_model: int, hidden: int = 128, n_layers: int = 2) -> None:
        super().__init__()
        n_in = 2 * d_model + ROUTE_STATE_DIM
        layers: list[nn.Module] = [nn.LayerNorm(n_in)]
        c = n_in
        for _ in range(n_layers):
            layers += [nn.Linear(c, hidden), nn.Tanh()]
            c = hidden
        layers.append(nn.Linear(c, 1))
        self.mlp = nn.Sequential(*layers)

    @staticmethod
    def route_state(rc: torch.Tensor, is_: torch.Tensor, time: torch.Tensor, speed: torch.Tensor,
                    progress: torch.Tensor, route_length: torch.Tensor) -> torch.Tensor:
        """Infos -> O(1) features (..., 6): RC and IS fractions, elapsed time / 30 s, speed / 10 m/s, metres
        left / 100 m, and whether the row is a live route (route_length > 0)."""
        left = (route_length - progress).clamp_min(0.0) / 100.0
        return torch.stack([rc / 100.0, is_, time / 30.0, speed / 10.0, left, (route_length > 0).to(rc.dtype)],
                           dim=-1)

    def forward(self, context: torch.Tensor, context_mask: torch.Tensor, rc: torch.Tensor, is_: torch.Tensor,
                time: torch.Tensor, speed: torch.Tensor, progress: torch.Tensor, route_length: torch.Tensor
                ) -> torch.Tensor:
        w = context_mask.to(context.dtype)[..., None]  # (..., S_c, 1)
        pooled = (context * w).sum(-2) / w.sum(-2).clamp_min(1.0)  # (..., d)
        state = self.route_state(rc, is_, time, speed, progress, route_length)
        return self.mlp(torch.cat([pooled, context[..., 0, :], state], dim=-1))  # (..., 1)


def build_critic(split: PlannerSplit, hidden: int = 128, n_layers: int = 2) -> TensorDictModule:
    """The vehicle critic as a TensorDictModule writing ``("vehicle", "state_value")``."""
    info = [(GROUP, "info", k) for k in CRITIC_INFO]
    return TensorDictModule(VehicleCritic(split.d_model, hidden, n_layers), in_keys=[CONTEXT_KEY, MASK_KEY, *info],
                            out_keys=[VALUE_KEY])


class ScriptedRSU(nn.Module):
    """The RSU's scripted default policy: transmit every raster cell (mask of ones, (..., G, G))."""

    def forward(self, mask: torch.Tensor) -> torch.Tensor:
        return torch.ones(*mask.shape, S.RSU_MASK_GRID, S.RSU_MASK_GRID, device=mask.device)


def build_policy(actor: ProbabilisticActor) -> TensorDictSequential:
    """What the collector runs: the vehicle actor and the scripted RSU in one ``TensorDictSequential``."""
    rsu = TensorDictModule(ScriptedRSU(), in_keys=[(RSU_GROUP, "mask")], out_keys=[(RSU_GROUP, "action")])
    return TensorDictSequential(actor, rsu)
