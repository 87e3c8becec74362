"""Typed configuration of the D2P planner and its baselines.

Every module of the planner has one small dataclass here; :class:`PlannerConfig` nests them. The
dataclasses are OmegaConf structured configs (nested dataclasses, int/float/bool/str, ``Optional``,
``List[int]`` / ``List[str]``), so a YAML file under ``configs/model/`` is merged onto
``OmegaConf.structured(PlannerConfig)`` and then turned back into a ``PlannerConfig`` (see
:func:`load_planner_config`), which re-runs every ``__post_init__`` check.

The dataclass defaults are the ``default`` size (trains on a 2-core CPU); ``configs/model/paper.yaml``
scales it to the paper's d = 256. Variants (``single``, ``late_fusion``, ...) only change the registry
keys ``fusion`` / ``head`` / ``purify.kind`` / ``*.ffn.kind``, never code paths inside ``forward``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from d2p_rl import spaces
from d2p_rl.config import config_root, merge_config, resolve_config_path

CONFIG_DIR = config_root() / "model"
"""Where the named model YAMLs live (``configs/model/<name>.yaml``, shipped as ``d2p_rl.configs``)."""

FUSION_KINDS = ("planning", "perception", "late", "planning_late", "none")
HEAD_KINDS = ("ar", "mlp")
PURIFY_KINDS = ("topk", "none")
FFN_KINDS = ("moe", "dense")
MOTION_VARIANTS = ("3d", "2plus1d")
POSITION_KINDS = ("learned", "rotary")
WARP_MODES = ("bilinear", "nearest")
# the late merge copies the RSU's object pixels (a gather of the uint8 layers, fusion.ObjectMerge): blending them
# bilinearly would smear a 1 m pedestrian into four half-occupied pixels
LATE_WARP_MODES = ("nearest",)
ROAD_TOKEN_FUSIONS = ("planning", "planning_late")  # the fusions whose context holds road tokens
LATE_MERGE_FUSIONS = ("late", "planning_late")  # the fusions that merge the RSU's objects into the ego raster
OBJECT_CHANNELS = ("vehicles", "vrus")  # object layers (in both rasters) the occupancy heads may predict


def _choice(owner: str, name: str, value: str, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ValueError(f"{owner}.{name} = {value!r}; allowed values: {', '.join(map(repr, allowed))}")


def _positive(owner: str, name: str, value: int | float) -> None:
    if not value > 0:
        raise ValueError(f"{owner}.{name} = {value!r}; must be > 0")


def _strides(owner: str, channels: list[int], strides: list[int]) -> None:
    if len(channels) == 0:
        raise ValueError(f"{owner}.channels is empty; give at least one stage")
    if len(strides) != len(channels):
        raise ValueError(
            f"{owner}.strides has {len(strides)} entries but {owner}.channels has {len(channels)}; "
            "give one stride per stage"
        )
    for i, (c, s) in enumerate(zip(channels, strides)):
        _positive(owner, f"channels[{i}]", c)
        _positive(owner, f"strides[{i}]", s)


@dataclass
class EncoderConfig:
    """BEV encoder (raw uint8 raster -> C feature channels), one per agent type.

    Stage i is a conv with ``strides[i]``: stride 1 is a 3x3 conv, stride s > 1 a non-overlapping
    s x s patch conv, so every output cell covers exactly s x s input cells and the feature map spans
    the raster's metric window exactly (what the pose warp assumes). C = ``channels[-1]``.
    """

    channels: list[int] = field(default_factory=lambda: [32])
    strides: list[int] = field(default_factory=lambda: [4])

    def __post_init__(self) -> None:
        _strides("EncoderConfig", self.channels, self.strides)


@dataclass
class PurifyConfig:
    """Channel-wise purification of road features (paper Sec. "Planning-Oriented Road Feature Purification").

    ``kind``: ``topk`` keeps the k = max(1, ceil(alpha * C)) channels of highest mean activation,
    ``none`` keeps all (the ``no_purify`` ablation).
    """

    kind: str = "topk"
    alpha: float = 0.1

    def __post_init__(self) -> None:
        _choice("PurifyConfig", "kind", self.kind, PURIFY_KINDS)
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"PurifyConfig.alpha = {self.alpha!r}; must be in (0, 1]")


@dataclass
class MotionConfig:
    """MotionNetwork: spatio-temporal encoding of T frames of [features; occupancy].

    ``variant``: ``3d`` (the paper: 3x3x3 Conv3d stages) or ``2plus1d`` (each stage a 1x3x3 spatial conv
    then a 3x1x1 temporal conv). ``channels[i]`` / ``strides[i]``: width and spatial stride of stage i
    (stride rule as :class:`EncoderConfig`). A final T x 1 x 1 conv folds the T frames into
    ``out_channels`` maps (the paper's 256 x H' x W'). ``occupancy``: raster channel names appended to
    the features as the occupancy maps O (area-pooled to the feature grid); each must exist in the
    stream's channel list (``spaces.EGO_CHANNELS`` / ``spaces.RSU_CHANNELS``). ``max_pool``: the occupancy
    layers pooled by max instead of area, so a road user smaller than a cell keeps its full value (binary
    object layers only: ``vehicles``, ``vrus``).
    """

    variant: str = "2plus1d"
    channels: list[int] = field(default_factory=lambda: [32])
    strides: list[int] = field(default_factory=lambda: [2])
    out_channels: int = 64
    occupancy: list[str] = field(
        default_factory=lambda: ["drivable", "vehicles", "vrus", "visibility", "vx", "vy"]
    )
    max_pool: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        _choice("MotionConfig", "variant", self.variant, MOTION_VARIANTS)
        for ch in self.max_pool:
            _choice("MotionConfig", "max_pool", ch, OBJECT_CHANNELS)
            if ch not in self.occupancy:
                raise ValueError(f"MotionConfig.max_pool has {ch!r}, which is not in occupancy {list(self.occupancy)}")
        if len(set(self.max_pool)) != len(self.max_pool):
            raise ValueError(f"MotionConfig.max_pool = {list(self.max_pool)!r} names a channel twice")
        _strides("MotionConfig", self.channels, self.strides)
        _positive("MotionConfig", "out_channels", self.out_channels)


@dataclass
class FFNConfig:
    """Token MLP of a tokenizer: ``moe`` (``n_experts`` SwiGLU experts, ``top_k`` routing with
    renormalised gates) or ``dense`` (one SwiGLU MLP: the ``no_moe`` ablation)."""

    kind: str = "moe"
    hidden: int = 192
    n_experts: int = 6
    top_k: int = 3

    def __post_init__(self) -> None:
        _choice("FFNConfig", "kind", self.kind, FFN_KINDS)
        _positive("FFNConfig", "hidden", self.hidden)
        _positive("FFNConfig", "n_experts", self.n_experts)
        _positive("FFNConfig", "top_k", self.top_k)
        if self.top_k > self.n_experts:
            raise ValueError(
                f"FFNConfig.top_k = {self.top_k} > FFNConfig.n_experts = {self.n_experts}; "
                f"allowed top_k: 1..{self.n_experts}"
            )


@dataclass
class TokenizerConfig:
    """FlexibleTokenizer: 1x1 projection to d, ``stride`` downsampling, flatten + 2D sin-cos positions,
    multi-head attention pooling with ``n_tokens`` learnable queries, then the token FFN."""

    stride: int = 2
    n_tokens: int = 8
    n_heads: int = 4
    ffn: FFNConfig = field(default_factory=FFNConfig)

    def __post_init__(self) -> None:
        _positive("TokenizerConfig", "stride", self.stride)
        _positive("TokenizerConfig", "n_tokens", self.n_tokens)
        _positive("TokenizerConfig", "n_heads", self.n_heads)


@dataclass
class DecoderConfig:
    """LLaMA-style decoder over S = [target; ego; road; plan queries] with the hybrid mask.

    ``positions``: ``learned`` absolute embeddings over S, or ``rotary`` (RoPE in every attention).
    ``ffn_hidden``: SwiGLU hidden width.
    ``n_modes``: plans read out of every plan token (1 = the paper's single plan). With K > 1 the head
    returns K candidate plans and a score each (multiple-choice / winner-takes-all regression, as
    MultiPath: Chai et al., CoRL 2019) and drives the best-scored one, so that a go / yield decision the
    expert's data splits both ways is a choice between two plans instead of their average (a creeping
    car in the conflict zone).
    """

    n_layers: int = 2
    n_heads: int = 4
    ffn_hidden: int = 192
    positions: str = "learned"
    rope_theta: float = 10000.0
    norm_eps: float = 1e-5
    n_modes: int = 1

    def __post_init__(self) -> None:
        _positive("DecoderConfig", "n_layers", self.n_layers)
        _positive("DecoderConfig", "n_modes", self.n_modes)
        _positive("DecoderConfig", "n_heads", self.n_heads)
        _positive("DecoderConfig", "ffn_hidden", self.ffn_hidden)
        _choice("DecoderConfig", "positions", self.positions, POSITION_KINDS)
        _positive("DecoderConfig", "norm_eps", self.norm_eps)


@dataclass
class MLPHeadConfig:
    """The ``no_ar`` ablation: masked mean over context tokens -> MLP -> T_f x 2 (no adaptive fusion)."""

    hidden: int = 192
    n_layers: int = 2

    def __post_init__(self) -> None:
        _positive("MLPHeadConfig", "hidden", self.hidden)
        _positive("MLPHeadConfig", "n_layers", self.n_layers)


@dataclass
class ConditionConfig:
    """Navigation inputs of the target token: target point / ``target_scale`` [m], command one-hot,
    speed / ``speed_scale`` [m/s]; each is embedded to d and the three are summed."""

    target_scale: float = 20.0
    speed_scale: float = 10.0

    def __post_init__(self) -> None:
        _positive("ConditionConfig", "target_scale", self.target_scale)
        _positive("ConditionConfig", "speed_scale", self.speed_scale)


@dataclass
class WarpConfig:
    """Pose warp of road maps into the ego grid (``affine_grid`` + ``grid_sample``, zero padding)."""

    mode: str = "bilinear"

    def __post_init__(self) -> None:
        _choice("WarpConfig", "mode", self.mode, WARP_MODES)


@dataclass
class LateFusionConfig:
    """The ``late_fusion`` baseline: RSU object layers warped into the ego raster and merged (max for
    ``object_channels``; ``velocity_channels`` (vx, vy), rotated into the ego axes, taken where the RSU
    sees an object the ego does not)."""

    object_channels: list[str] = field(default_factory=lambda: ["vehicles", "vrus"])
    velocity_channels: list[str] = field(default_factory=lambda: ["vx", "vy"])
    warp_mode: str = "nearest"
    # [x_min, x_max, half_width] [m], a box in the ego frame: the RSU draws every car it sees, the receiving
    # vehicle too, and after the latency that drawing lies on and behind the ego (on it with compensate_latency);
    # RSU-only object pixels in the box are dropped before the merge (the ego's own detection removed, as late
    # fusion does). [] keeps them.
    self_box: list[float] = field(default_factory=list)
    # Move each RSU object by its own velocity times the message's age (``rsu_age``) before the merge
    # (d2p_rl.model.warp.latency_shift): after 600 ms a car at 8 m/s is drawn 4.8 m behind where it is, and
    # a stale copy beside the ego's own detection of it. Off for checkpoints made before it existed. Needs
    # velocity_channels = [vx, vy] (the shift reads them in that order).
    compensate_latency: bool = False
    # Warp each RSU history frame with the RSU's pose in the ego frame of that frame's step (``rsu_pose`` composed
    # with the ``past_poses`` observation), not the current one: each ego history frame is drawn at its own step's
    # pose, so with the current pose the RSU's objects in the oldest frame (0.8 s back) are off by the ego's motion
    # since then, up to 8 m at 10 m/s. Off for checkpoints made before it existed.
    align_history: bool = False

    def __post_init__(self) -> None:
        _choice("LateFusionConfig", "warp_mode", self.warp_mode, LATE_WARP_MODES)
        if self.self_box and (len(self.self_box) != 3 or not self.self_box[0] < self.self_box[1]
                              or not self.self_box[2] > 0):
            raise ValueError(
                f"LateFusionConfig.self_box = {list(self.self_box)!r}; give [] or [x_min, x_max, half_width] "
                "in metres with x_min < x_max and half_width > 0"
            )
        if self.compensate_latency and list(self.velocity_channels) != ["vx", "vy"]:
            raise ValueError(
                f"LateFusionConfig.compensate_latency moves objects by velocity_channels = "
                f"{list(self.velocity_channels)!r}; it needs ['vx', 'vy'] in that order"
            )
        if len(self.velocity_channels) != 2:
            raise ValueError(
                f"LateFusionConfig.velocity_channels = {self.velocity_channels!r}; "
                "give exactly the (vx, vy) pair"
            )


def _object_channels(owner: str, channels: Sequence[str]) -> None:
    """An occupancy head's ``channels``: each one of OBJECT_CHANNELS, none twice."""
    for ch in channels:
        _choice(owner, "channels", ch, OBJECT_CHANNELS)
    if len(set(channels)) != len(channels):
        raise ValueError(f"{owner}.channels = {list(channels)!r} names a channel twice")


@dataclass
class RoadAuxConfig:
    """Auxiliary road-occupancy head (off when ``channels`` is empty): a linear read-out of the road tokens,
    as the decoder receives them, that predicts which cells of the ego motion grid (``ego_motion`` size, 6 m
    cells in the default) hold the RSU's current-frame objects of ``channels``, warped into the ego frame with
    the observed ``rsu_pose``. Trained by ``loss.road_aux_weight`` (imitation only; the planning path ignores it).

    Why: the road stream trained on the plan loss alone does not carry a pedestrian the RSU sees (results,
    sessions 7 and 11: one 1 m pixel in 4 m, then 6 m cells); auxiliary BEV perception losses on the fused
    features are what make end-to-end planners keep objects in their tokens (TransFuser, Chitta et al. 2022).
    """

    channels: list[str] = field(default_factory=list)  # RSU object layers, e.g. [vehicles, vrus]

    def __post_init__(self) -> None:
        _object_channels("RoadAuxConfig", self.channels)


@dataclass
class EgoAuxConfig:
    """Auxiliary ego-occupancy head (off when ``channels`` is empty): a linear read-out of the ego tokens, as
    the decoder receives them, that predicts which cells of the ego motion grid (6 m cells in the default) hold
    the objects of ``channels`` in the newest frame of the ego stream's input raster (for ``planning_late`` and
    ``late`` the raster with the RSU's objects merged in). Trained by ``loss.ego_aux_weight`` (imitation only;
    the planning path ignores it).

    Why: whether the plan reacts to a pedestrian in the ego raster at all depends on the weight init (results,
    session 37: 2 of 5 seeds ignore them after behaviour cloning). The tokenizer pools 4 x 4 cells by attention
    that starts uniform, so a pedestrian reaches the tokens diluted and the plan loss alone may never pull it
    out. Asking the tokens to say where the objects are gives every init that gradient (an auxiliary BEV
    perception loss, as TransFuser, Chitta et al. 2022).
    """

    channels: list[str] = field(default_factory=list)  # ego-raster object layers, e.g. [vrus]

    def __post_init__(self) -> None:
        _object_channels("EgoAuxConfig", self.channels)


@dataclass
class PlannerConfig:
    """The whole planner. ``fusion`` and ``head`` pick parts from the registries ``FUSIONS`` and
    ``HEADS`` (d2p_rl.model.fusion / d2p_rl.model.decoder) at build time:

    - ``fusion``: ``planning`` (D2P: two streams, fused by the decoder), ``perception`` (CoDriving-like
      fixed learned weights on the BEV features, one stream), ``late`` (RSU objects merged into the ego
      raster, one stream), ``planning_late`` (D2P with the RSU objects also merged into the ego raster),
      ``none`` (single agent).
    - ``head``: ``ar`` (LLaMA-style decoder with the hybrid mask) or ``mlp`` (the ``no_ar`` ablation).

    ``waypoint_scale`` [m]: the head predicts waypoints / waypoint_scale, so an O(1) output covers the
    2 s horizon (about 20 m at the 10 m/s speed limit) without a huge output bias.
    """

    name: str = "default"
    fusion: str = "planning"
    head: str = "ar"
    d_model: int = 96
    t_hist: int = spaces.T_HIST
    t_future: int = spaces.T_FUTURE
    waypoint_scale: float = 10.0
    ego_encoder: EncoderConfig = field(default_factory=EncoderConfig)
    road_encoder: EncoderConfig = field(default_factory=EncoderConfig)
    purify: PurifyConfig = field(default_factory=PurifyConfig)
    warp: WarpConfig = field(default_factory=WarpConfig)
    ego_motion: MotionConfig = field(default_factory=MotionConfig)
    road_motion: MotionConfig = field(default_factory=MotionConfig)
    ego_tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    road_tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    mlp_head: MLPHeadConfig = field(default_factory=MLPHeadConfig)
    condition: ConditionConfig = field(default_factory=ConditionConfig)
    late: LateFusionConfig = field(default_factory=LateFusionConfig)
    road_aux: RoadAuxConfig = field(default_factory=RoadAuxConfig)
    ego_aux: EgoAuxConfig = field(default_factory=EgoAuxConfig)
    seed: int | None = None

    def __post_init__(self) -> None:
        _choice("PlannerConfig", "fusion", self.fusion, FUSION_KINDS)
        _choice("PlannerConfig", "head", self.head, HEAD_KINDS)
        _positive("PlannerConfig", "d_model", self.d_model)
        _positive("PlannerConfig", "t_hist", self.t_hist)
        _positive("PlannerConfig", "t_future", self.t_future)
        _positive("PlannerConfig", "waypoint_scale", self.waypoint_scale)
        if self.d_model % 4 != 0:
            raise ValueError(
                f"PlannerConfig.d_model = {self.d_model}; must be a multiple of 4 (2D sin-cos positions)"
            )
        for name in ("ego_tokenizer", "road_tokenizer", "decoder"):
            heads = getattr(self, name).n_heads
            if self.d_model % heads != 0:
                raise ValueError(
                    f"PlannerConfig.{name}.n_heads = {heads} must divide d_model = {self.d_model}"
                )
        if self.decoder.n_modes > 1 and self.head != "ar":
            raise ValueError(
                f"PlannerConfig.decoder.n_modes = {self.decoder.n_modes} needs head = 'ar' (the MLP head "
                f"plans one mode); head = {self.head!r}"
            )
        if self.decoder.positions == "rotary" and (self.d_model // self.decoder.n_heads) % 2 != 0:
            raise ValueError(
                f"PlannerConfig.decoder.positions = 'rotary' needs an even head size; "
                f"d_model / n_heads = {self.d_model // self.decoder.n_heads}"
            )
        for name, channels in (("ego_motion", spaces.EGO_CHANNELS), ("road_motion", spaces.RSU_CHANNELS)):
            for ch in getattr(self, name).occupancy:
                if ch not in channels:
                    raise ValueError(f"PlannerConfig.{name}.occupancy has {ch!r}; allowed values: {channels}")
        for ch in list(self.late.object_channels) + list(self.late.velocity_channels):
            if ch not in spaces.EGO_CHANNELS or ch not in spaces.RSU_CHANNELS:
                raise ValueError(
                    f"PlannerConfig.late has channel {ch!r}; it must be in both EGO_CHANNELS "
                    f"{spaces.EGO_CHANNELS} and RSU_CHANNELS {spaces.RSU_CHANNELS}"
                )
        merge_settings = [k for k, on in (("late.compensate_latency", self.late.compensate_latency),
                                          ("late.align_history", self.late.align_history),
                                          ("late.self_box", bool(self.late.self_box))) if on]
        if merge_settings and self.fusion not in LATE_MERGE_FUSIONS:
            raise ValueError(
                f"PlannerConfig.{merge_settings[0]} is a setting of the late merge; fusion = {self.fusion!r} has none "
                f"(allowed with it: {', '.join(map(repr, LATE_MERGE_FUSIONS))})"
            )
        if self.road_aux.channels and self.fusion not in ROAD_TOKEN_FUSIONS:
            raise ValueError(
                f"PlannerConfig.road_aux reads the road tokens; fusion = {self.fusion!r} has none "
                f"(allowed with road_aux: {', '.join(map(repr, ROAD_TOKEN_FUSIONS))}); set road_aux.channels: []"
            )
        if self.fusion == "perception":
            c_ego, c_road = self.ego_encoder.channels[-1], self.road_encoder.channels[-1]
            if c_ego != c_road:
                raise ValueError(
                    f"fusion = 'perception' fuses ego and road feature maps channel by channel: "
                    f"ego_encoder.channels[-1] = {c_ego} must equal road_encoder.channels[-1] = {c_road}"
                )
            if self.ego_motion.occupancy != self.road_motion.occupancy:
                raise ValueError(
                    "fusion = 'perception' fuses [features; occupancy] maps channel by channel: "
                    "ego_motion.occupancy must equal road_motion.occupancy"
                )


def load_planner_config(*names: str, overrides: Sequence[str] = ()) -> PlannerConfig:
    """Merge named YAMLs (``configs/model/<name>.yaml`` or paths) in order onto the dataclass defaults,
    then ``key=value`` ``overrides``; ``"tiny+no_moe"`` is shorthand for ``("tiny", "no_moe")``, and a
    composition is named after its parts (``name = "tiny+no_moe"``).

    Uses the project's loader (``d2p_rl.config``): unknown keys, wrong types and failed ``__post_init__``
    checks raise ``ConfigError`` (a ``ValueError``) naming the key and what is allowed.
    """
    parts = [p for name in names for p in name.split("+") if p]
    data = OmegaConf.create({})
    paths = []
    for part in parts:
        path = resolve_config_path("model", part)
        paths.append(str(path))
        data = OmegaConf.merge(data, OmegaConf.load(path) or {})
    if len(parts) > 1:  # a composition records what it was composed of
        data = OmegaConf.merge(data, {"name": "+".join(Path(p).stem for p in parts)})
    return merge_config(PlannerConfig, data, overrides, origin=" + ".join(paths) or "PlannerConfig")
