"""``d2p_rl.envs``: the PettingZoo V2X intersection built on highway-env (DESIGN section 3)."""

from d2p_rl.envs.config import ChannelConfig, EnvConfig, RewardConfig
from d2p_rl.envs.core import V2XParallelEnv, parallel_env
from d2p_rl.envs.policies import POLICIES
from d2p_rl.envs.scenarios import SCENARIOS

__all__ = ["POLICIES", "SCENARIOS", "ChannelConfig", "EnvConfig", "RewardConfig", "V2XParallelEnv",
           "parallel_env"]
