"""The noisy expert: a scripted expert with seeded Gaussian action noise (expert collection, and
the expert-quality check of :mod:`torchrl_hdt.envs.expert_quality`)."""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase

__all__ = ["NoisyPolicy"]


class NoisyPolicy:
    """Wraps an expert: ``action = clip(expert(td)["action"] + noise * N(0, 1), -1, 1)``.

    Written by hand rather than TorchRL's ``AdditiveGaussianModule`` because the noise must come from
    per-episode seeded generators (reproducible, worker-independent) and needs no annealing.

    Args:
        expert: callable writing ``"action"`` into the tensordict it is given.
        noise: standard deviation of the Gaussian action noise (0: the expert itself).
        seed: seed of the noise generator; a list of seeds for a batch of envs (one generator each).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = NoisyPolicy(lambda td: td.set("action", torch.zeros(2)), noise=10.0, seed=0)
        >>> policy(TensorDict())["action"].abs().tolist()
        [1.0, 1.0]
        >>> batched = NoisyPolicy(lambda td: td.set("action", torch.zeros(3, 2)), noise=0.1, seed=[0, 1, 0])
        >>> a = batched(TensorDict(batch_size=[3]))["action"]
        >>> bool((a[0] == a[2]).all()), bool((a[0] == a[1]).all())
        (True, False)
    """

    def __init__(self, expert: Callable, noise: float, seed: int | Sequence[int]):
        self.expert, self.noise = expert, noise
        seeds = [seed] if isinstance(seed, int) else list(seed)
        self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        td = self.expert(td)
        if self.noise > 0:
            action = td.get("action")
            per_env = action.shape[-1:]
            eps = torch.stack([torch.randn(per_env, generator=g, dtype=action.dtype)
                               for g in self.generators]).reshape(action.shape)
            td.set("action", (action + self.noise * eps).clamp(-1.0, 1.0))
        return td
