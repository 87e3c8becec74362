"""The planner split at its frozen/trainable boundary: frozen features from observations, a trainable head.

PPO fine-tunes only the AR decoder (planning head) and the MoE routers (the gate linears of the
tokenizers' MoE layers); the BEV encoders, MotionNetworks, tokenizer pooling, the experts, the condition
embedding and the fusion extras stay frozen. Every fusion strategy adds a tokenizer's MoE output to its
pooled tokens and places the result in the context sequence additively (``tokens = pooled + MoE(norm(
pooled))``, plus the RSU age embedding for road tokens), so

    context(theta) = base + scatter_k(MoE_theta(x_k))

where ``base`` (the context minus every MoE output) and ``x_k`` (each MoE's input tokens) depend only on
frozen weights and the observation. :class:`PlannerSplit` computes ``(base, context_mask, x_k)`` once per
observation with the full planner (hooks on the MoE layers capture ``x_k`` and their outputs), and
recomputes waypoints from them with the current routers and decoder. The split is exact up to float
rounding for every fusion kind, with or without MoE, and for both heads (``tests/finetune`` checks it
against ``Planner.forward`` after the trainable weights changed).

Why: the frozen trunk (CNNs over 5 x 8 x 64 x 64 rasters) dominates the planner's cost, and PPO runs the
policy over every sample several times per iteration. Computing the features once, inside the env
(:class:`PlannerFeatures`, a torchrl transform, so collector workers do it in parallel and the ``next``
observations get them too, which GAE's critic evaluation needs), makes the update cost only that of the
MoE layers and the decoder, and drops the raw rasters from the collected batch (about 1 MB per frame).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform

from d2p_rl import spaces as S
from d2p_rl.model.decoder import EGO, ROAD
from d2p_rl.model.moe import MoE
from d2p_rl.model.planner import Planner

GROUP = "vehicle"
"""torchrl group of the connected vehicles (agents ``vehicle_i``)."""
RSU_GROUP = "rsu"
FEATURES = (GROUP, "features")
CONTEXT_KEY = (*FEATURES, "context")
MASK_KEY = (*FEATURES, "context_mask")
TOKEN_TYPE_OF = {"ego": EGO, "road": ROAD}
"""Router (tokenizer) name -> the context token type its tokens occupy."""


def moe_key(name: str) -> tuple[str, ...]:
    """Feature key of the input tokens of tokenizer ``name``'s MoE layer."""
    return (*FEATURES, f"moe_{name}")


def example_observation(batch: int = 1) -> dict[str, torch.Tensor]:
    """A valid all-zero vehicle observation batch (shapes of ``d2p_rl.spaces``)."""
    T = S.T_HIST
    return {
        "bev": torch.zeros(batch, T, len(S.EGO_CHANNELS), *S.EGO_GRID.shape, dtype=torch.uint8),
        "rsu_bev": torch.zeros(batch, T, len(S.RSU_CHANNELS), *S.RSU_GRID.shape, dtype=torch.uint8),
        "rsu_pose": torch.zeros(batch, 3),
        "past_poses": torch.zeros(batch, T, 3),
        "rsu_valid": torch.ones(batch, 1),
        "rsu_age": torch.zeros(batch, 1),
        "target": torch.zeros(batch, 2),
        "command": torch.eye(len(S.COMMANDS))[[1] * batch],
        "speed": torch.zeros(batch, 1),
    }


@dataclass
class HeadOutput:
    """waypoints (..., T_f, 2) [m]; per MoE tokenizer: router_logits (..., k, E), expert_indices (..., k, top_k)."""

    waypoints: torch.Tensor
    router_logits: dict[str, torch.Tensor]
    expert_indices: dict[str, torch.Tensor]


class PlannerSplit(nn.Module):
    """``features(obs)`` (frozen part, no grad) and ``head(features)`` (trainable part) of one planner.

    The MoE layers and the head are the planner's own modules (shared parameters): training the head
    trains the planner. ``moe_names`` are the tokenizers with a router (``ego``, ``road``; none for the
    ``no_moe`` ablation).
    """

    def __init__(self, planner: Planner) -> None:
        super().__init__()
        self.planner = planner
        self.moes = nn.ModuleDict()
        self.positions: dict[str, torch.Tensor] = {}
        self._discover()

    def _moe_modules(self) -> list[MoE]:
        return [m for m in self.planner.fusion.modules() if isinstance(m, MoE)]

    def _run(self, obs: Mapping[str, torch.Tensor]) -> tuple[object, dict[int, tuple[torch.Tensor, torch.Tensor]]]:
        """Full planner forward, capturing every MoE's (input, output y) by module id."""
        captured: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

        def hook(module: nn.Module, args: tuple, output) -> None:
            captured[id(module)] = (args[0], output.y)

        handles = [m.register_forward_hook(hook) for m in self._moe_modules()]
        try:
            out = self.planner(obs)
        finally:
            for h in handles:
                h.remove()
        return out, captured

    @torch.no_grad()
    def _discover(self) -> None:
        """Map each router name of ``PlannerOutput.router_logits`` to its MoE module and context positions."""
        obs = example_observation(1)
        captured_logits: dict[int, torch.Tensor] = {}

        def hook(module: nn.Module, args: tuple, output) -> None:
            captured_logits[id(module)] = output.router_logits

        modules = self._moe_modules()
        handles = [m.register_forward_hook(hook) for m in modules]
        try:
            out = self.planner(obs)
        finally:
            for h in handles:
                h.remove()
        by_id = {id(m): m for m in modules}
        for name, logits in out.router_logits.items():
            owner = [i for i, lg in captured_logits.items() if lg.data_ptr() == logits.data_ptr()]
            if len(owner) != 1 or name not in TOKEN_TYPE_OF:
                raise ValueError(f"cannot locate the MoE layer of router {name!r}; fine-tuning supports the "
                                 f"routers {sorted(TOKEN_TYPE_OF)} of d2p_rl.model.fusion")
            positions = torch.nonzero(out.token_types == TOKEN_TYPE_OF[name]).reshape(-1)
            if len(positions) != logits.shape[1]:
                raise ValueError(f"router {name!r} has {logits.shape[1]} tokens but the context has "
                                 f"{len(positions)} tokens of its type; its MoE output is not placed 1:1")
            self.moes[name] = by_id[owner[0]]
            self.positions[name] = positions
        self.n_context = out.context.shape[1]
        self.d_model = out.context.shape[2]
        self.register_buffer("token_types", out.token_types.clone(), persistent=False)

    @property
    def moe_names(self) -> list[str]:
        return list(self.moes.keys())

    def feature_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-agent shape of each feature: ``context`` (S_c, d), ``context_mask`` (S_c,), ``moe_<name>`` (k, d)."""
        shapes = {"context": (self.n_context, self.d_model), "context_mask": (self.n_context,)}
        for name, pos in self.positions.items():
            shapes[f"moe_{name}"] = (len(pos), self.d_model)
        return shapes

    @torch.no_grad()
    def features(self, obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Vehicle observations (B, ...) -> frozen features: ``context`` (B, S_c, d) without the MoE outputs,
        ``context_mask`` (B, S_c) and ``moe_<name>`` (B, k, d), the input tokens of each MoE layer."""
        out, captured = self._run(obs)
        B = out.context.shape[0]
        base = out.context.clone()
        feats: dict[str, torch.Tensor] = {}
        for name, moe in self.moes.items():
            x, y = captured[id(moe)]
            k = len(self.positions[name])
            base[:, self.positions[name]] -= y.reshape(B, k, -1)
            feats[f"moe_{name}"] = x.reshape(B, k, -1).clone()
        feats["context"] = base
        feats["context_mask"] = out.context_mask.clone()
        return feats

    def head(self, context: torch.Tensor, context_mask: torch.Tensor, moe_inputs: Mapping[str, torch.Tensor]
             ) -> HeadOutput:
        """Features with any leading batch dims (..., S_c, d) -> :class:`HeadOutput` with the same leading dims,
        using the current routers and decoder (differentiable)."""
        lead = context.shape[:-2]
        S_c, d = context.shape[-2:]
        ctx = context.reshape(-1, S_c, d)
        N = ctx.shape[0]
        logits: dict[str, torch.Tensor] = {}
        experts: dict[str, torch.Tensor] = {}
        for name, moe in self.moes.items():
            x = moe_inputs[name].reshape(N, -1, d)
            k = x.shape[1]
            ffn = moe(x.reshape(N * k, d))
            ctx = ctx.index_add(1, self.positions[name].to(ctx.device), ffn.y.reshape(N, k, d))
            logits[name] = ffn.router_logits.reshape(*lead, k, -1)
            experts[name] = ffn.expert_indices.reshape(*lead, k, -1)
        # The target token is always valid in real features (Planner.forward makes it so); forcing it here
        # keeps the all-zero features of departed vehicles finite (no fully masked attention row, whose NaN
        # would reach the gradients through the loss mask's torch.where).
        mask = torch.cat([torch.ones_like(context_mask[..., :1], dtype=torch.bool),
                          context_mask[..., 1:].bool()], dim=-1).reshape(N, S_c)
        out = self.planner.head(ctx, mask, self.token_types)
        waypoints = out.waypoints * self.planner.waypoint_scale
        return HeadOutput(waypoints.reshape(*lead, *waypoints.shape[-2:]), logits, experts)

    def head_from(self, feats: Mapping[str, torch.Tensor]) -> HeadOutput:
        """:meth:`head` on a mapping with the keys of :meth:`features`."""
        return self.head(feats["context"], feats["context_mask"],
                         {name: feats[f"moe_{name}"] for name in self.moe_names})


def freeze_for_finetuning(planner: Planner) -> list[nn.Parameter]:
    """Set ``requires_grad`` False on every planner parameter but the decoder and routers; return those."""
    groups = planner.param_groups()
    trainable = groups["decoder"] + groups["router"]
    keep = {id(p) for p in trainable}
    for p in planner.parameters():
        p.requires_grad_(id(p) in keep)
    return trainable


class PlannerFeatures(Transform):
    """Env transform: the vehicle group's raw observations -> :class:`PlannerSplit` features.

    Runs the frozen part of the planner on every vehicle whose observation is real (alive at reset; at a
    step, alive when it acted, so a route's final observation gets features too, for bootstrapping at
    the time limit) and writes ``("vehicle", "features", ...)``; other rows are zeros. With
    ``drop_raw=True`` the raw observations (rasters) of both groups are removed from the output.
    """

    def __init__(self, split: PlannerSplit, drop_raw: bool = True) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.split = split
        self.drop_raw = drop_raw

    def _features_into(self, td: TensorDictBase, rows: torch.Tensor) -> TensorDictBase:
        obs_td = td.get((GROUP, "observation"))
        n = obs_td.shape[0]
        shapes = self.split.feature_shapes()
        feats = {k: torch.zeros(n, *shape, dtype=torch.bool if k == "context_mask" else torch.float32)
                 for k, shape in shapes.items()}
        if rows.any():
            idx = torch.nonzero(rows).reshape(-1)
            obs = {k: obs_td.get(k)[idx] for k in S.VEHICLE_OBS_KEYS}
            for k, v in self.split.features(obs).items():
                feats[k][idx] = v.to(feats[k].dtype)
        for k, v in feats.items():
            td.set((*FEATURES, k), v)
        if self.drop_raw:
            td = td.exclude((GROUP, "observation"), (RSU_GROUP, "observation"))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        rows = tensordict_reset.get((GROUP, "mask")).clone()
        return self._features_into(tensordict_reset, rows)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        rows = tensordict.get((GROUP, "mask")).clone()
        return self._features_into(next_tensordict, rows)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._features_into(next_tensordict, next_tensordict.get((GROUP, "mask")).clone())

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        group = observation_spec[GROUP]
        n = group.shape[0]
        feats = Composite(shape=(n,))
        for k, shape in self.split.feature_shapes().items():
            if k == "context_mask":
                feats[k] = Binary(n=shape[-1], shape=(n, *shape), dtype=torch.bool)
            else:
                feats[k] = Unbounded(shape=(n, *shape), dtype=torch.float32)
        group["features"] = feats
        if self.drop_raw:
            del group["observation"]
            if "observation" in observation_spec[RSU_GROUP].keys():  # noqa: SIM118 (Composite has no `in`)
                del observation_spec[RSU_GROUP]["observation"]
        return observation_spec
