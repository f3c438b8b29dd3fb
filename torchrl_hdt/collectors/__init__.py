from torchrl_hdt.collectors.multi import (EnvSlice, ExplorationSlice, make_multi_collector,
                                          rollout_env_slice, split_batch)
from torchrl_hdt.collectors.noise import GaussianNoise
from torchrl_hdt.collectors.online import (ONLINE_KEYS, RETURN_KEY, EpsilonGreedy, OnlineEpisodeBuffer,
                                           episode_returns, make_collector, make_rollout_env)

__all__ = ["EpsilonGreedy", "GaussianNoise", "OnlineEpisodeBuffer", "episode_returns", "make_collector",
           "make_rollout_env", "ONLINE_KEYS", "RETURN_KEY", "EnvSlice", "ExplorationSlice", "make_multi_collector",
           "rollout_env_slice", "split_batch"]
