from torchrl_hdt.collectors.multi import (EnvSlice, ExplorationSlice, make_multi_collector,
                                          rollout_env_slice, split_batch)
from torchrl_hdt.collectors.online import (EPISODE_KEYS, EpsilonGreedy, OnlineEpisodeBuffer,
                                           make_collector, make_rollout_env)

__all__ = ["EpsilonGreedy", "OnlineEpisodeBuffer", "make_collector", "make_rollout_env", "EPISODE_KEYS",
           "EnvSlice", "ExplorationSlice", "make_multi_collector", "rollout_env_slice", "split_batch"]
