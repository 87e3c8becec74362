"""Where the RSU's information meets the ego's: the four fusion strategies the planner is built from.

Each strategy turns a batch of vehicle observations (``d2p_rl.spaces`` shapes) into context tokens for
the planning head, and splits the RSU side into ``encode_road`` (the part that depends only on the RSU
message, computed once and reused for every vehicle that received it) and ``forward`` (the per-vehicle
part: pose warp onwards). Picked by ``PlannerConfig.fusion`` from :data:`FUSIONS`:

- ``planning`` (D2P, the paper): two streams. Road: encoder -> purification -> MotionNetwork in the RSU
  frame -> warp into the ego grid -> road tokenizer; ego: encoder -> MotionNetwork -> ego tokenizer. The
  decoder fuses the token sets. The road MotionNetwork runs in the RSU frame, before the warp (DESIGN
  section 4 lists warp before MotionNetwork): the RSU is static, so its history is already aligned in its
  own frame, pose noise then only moves the finished motion map, and the whole road stream up to the warp
  is shared by every vehicle receiving the same message.
- ``perception`` (CoDriving-like): warped road features are fused into the ego BEV features with fixed
  learned per-channel weights, normalised over the agents that cover each cell; one stream after that.
- ``late``: RSU object layers (vehicles, VRUs, vx, vy) are warped into the ego raster and merged; one
  stream.
- ``planning_late``: D2P whose ego stream reads the ego raster with the RSU's objects merged in as ``late``
  does (an object the RSU sees and the ego does not is drawn where the ego would see it), besides the road
  stream fused at the planning stage. Our rasters are object-level (the paper's RSU sends LiDAR BEV
  features), so a pedestrian the RSU sees is one 1 m pixel that the road stream's 4 m cells and 4 purified
  channels dilute; merged, it reaches the ego stream at full resolution. Measured in session 11 (results): it
  leans on the RSU more than ``planning`` but drives no better (``full`` -3.72 DS, SE 1.85).
- ``none``: the ego stream alone (single-agent baseline).

``rsu_valid = 0`` removes the road contribution exactly: the pose is zeroed before warping (garbage or
NaN poses cannot leak), warped maps are zeroed, road tokens are masked out of every attention key, and
perception-stage weights fall back to the ego alone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from d2p_rl import spaces
from d2p_rl.model.config import EncoderConfig, PlannerConfig
from d2p_rl.model.decoder import EGO, ROAD
from d2p_rl.model.encoder import BEVEncoder, Occupancy, raster_to_float
from d2p_rl.model.layers import output_size
from d2p_rl.model.motion import MotionNetwork
from d2p_rl.model.purify import PURIFIERS, NoPurification
from d2p_rl.model.tokenizer import FlexibleTokenizer, TokenizerOut
from d2p_rl.model.warp import PoseWarp, latency_shift, nearest_source_index, pose_in_frame

VELOCITY_ZERO = spaces.VELOCITY_CODE_ZERO / 255.0
"""Float value of v = 0 in a velocity layer (``d2p_rl.spaces``: v is stored as 128 + v * 127 / scale)."""
HALF = spaces.OBJECT_HALF
"""The largest uint8 raster value at or below 0.5 once divided by 255: a pixel holds an object above it."""

RoadFeatures = torch.Tensor | tuple[torch.Tensor, ...]
"""What a fusion's ``encode_road`` returns and its ``forward`` takes back as ``road``."""


class StreamTokens(NamedTuple):
    """tokens (B, n, d); mask (B, n) bool, True = valid; types (n,) EGO / ROAD; router outputs by
    tokenizer name: logits (B, k, E) and expert indices (B, k, top_k); ego_input (B, T, C, H, W) float, the
    raster the ego stream's encoder read (for the late fusions with the RSU's objects merged in): the
    ego-occupancy head's label is made from its newest frame (``d2p_rl.model.ego_aux``)."""

    tokens: torch.Tensor
    mask: torch.Tensor
    types: torch.Tensor
    router_logits: dict[str, torch.Tensor]
    expert_indices: dict[str, torch.Tensor]
    ego_input: torch.Tensor


def _router(outs: Mapping[str, TokenizerOut]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    logits = {name: o.router_logits for name, o in outs.items() if o.router_logits is not None}
    experts = {name: o.expert_indices for name, o in outs.items() if o.expert_indices is not None}
    return logits, experts


def rsu_link(obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """valid (B,) bool from ``rsu_valid``, and ``rsu_pose`` (B, 3) zeroed where not valid (so a garbage or
    NaN pose of a missing message cannot reach the warp)."""
    valid = obs["rsu_valid"].reshape(-1) > 0.5  # (B,)
    pose = torch.where(valid[:, None], obs["rsu_pose"], torch.zeros_like(obs["rsu_pose"]))  # (B, 3)
    return valid, pose


class Stream(nn.Module):
    """Per-agent-type front end: raster (B, T, C_raw, H, W) float -> [features; occupancy] maps
    (B, T, C + n_occ, h, w); ``purify`` acts on the features only."""

    def __init__(
        self,
        cfg_encoder: EncoderConfig,
        channel_names: Sequence[str],
        occupancy: Sequence[str],
        purify: nn.Module,
        max_pool: Sequence[str] = (),
    ) -> None:
        super().__init__()
        self.encoder = BEVEncoder(cfg_encoder, len(channel_names))
        factor = 1
        for s in cfg_encoder.strides:
            factor *= s
        self.occupancy = Occupancy(channel_names, occupancy, factor, max_pool)
        self.purify = purify
        self.out_channels = self.encoder.out_channels + self.occupancy.out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C, H, W = x.shape
        f = self.purify(self.encoder(x))  # (B, T, C', h, w)
        # concatenated channels-last, (B, T, h, w, C) in memory: the MotionNetwork's transpose to (B, C, T, h, w)
        # is then a channels_last_3d view, on which oneDNN runs its Conv3d stack about 2.5x faster, forward
        # and backward, than on the contiguous layout (results, session 39); the cat copies anyway
        occ = self.occupancy(x)  # (B, T, n_occ, h, w)
        y = torch.cat([f.movedim(2, -1), occ.movedim(2, -1)], dim=-1)  # (B, T, h, w, C' + n_occ)
        return y.movedim(-1, 2)  # (B, T, C' + n_occ, h, w), a view


def grid_sizes(cfg: PlannerConfig) -> dict[str, tuple[int, int]]:
    """Map sizes of both streams after the encoder and after the MotionNetwork."""
    sizes = {}
    for name, grid, enc, mot in (
        ("ego", spaces.EGO_GRID, cfg.ego_encoder, cfg.ego_motion),
        ("road", spaces.RSU_GRID, cfg.road_encoder, cfg.road_motion),
    ):
        h = output_size(grid.height, enc.strides, f"{name}_encoder (height {grid.height})")
        w = output_size(grid.width, enc.strides, f"{name}_encoder (width {grid.width})")
        sizes[f"{name}_features"] = (h, w)
        sizes[f"{name}_motion"] = (
            output_size(h, mot.strides, f"{name}_motion (height {h})"),
            output_size(w, mot.strides, f"{name}_motion (width {w})"),
        )
    return sizes


class EgoStream(nn.Module):
    """Ego raster (float) -> ego tokens: encoder -> MotionNetwork -> FlexibleTokenizer."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        sizes = grid_sizes(cfg)
        self.stream = Stream(
            cfg.ego_encoder, spaces.EGO_CHANNELS, cfg.ego_motion.occupancy, NoPurification(cfg.purify, 0),
            cfg.ego_motion.max_pool,
        )
        self.motion = MotionNetwork(cfg.ego_motion, self.stream.out_channels, cfg.t_hist)
        self.tokenizer = FlexibleTokenizer(
            cfg.ego_tokenizer, self.motion.out_channels, cfg.d_model, *sizes["ego_motion"]
        )
        self.n_tokens = cfg.ego_tokenizer.n_tokens

    def forward(self, bev: torch.Tensor) -> TokenizerOut:
        return self.tokenizer(self.motion(self.stream(bev)))


def road_stream(cfg: PlannerConfig) -> Stream:
    """The road encoder with channel-wise purification (the paper's roadside feature purification)."""
    return Stream(
        cfg.road_encoder,
        spaces.RSU_CHANNELS,
        cfg.road_motion.occupancy,
        PURIFIERS[cfg.purify.kind](cfg.purify, cfg.road_encoder.channels[-1]),
        cfg.road_motion.max_pool,
    )


class PlanningFusion(nn.Module):
    """D2P: separate ego and road streams; fusion is left to the planning head's attention."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        sizes = grid_sizes(cfg)
        self.ego = EgoStream(cfg)
        self.road_stream = road_stream(cfg)
        self.road_motion = MotionNetwork(cfg.road_motion, self.road_stream.out_channels, cfg.t_hist)
        self.warp = PoseWarp(spaces.RSU_GRID, spaces.EGO_GRID, cfg.warp.mode)
        self.ego_size = sizes["ego_motion"]
        self.road_tokenizer = FlexibleTokenizer(
            cfg.road_tokenizer, self.road_motion.out_channels, cfg.d_model, *self.ego_size
        )
        self.age = nn.Linear(1, cfg.d_model)
        k_e, k_r = cfg.ego_tokenizer.n_tokens, cfg.road_tokenizer.n_tokens
        self.n_tokens = k_e + k_r
        self.register_buffer("types", torch.tensor([EGO] * k_e + [ROAD] * k_r), persistent=False)

    def encode_road(self, rsu_bev: torch.Tensor) -> torch.Tensor:
        """RSU rasters (B_r, T, C, H, W) uint8 -> motion features in the RSU frame (B_r, C_m, h, w)."""
        return self.road_motion(self.road_stream(raster_to_float(rsu_bev)))

    def ego_raster(self, obs: Mapping[str, torch.Tensor], road: RoadFeatures, valid: torch.Tensor,
                   pose: torch.Tensor) -> torch.Tensor:
        """The ego stream's input (B, T, C, H, W) float: the vehicle's own raster."""
        return raster_to_float(obs["bev"])

    def road_motion_of(self, road: RoadFeatures) -> torch.Tensor:
        """The road motion features out of what :meth:`encode_road` returned."""
        return road

    def forward(self, obs: Mapping[str, torch.Tensor], road: RoadFeatures) -> StreamTokens:
        B = obs["bev"].shape[0]
        valid, pose = rsu_link(obs)
        ego_input = self.ego_raster(obs, road, valid, pose)  # (B, T, C, H, W)
        ego = self.ego(ego_input)  # tokens (B, k_e, d)
        road = self.road_motion_of(road)  # (B_r, C_m, h_r, w_r) in the RSU frame
        road_map = self.warp(road, pose, self.ego_size)  # (B, C_m, h, w) in the ego grid
        road_map = torch.where(valid[:, None, None, None], road_map, torch.zeros_like(road_map))
        rd = self.road_tokenizer(road_map)  # tokens (B, k_r, d)
        age = obs["rsu_age"].reshape(B)  # (B,) [s]
        age = torch.where(valid, age, torch.zeros_like(age))
        road_tokens = rd.tokens + self.age(age[:, None])[:, None, :]  # (B, k_r, d)
        k_e, k_r = ego.tokens.shape[1], road_tokens.shape[1]
        mask = torch.cat([valid.new_ones(B, k_e), valid[:, None].expand(B, k_r)], dim=1)  # (B, k_e + k_r)
        logits, experts = _router({"ego": ego, "road": rd})
        return StreamTokens(torch.cat([ego.tokens, road_tokens], dim=1), mask, self.types, logits, experts,
                            ego_input)


class NoFusion(nn.Module):
    """Single-agent baseline: the ego stream only; the RSU observation is ignored."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        self.ego = EgoStream(cfg)
        self.n_tokens = self.ego.n_tokens
        self.register_buffer("types", torch.tensor([EGO] * self.n_tokens), persistent=False)

    def encode_road(self, rsu_bev: torch.Tensor | None) -> None:
        return None

    def forward(self, obs: Mapping[str, torch.Tensor], road: torch.Tensor | None) -> StreamTokens:
        B = obs["bev"].shape[0]
        ego_input = raster_to_float(obs["bev"])  # (B, T, C, H, W)
        ego = self.ego(ego_input)
        logits, experts = _router({"ego": ego})
        mask = torch.ones(B, self.n_tokens, dtype=torch.bool, device=ego.tokens.device)
        return StreamTokens(ego.tokens, mask, self.types, logits, experts, ego_input)


def self_box_mask(box: Sequence[float]) -> torch.Tensor | None:
    """(H, W) bool of the ego-raster cells whose centres lie in ``box`` = [x_min, x_max, half_width] [m] of the
    ego frame (``LateFusionConfig.self_box``); None for an empty box."""
    if not box:
        return None
    x_min, x_max, half = box
    cells = torch.from_numpy(spaces.EGO_GRID.cell_centres())  # (H, W, 2) ego-frame x, y
    x, y = cells[..., 0], cells[..., 1]
    return (x >= x_min) & (x <= x_max) & (y.abs() <= half)


class ObjectMerge(nn.Module):
    """RSU object layers warped into the ego raster and merged (``PlannerConfig.late``).

    Object layers merge by max; velocity layers (assumed in the RSU frame's axes, as every raster is in
    its own frame) are rotated into the ego axes and used where the RSU sees an object the ego does not.
    With ``late.self_box`` the RSU's object pixels inside that ego-frame box are dropped first: the RSU draws
    the receiving vehicle too, and after the latency that drawing lies on and behind it. With
    ``late.compensate_latency`` every RSU object is first moved by its velocity times the message's age
    (:func:`~d2p_rl.model.warp.latency_shift`), so that drawing lies on it.

    Each ego history frame is drawn at its own step's ego pose. By default every frame of the RSU history is warped
    with the current ``rsu_pose``, so in the older frames the RSU's objects are off by the ego's own motion since
    then; with ``late.align_history`` frame k is warped with the RSU's pose in the ego frame of its step
    (``rsu_pose`` composed with ``past_poses[:, k]``, :func:`~d2p_rl.model.warp.pose_in_frame`).

    The warp is nearest-pixel (a merge copies the RSU's pixels), so it is a gather of the uint8 layers
    (:func:`~d2p_rl.model.warp.nearest_source_index`) and the object merge runs on uint8 before the one float
    conversion; only the velocities of the RSU-only pixels (a few percent of the raster) are rotated in float.
    The result is ``grid_sample``'s float merge bit for bit at a quarter of the memory traffic: on the 2-core
    CPU at batch 64 the merge went from 49 to 29 ms and a training step from 259 to 223 ms (results, session 43).
    It also runs under bf16 autocast, where the float merge failed (``grid_sample`` autocasts to fp32).
    """

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        lc = cfg.late
        self.src, self.dst = spaces.RSU_GRID, spaces.EGO_GRID
        rsu_names = list(lc.object_channels) + list(lc.velocity_channels)
        self.register_buffer(
            "rsu_index", torch.tensor([spaces.RSU_CHANNELS.index(c) for c in rsu_names]), persistent=False
        )
        self.register_buffer(
            "obj_index",
            torch.tensor([spaces.EGO_CHANNELS.index(c) for c in lc.object_channels]),
            persistent=False,
        )
        self.register_buffer(
            "vel_index",
            torch.tensor([spaces.EGO_CHANNELS.index(c) for c in lc.velocity_channels]),
            persistent=False,
        )
        self.n_obj = len(lc.object_channels)
        self.compensate_latency = lc.compensate_latency
        self.align_history = lc.align_history
        self.register_buffer("self_mask", self_box_mask(lc.self_box), persistent=False)  # (H, W) or None

    def motion_of(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor | None:
        """The ``past_poses`` observation (B, T, 3) where the merge reads it (``late.align_history``), else None
        (observations from before the key existed still run the plain merge; with the switch on, :meth:`forward`
        refuses them)."""
        return obs["past_poses"] if self.align_history and "past_poses" in obs else None  # forward says if missing

    def encode(self, rsu_bev: torch.Tensor) -> torch.Tensor:
        """RSU rasters (B_r, T, C, H, W) uint8 -> the object + velocity layers (B_r, T, n, H, W), uint8."""
        return rsu_bev.index_select(2, self.rsu_index)  # warped, not convolved

    def forward(
        self, bev: torch.Tensor, road: torch.Tensor, valid: torch.Tensor, pose: torch.Tensor, age: torch.Tensor,
        motion: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Ego raster (B, T, C, H, W) uint8 + RSU layers (B_r, T, n, H_r, W_r) uint8 (:meth:`encode`; B_r = B, or
        1 for one message shared by every vehicle), the messages' ages (B,) [s] and the ego's history poses in its
        current frame (B, T, 3) (``past_poses``; read with ``late.align_history`` only) -> merged ego raster, float
        (:func:`raster_to_float`)."""
        B, T, C, H, W = bev.shape
        Br, _, n, Hr, Wr = road.shape
        if self.compensate_latency:
            age = torch.where(valid, age, torch.zeros_like(age))  # (B,) a missing message moves nothing
            if bool((age > 0).any()):
                road = road.expand(B, T, n, Hr, Wr)  # (B, T, n, H_r, W_r): one shared message moves per receiver
                road = latency_shift(road, age, self.n_obj, self.src)
                Br = B
        flat = F.pad(road.reshape(Br, T, n, Hr * Wr), (0, 1))  # (B_r, T, n, Hr*Wr + 1): a zero pixel last
        flat = flat.expand(B, T, n, Hr * Wr + 1)  # one message shared by all poses
        frame_pose = pose[:, None]  # (B, 1, 3): every history frame at the current pose
        if self.align_history:
            if motion is None:
                raise ValueError("late.align_history warps each RSU history frame by the ego's motion: the observation "
                                 "has no 'past_poses' (B, T, 3); the env returns it and the dataset loader rebuilds "
                                 "it (d2p_rl.spaces.VEHICLE_OBS_KEYS)")
            frame_pose = pose_in_frame(frame_pose, motion)  # (B, T, 3): the RSU in each frame's ego frame
        P = frame_pose.shape[1]  # poses per sample: 1, or T aligned
        index = nearest_source_index(frame_pose.reshape(B * P, 3), valid.repeat_interleave(P), self.src,
                                     self.dst).view(B, P, 1, H * W)  # (B, P, 1, H*W), Hr*Wr = nothing there
        yaw = frame_pose[..., 2].expand(B, T)  # (B, T)
        warped = flat.gather(3, index.expand(B, T, n, H * W)).reshape(B, T, n, H, W)  # uint8
        obj_r = warped[:, :, : self.n_obj]  # (B, T, n_obj, H, W)
        if self.self_mask is not None:  # the RSU's drawing of the ego itself
            obj_r = obj_r.masked_fill(self.self_mask, 0)
        obj_e = bev.index_select(2, self.obj_index)  # (B, T, n_obj, H, W)
        rsu_only = (obj_r.amax(2) > HALF) & (obj_e.amax(2) <= HALF)  # (B, T, H, W): x / 255 > 0.5
        objects = bev.clone().index_copy_(2, self.obj_index, torch.maximum(obj_e, obj_r))  # bev's memory layout
        merged = raster_to_float(objects)  # (B, T, C, H, W)
        b, t, i, j = rsu_only.nonzero(as_tuple=True)  # (K,) each: the RSU-only object pixels
        vel_r = raster_to_float(warped[b, t, self.n_obj :, i, j], channels_last=False) - VELOCITY_ZERO  # (K, 2)
        c, s = torch.cos(yaw)[b, t], torch.sin(yaw)[b, t]  # (K,)
        vx = c * vel_r[:, 0] - s * vel_r[:, 1]  # (K,): RSU axes -> ego axes
        vy = s * vel_r[:, 0] + c * vel_r[:, 1]  # (K,)
        vel = torch.stack([vx, vy], dim=1) + VELOCITY_ZERO  # (K, 2)
        merged[b[:, None], t[:, None], self.vel_index[None, :], i[:, None], j[:, None]] = vel.to(merged.dtype)
        return merged  # (B, T, C, H, W)


class LateFusion(nn.Module):
    """Late (object-level) fusion: RSU object layers are merged into the ego raster (:class:`ObjectMerge`),
    then the single ego stream runs on the merged raster."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        self.ego = EgoStream(cfg)
        self.merge = ObjectMerge(cfg)
        self.n_tokens = self.ego.n_tokens
        self.register_buffer("types", torch.tensor([EGO] * self.n_tokens), persistent=False)

    def encode_road(self, rsu_bev: torch.Tensor) -> torch.Tensor:
        return self.merge.encode(rsu_bev)

    def forward(self, obs: Mapping[str, torch.Tensor], road: torch.Tensor) -> StreamTokens:
        B = obs["bev"].shape[0]
        valid, pose = rsu_link(obs)
        ego_input = self.merge(obs["bev"], road, valid, pose, obs["rsu_age"].reshape(B),
                               self.merge.motion_of(obs))  # (B, T, C, H, W)
        ego = self.ego(ego_input)
        logits, experts = _router({"ego": ego})
        mask = torch.ones(B, self.n_tokens, dtype=torch.bool, device=ego.tokens.device)
        return StreamTokens(ego.tokens, mask, self.types, logits, experts, ego_input)


class PlanningLateFusion(PlanningFusion):
    """``planning_late``: D2P (:class:`PlanningFusion`) whose ego stream reads the ego raster with the RSU's
    objects merged in (:class:`ObjectMerge`); the road stream and the planning-stage fusion are unchanged."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__(cfg)
        self.merge = ObjectMerge(cfg)

    def encode_road(self, rsu_bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (road motion features (B_r, C_m, h, w), RSU object layers (B_r, T, n, H, W))."""
        return super().encode_road(rsu_bev), self.merge.encode(rsu_bev)

    def ego_raster(self, obs: Mapping[str, torch.Tensor], road: RoadFeatures, valid: torch.Tensor,
                   pose: torch.Tensor) -> torch.Tensor:
        return self.merge(obs["bev"], road[1], valid, pose, obs["rsu_age"].reshape(-1),
                          self.merge.motion_of(obs))

    def road_motion_of(self, road: RoadFeatures) -> torch.Tensor:
        return road[0]


class PerceptionFusion(nn.Module):
    """CoDriving-like perception-stage fusion with fixed (input-independent) learned weights.

    Per channel c of the [features; occupancy] maps, weights w_ego[c], w_road[c] = exp(logits); at each
    cell the fused map is (w_ego x_ego + w_road m x_road) / (w_ego + w_road m), m = coverage of the cell
    by the warped RSU window (0 everywhere when ``rsu_valid = 0``, leaving the ego map unchanged). One
    MotionNetwork and one tokenizer (named ``ego``) follow.
    """

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        sizes = grid_sizes(cfg)
        self.ego = EgoStream(cfg)
        self.road_stream = road_stream(cfg)
        self.warp = PoseWarp(spaces.RSU_GRID, spaces.EGO_GRID, cfg.warp.mode)
        self.size = sizes["ego_features"]
        self.logits = nn.Parameter(torch.zeros(2, self.ego.stream.out_channels))
        self.n_tokens = self.ego.n_tokens
        self.register_buffer("types", torch.tensor([EGO] * self.n_tokens), persistent=False)

    def encode_road(self, rsu_bev: torch.Tensor) -> torch.Tensor:
        """RSU rasters (B_r, T, C, H, W) uint8 -> RSU-frame [features; occupancy] (B_r, T, C', h, w)."""
        return self.road_stream(raster_to_float(rsu_bev))

    def forward(self, obs: Mapping[str, torch.Tensor], road: torch.Tensor) -> StreamTokens:
        B = obs["bev"].shape[0]
        Br, T, C, h, w = road.shape
        valid, pose = rsu_link(obs)
        ego_input = raster_to_float(obs["bev"])  # (B, T, C_raw, H_raw, W_raw): the RSU joins after the encoder
        ego_f = self.ego.stream(ego_input)  # (B, T, C, H, W)
        H, W = self.size
        road_f = self.warp(road.reshape(Br, T * C, h, w), pose, self.size)  # (B, T*C, H, W)
        road_f = road_f.reshape(B, T, C, H, W)  # (B, T, C, H, W) in the ego grid
        cover = self.warp(road.new_ones(1, 1, h, w), pose, self.size)  # (B, 1, H, W)
        cover = torch.where(valid[:, None, None, None], cover, torch.zeros_like(cover))[
            :, None
        ]  # (B, 1, 1, H, W)
        road_f = torch.where(cover > 0, road_f, torch.zeros_like(road_f))
        w_ego, w_road = self.logits.exp()[:, None, :, None, None]  # (1, C, 1, 1) each
        fused = (w_ego * ego_f + w_road * cover * road_f) / (w_ego + w_road * cover)  # (B, T, C, H, W)
        ego = self.ego.tokenizer(self.ego.motion(fused))
        logits, experts = _router({"ego": ego})
        mask = torch.ones(B, self.n_tokens, dtype=torch.bool, device=ego.tokens.device)
        return StreamTokens(ego.tokens, mask, self.types, logits, experts, ego_input)


FUSIONS: dict[str, type[nn.Module]] = {
    "planning": PlanningFusion,
    "perception": PerceptionFusion,
    "late": LateFusion,
    "planning_late": PlanningLateFusion,
    "none": NoFusion,
}
"""``PlannerConfig.fusion`` -> fusion strategy."""
