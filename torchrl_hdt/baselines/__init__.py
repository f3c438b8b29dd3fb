"""The paper's offline-RL baselines (appendix: BC, TD3+BC, CQL, IQL, run there with d3rlpy) as
TorchRL pipelines: presets (:mod:`~torchrl_hdt.baselines.specs`), networks, the learner around
TorchRL's losses (:mod:`~torchrl_hdt.baselines.agent`), transitions, the offline stage and the
adaptation the reproduction runner calls; and SiMPL, the main text's skill-based meta-RL baseline
(:mod:`~torchrl_hdt.baselines.simpl`, :mod:`~torchrl_hdt.baselines.simpl_adapt`)."""
from torchrl_hdt.baselines.adapt import BaselineAdaptation
from torchrl_hdt.baselines.agent import Agent, make_loss
from torchrl_hdt.baselines.offline import BaselineOffline, baseline_key, run_baseline_offline
from torchrl_hdt.baselines.simpl import SimplOffline, run_simpl_offline
from torchrl_hdt.baselines.simpl_adapt import SimplAdaptation
from torchrl_hdt.baselines.simpl_specs import SIMPL_PRESETS, SimplSpec, get_simpl_preset
from torchrl_hdt.baselines.specs import BASELINE_PRESETS, BaselineSpec, get_baseline_preset
from torchrl_hdt.baselines.transitions import episode_transitions, transition_buffer

__all__ = ["Agent", "make_loss", "BaselineAdaptation", "BaselineOffline", "baseline_key", "run_baseline_offline",
           "BASELINE_PRESETS", "BaselineSpec", "get_baseline_preset", "episode_transitions", "transition_buffer",
           "SimplOffline", "run_simpl_offline", "SimplAdaptation", "SIMPL_PRESETS", "SimplSpec", "get_simpl_preset"]
