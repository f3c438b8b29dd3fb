from torchrl_hdt.collectors.online import (ONLINE_KEYS, RETURN_KEY, EpsilonGreedy, OnlineEpisodeBuffer,
                                           episode_returns, make_collector, make_rollout_env)

__all__ = ["EpsilonGreedy", "OnlineEpisodeBuffer", "episode_returns", "make_collector", "make_rollout_env",
           "ONLINE_KEYS", "RETURN_KEY"]
