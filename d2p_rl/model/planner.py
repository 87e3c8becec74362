"""The D2P planner ("Defer to Plan", the seed paper) and its baselines, built from a config by name.

``build_planner(cfg)`` picks the fusion strategy from :data:`~d2p_rl.model.fusion.FUSIONS` and the
planning head from :data:`~d2p_rl.model.decoder.HEADS`; ``forward`` has no branches on the variant.

Usage::

    planner = build_planner(load_planner_config("default"))
    out = planner(obs)                       # obs: the vehicle observation dict, batched (B, ...)
    out.waypoints                            # (B, T_f, 2) in the ego frame [m]

    road = planner.encode_road(rsu_bev[:1])  # one RSU message (1, T, C, H, W), encoded once ...
    out = planner(obs, road=road)            # ... and reused for the B vehicles that received it
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn

from d2p_rl.model.config import ConditionConfig, PlannerConfig
from d2p_rl.model.decoder import EGO, HEADS, ROAD, TARGET
from d2p_rl.model.ego_aux import EgoOccupancyHead
from d2p_rl.model.encoder import BEVEncoder
from d2p_rl.model.fusion import FUSIONS, RoadFeatures, grid_sizes
from d2p_rl.model.layers import init_weights
from d2p_rl.model.moe import MoE
from d2p_rl.model.motion import MotionNetwork
from d2p_rl.model.road_aux import RoadOccupancyHead
from d2p_rl.model.tokenizer import FlexibleTokenizer


@dataclass
class PlannerOutput:
    """What the planner returns; everything losses, PPO and the diagnostics need.

    - waypoints: (B, T_f, 2) ego-frame (x, y) [m], POLICY_DT apart.
    - router_logits: tokenizer name (``ego``, ``road``) -> (B, k, E) gate logits (empty without MoE).
    - expert_indices: tokenizer name -> (B, k, top_k) chosen experts.
    - fusion_attention: (B, T_f, 2) attention mass of each plan query on (ego, road) tokens, averaged
      over heads and layers (for the MLP head: its pooling weights); the rest is on the target token
      and earlier plan queries.
    - context: (B, S_c, d) tokens entering the head, [target; ego; road] (for a critic to reuse).
    - context_mask: (B, S_c) bool, False for tokens that must be ignored (road tokens when rsu_valid = 0).
    - token_types: (S_c,) long, ``TARGET`` / ``EGO`` / ``ROAD`` (d2p_rl.model.decoder).
    - road_occupancy: (B, n, h, w) logits of the auxiliary road-occupancy head (``PlannerConfig.road_aux``:
      which ego-grid cells hold the RSU's objects, read out of the road tokens), else None.
    - ego_occupancy: (B, n, h, w) logits of the auxiliary ego-occupancy head (``PlannerConfig.ego_aux``: which
      ego-grid cells hold the objects of the ego stream's input, read out of the ego tokens), else None.
    - ego_frame: (B, C, H, W) float, the newest frame of the ego stream's input raster as the fusion built it
      (for the late fusions with the RSU's objects merged in), from which :meth:`Planner.ego_aux_label` makes
      the head's label; None without the head.
    - modes: (B, K, T_f, 2) [m] every candidate plan of a head with ``decoder.n_modes`` K > 1 (``waypoints``
      is the best-scored one), else None; mode_logits: (B, K) their scores, else None.
    """

    waypoints: torch.Tensor
    router_logits: dict[str, torch.Tensor]
    expert_indices: dict[str, torch.Tensor]
    fusion_attention: torch.Tensor
    context: torch.Tensor
    context_mask: torch.Tensor
    token_types: torch.Tensor
    modes: torch.Tensor | None = None
    mode_logits: torch.Tensor | None = None
    road_occupancy: torch.Tensor | None = None
    ego_occupancy: torch.Tensor | None = None
    ego_frame: torch.Tensor | None = None


class ConditionEmbed(nn.Module):
    """The target token: embed(target / target_scale) + embed(command) + embed(speed / speed_scale)."""

    def __init__(self, cfg: ConditionConfig, d: int) -> None:
        super().__init__()
        self.target_scale, self.speed_scale = cfg.target_scale, cfg.speed_scale
        self.target = nn.Linear(2, d)
        self.command = nn.Linear(3, d, bias=False)
        self.speed = nn.Linear(1, d, bias=False)

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        B = obs["target"].shape[0]
        e = (
            self.target(obs["target"].reshape(B, 2) / self.target_scale)
            + self.command(obs["command"].reshape(B, 3))
            + self.speed(obs["speed"].reshape(B, 1) / self.speed_scale)
        )  # (B, d)
        return e[:, None, :]  # (B, 1, d)


class Planner(nn.Module):
    """Fusion strategy -> context tokens [target; ego; road] -> planning head -> :class:`PlannerOutput`."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.fusion = FUSIONS[cfg.fusion](cfg)
        self.condition = ConditionEmbed(cfg.condition, d)
        self.n_context = 1 + self.fusion.n_tokens
        self.head = HEADS[cfg.head](cfg.decoder, cfg.mlp_head, d, self.n_context, cfg.t_future)
        self.waypoint_scale = cfg.waypoint_scale
        self.road_aux = None
        if cfg.road_aux.channels:  # PlannerConfig checks that the fusion has road tokens
            self.road_aux = RoadOccupancyHead(cfg.road_aux.channels, cfg.road_tokenizer.n_tokens, d,
                                              self.fusion.ego_size)
        self.ego_aux = None
        if cfg.ego_aux.channels:
            self.ego_aux = EgoOccupancyHead(cfg.ego_aux.channels, cfg.ego_tokenizer.n_tokens, d,
                                            grid_sizes(cfg)["ego_motion"])
        init_weights(self)

    def encode_road(self, rsu_bev: torch.Tensor | None) -> RoadFeatures | None:
        """The per-RSU-message part of the road stream, (B_r, T, C, H, W) uint8 -> road features (or None
        for the single-agent planner). Pass the result as ``road=`` to ``forward``; B_r = 1 is shared by
        every vehicle of the batch."""
        return self.fusion.encode_road(rsu_bev)

    def forward(self, obs: Mapping[str, torch.Tensor], road: RoadFeatures | None = None) -> PlannerOutput:
        """obs: vehicle observations (``d2p_rl.spaces.VEHICLE_OBS_KEYS``), batched (B, ...). ``rsu_bev``
        may be omitted when ``road`` (from :meth:`encode_road`) is given or the planner is single-agent."""
        B = obs["bev"].shape[0]
        if road is None:
            road = self.encode_road(obs.get("rsu_bev"))
        streams = self.fusion(obs, road)  # tokens (B, n, d)
        target = self.condition(obs)  # (B, 1, d)
        context = torch.cat([target, streams.tokens], dim=1)  # (B, S_c, d)
        mask = torch.cat([streams.mask.new_ones(B, 1), streams.mask], dim=1)  # (B, S_c)
        types = torch.cat([streams.types.new_full((1,), TARGET), streams.types])  # (S_c,)
        with torch.autocast(context.device.type, enabled=False):  # waypoints in fp32 under mixed precision
            head = self.head(context.float(), mask, types)
        occupancy = None
        if self.road_aux is not None:
            occupancy = self.road_aux(streams.tokens[:, streams.types == ROAD])  # (B, n, h, w)
        ego_occupancy = ego_frame = None
        if self.ego_aux is not None:
            ego_occupancy = self.ego_aux(streams.tokens[:, streams.types == EGO])  # (B, n, h, w)
            ego_frame = streams.ego_input[:, -1]  # (B, C, H, W), a view of what the encoder read
        return PlannerOutput(
            waypoints=head.waypoints * self.waypoint_scale,
            router_logits=streams.router_logits,
            expert_indices=streams.expert_indices,
            fusion_attention=head.fusion_attention,
            context=context,
            context_mask=mask,
            token_types=types,
            modes=None if head.modes is None else head.modes * self.waypoint_scale,
            mode_logits=head.mode_logits,
            road_occupancy=occupancy,
            ego_occupancy=ego_occupancy,
            ego_frame=ego_frame,
        )

    def ego_aux_label(self, out: PlannerOutput) -> torch.Tensor:
        """The ego-occupancy head's target (B, n, h, w) for the batch ``out`` was computed on: the newest frame
        of the ego stream's input as the fusion built it (``out.ego_frame``; the late merge is not run again).
        Needs ``PlannerConfig.ego_aux``."""
        if self.ego_aux is None or out.ego_frame is None:
            raise ValueError("ego_aux_label needs a planner with PlannerConfig.ego_aux.channels set")
        return self.ego_aux.target(out.ego_frame)

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by role; every parameter is in exactly one group.

        ``decoder``: the planning head (AR decoder with plan queries, positions and waypoint head; or the
        MLP head). ``router``: the MoE gate linears of every tokenizer (empty without MoE). PPO fine-tunes
        these two. The rest: ``encoder`` (BEV encoders), ``motion`` (MotionNetworks), ``tokenizer``
        (tokenizers without their gates), ``condition`` (target / command / speed embedding), ``fusion``
        (what the fusion strategy adds: RSU age embedding, perception-stage weights), ``aux`` (the
        occupancy heads, trained by imitation only; empty without ``road_aux`` and ``ego_aux``).
        """
        owners: list[tuple[str, nn.Module]] = [("decoder", self.head), ("condition", self.condition)]
        for m in self.fusion.modules():
            if isinstance(m, MoE):
                owners.insert(0, ("router", m.gate))
            elif isinstance(m, BEVEncoder):
                owners.append(("encoder", m))
            elif isinstance(m, MotionNetwork):
                owners.append(("motion", m))
            elif isinstance(m, FlexibleTokenizer):
                owners.append(("tokenizer", m))
        owners.append(("fusion", self.fusion))
        for head in (self.road_aux, self.ego_aux):
            if head is not None:
                owners.append(("aux", head))
        groups: dict[str, list[nn.Parameter]] = {
            k: [] for k in ("decoder", "router", "encoder", "motion", "tokenizer", "condition", "fusion", "aux")
        }
        seen: set[int] = set()
        for group, module in owners:
            for p in module.parameters():
                if id(p) not in seen:
                    seen.add(id(p))
                    groups[group].append(p)
        return groups


def build_planner(cfg: PlannerConfig) -> Planner:
    """Build the planner a config names (validated by the config dataclasses and the modules' builders)."""
    if cfg.seed is not None:
        torch.manual_seed(cfg.seed)
    return Planner(cfg)
