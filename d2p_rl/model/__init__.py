"""The D2P planner (``d2p_rl.model``): planning-stage V2X fusion per the seed paper, and its baselines.

Independent of the env: it consumes the vehicle observation tensors of ``d2p_rl.spaces`` (batched) and
returns :class:`PlannerOutput`. See :mod:`d2p_rl.model.planner` for usage.
"""

from d2p_rl.model.config import (
    ConditionConfig,
    DecoderConfig,
    EncoderConfig,
    FFNConfig,
    LateFusionConfig,
    MLPHeadConfig,
    MotionConfig,
    PlannerConfig,
    PurifyConfig,
    TokenizerConfig,
    WarpConfig,
    load_planner_config,
)
from d2p_rl.model.decoder import HEADS
from d2p_rl.model.fusion import FUSIONS
from d2p_rl.model.planner import Planner, PlannerOutput, build_planner

__all__ = [
    "FUSIONS",
    "HEADS",
    "ConditionConfig",
    "DecoderConfig",
    "EncoderConfig",
    "FFNConfig",
    "LateFusionConfig",
    "MLPHeadConfig",
    "MotionConfig",
    "Planner",
    "PlannerConfig",
    "PlannerOutput",
    "PurifyConfig",
    "TokenizerConfig",
    "WarpConfig",
    "build_planner",
    "load_planner_config",
]
