from torchrl_hdt.collectors.online import (EPISODE_KEYS, EpsilonGreedy, OnlineEpisodeBuffer,
                                           make_collector, make_rollout_env)

__all__ = ["EpsilonGreedy", "OnlineEpisodeBuffer", "make_collector", "make_rollout_env", "EPISODE_KEYS"]
