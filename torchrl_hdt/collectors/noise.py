"""Gaussian action noise for meta-LfO's rollouts: TorchRL's ``AdditiveGaussianModule`` with a
scale per env, its own generator and the ``"explored"`` flags of :class:`EpsilonGreedy`."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import AdditiveGaussianModule

from torchrl_hdt.collectors.online import SeededExploration, bounded_spec, per_env

__all__ = ["GaussianNoise"]


class GaussianNoise(SeededExploration, AdditiveGaussianModule):
    """Adds ``N(0, std^2)`` to every component of ``"action"`` at every step, clipped to the
    spec's ``[low, high]``: a nearby action, where ε-greedy (:class:`EpsilonGreedy`) replaces a
    fraction of the steps by uniform draws anywhere in the box.

    On Meta-World, where an action moves the gripper, ε = 0.2 uniform actions throw a good
    policy off its path (ML45 validation, push: mean return 954 greedy, 379 with ε = 0.2, 721
    with std 0.2; ``python -m torchrl_hdt.reproduce --explore``, README, "Meta-World ML45 on a
    CPU"), while both spread the returns the reward-only selection rule reads.

    Every step of an env with ``std > 0`` is flagged ``"explored"`` (bool ``[..., 1]``): the
    action executed is not the policy's, so :func:`~torchrl_hdt.train.selection.imitation_mask`
    treats it like an ε-greedy one (``imitate_exploration="selected"`` imitates the noisy
    actions of the selected episodes). As :class:`EpsilonGreedy`, it acts only under
    ``set_exploration_type(RANDOM)`` (TorchRL's collectors' default) or when no type is set, and
    draws from its own seeded ``torch.Generator`` (:meth:`set_seed`), not the global RNG. ``sigma``
    (``std``, a buffer per env) anneals with TorchRL's ``step()``; the stages keep it constant.

    Args:
        std: the noise's standard deviation (in action units); a 1-D sequence gives every env of
            the batch its own (``[0.0, 0.2, 0.2]``: the first env runs greedily).
        low, high: action bounds, when no ``spec`` is given.
        spec: a bounded action spec (e.g. ``env.action_spec``); its bounds win over ``low`` / ``high``.
        action_key, explored_key, seed: as :class:`EpsilonGreedy`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> noise = GaussianNoise([0.0, 0.3], low=-1.0, high=1.0, seed=0)
        >>> td = noise(TensorDict(action=torch.full((2, 1000), 0.9), batch_size=[2]))
        >>> td["action"][0].eq(0.9).all().item(), td["explored"].squeeze(-1).tolist()
        (True, [False, True])
        >>> round(td["action"][1].std().item(), 1), td["action"].max().item() <= 1.0
        (0.2, True)
    """

    def __init__(self, std, low=-1.0, high=1.0, *, spec: Bounded | None = None, action_key: NestedKey = "action",
                 explored_key: NestedKey = "explored", seed: int = 0):
        stds = per_env(std, "std", upper=None)
        spec = bounded_spec(low, high, spec)
        super().__init__(spec, sigma_init=1.0, sigma_end=1.0, annealing_num_steps=1, action_key=action_key)
        self.register_buffer("sigma_init", stds.clone())
        self.register_buffer("sigma_end", stds.clone())
        self.register_buffer("sigma", stds.clone())
        self._own_state(spec, action_key, explored_key, seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch, device = action.shape[:-1], action.device
        std = self.sigma
        self._check_batch(std, batch, "noise scales")
        explore = torch.zeros(batch, dtype=torch.bool, device=device)
        if exploration_type() in (ExplorationType.RANDOM, None) and bool(std.any()):
            std = std.to(device).reshape(*([1] * (len(batch) - 1)), -1) if std.dim() else std.to(device)
            explore = (std > 0).expand(batch)
            noise = torch.randn(action.shape, generator=self.generator).to(device)
            noisy = action + std.unsqueeze(-1) * noise
            clipped = torch.minimum(torch.maximum(noisy, self.low.to(device)), self.high.to(device))
            tensordict.set(self.action_key, clipped.to(action.dtype))
        tensordict.set(self.explored_key, explore.unsqueeze(-1))
        return tensordict
