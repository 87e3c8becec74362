"""``d2p_rl.finetune``: PPO fine-tuning of the planner's AR decoder and MoE routers with torchrl (DESIGN section 6).

``finetune(cfg, out, algo=..., checkpoint=..., resume=..., workers=...)`` is ``d2p-rl finetune``; the algorithm
behind ``--algo`` comes from :data:`ALGORITHMS` (see :mod:`d2p_rl.finetune.algorithms` to add one).
"""

from d2p_rl.finetune.algorithms import ALGORITHMS, PPO, AlgoContext, OnPolicyAlgorithm, register_algorithm
from d2p_rl.finetune.config import FinetuneConfig, PPOConfig
from d2p_rl.finetune.train import finetune

__all__ = ["ALGORITHMS", "PPO", "AlgoContext", "FinetuneConfig", "OnPolicyAlgorithm", "PPOConfig", "finetune",
           "register_algorithm"]
