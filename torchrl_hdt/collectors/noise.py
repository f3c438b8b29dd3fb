"""Gaussian action noise for meta-LfO's rollouts: TorchRL's ``AdditiveGaussianModule`` with a
scale per env, its own generator, the ``"explored"`` flags of :class:`EpsilonGreedy` and, on
request, noise correlated from step to step (a discretised Ornstein-Uhlenbeck process)."""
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

    With ``correlation`` ρ > 0 the noise of an env is an AR(1) process, a discretised
    Ornstein-Uhlenbeck one (TorchRL's ``OrnsteinUhlenbeckProcessModule``, here with its own
    generator and no state in the tensordict): ``n_t = ρ n_{t-1} + sqrt(1 - ρ^2) std ε_t``, started
    afresh (``n_0 = std ε_0``) at every step whose ``step_count`` (TorchRL's ``StepCounter``) is 0.
    Every step's noise keeps the std ``std``, but it pushes the same way for ~1 / (1 - ρ) steps, so
    an episode drifts from the policy's path instead of jittering around it. ρ = 0 (the default) is
    the independent noise above, draw for draw.

    Args:
        std: the noise's standard deviation (in action units); a 1-D sequence gives every env of
            the batch its own (``[0.0, 0.2, 0.2]``: the first env runs greedily).
        low, high: action bounds, when no ``spec`` is given.
        correlation: ρ in ``[0, 1)``, the noise's correlation from one step of an episode to the next.
        spec: a bounded action spec (e.g. ``env.action_spec``); its bounds win over ``low`` / ``high``.
        action_key, explored_key, seed: as :class:`EpsilonGreedy`.
        step_count_key: where the steps' index in their episode is (read only when ``correlation > 0``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> noise = GaussianNoise([0.0, 0.3], low=-1.0, high=1.0, seed=0)
        >>> td = noise(TensorDict(action=torch.full((2, 1000), 0.9), batch_size=[2]))
        >>> td["action"][0].eq(0.9).all().item(), td["explored"].squeeze(-1).tolist()
        (True, [False, True])
        >>> round(td["action"][1].std().item(), 1), td["action"].max().item() <= 1.0
        (0.2, True)
        >>> drift, zero = GaussianNoise(0.1, correlation=0.9, seed=0), torch.zeros(1, 1)
        >>> n = torch.cat([drift(TensorDict(action=zero, step_count=torch.full((1, 1), t), batch_size=[1]))["action"]
        ...                for t in range(5000)]).squeeze(-1)  # one 5,000-step episode
        >>> round(n.std().item(), 1), round(torch.corrcoef(torch.stack([n[1:], n[:-1]]))[0, 1].item(), 1)
        (0.1, 0.9)
    """

    def __init__(self, std, low=-1.0, high=1.0, *, correlation: float = 0.0, spec: Bounded | None = None,
                 action_key: NestedKey = "action", explored_key: NestedKey = "explored",
                 step_count_key: NestedKey = "step_count", seed: int = 0):
        if not 0.0 <= correlation < 1.0:
            raise ValueError(f"correlation must be in [0, 1), got {correlation}")
        stds = per_env(std, "std", upper=None)
        spec = bounded_spec(low, high, spec)
        super().__init__(spec, sigma_init=1.0, sigma_end=1.0, annealing_num_steps=1, action_key=action_key)
        self.register_buffer("sigma_init", stds.clone())
        self.register_buffer("sigma_end", stds.clone())
        self.register_buffer("sigma", stds.clone())
        self._own_state(spec, action_key, explored_key, seed)
        self.correlation, self.step_count_key = float(correlation), step_count_key
        self._noise: torch.Tensor | None = None  # the last step's unit noise per env (correlation > 0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch, device = action.shape[:-1], action.device
        std = self.sigma
        self._check_batch(std, batch, "noise scales")
        explore = torch.zeros(batch, dtype=torch.bool, device=device)
        if exploration_type() in (ExplorationType.RANDOM, None) and bool(std.any()):
            std = std.to(device).reshape(*([1] * (len(batch) - 1)), -1) if std.dim() else std.to(device)
            explore = (std > 0).expand(batch)
            noise = torch.randn(action.shape, generator=self.generator)
            if self.correlation:
                noise = self._correlated(noise, tensordict)
            noise = noise.to(device)
            noisy = action + std.unsqueeze(-1) * noise
            clipped = torch.minimum(torch.maximum(noisy, self.low.to(device)), self.high.to(device))
            tensordict.set(self.action_key, clipped.to(action.dtype))
        tensordict.set(self.explored_key, explore.unsqueeze(-1))
        return tensordict

    def _correlated(self, noise: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """The AR(1) step from the last step's unit noise, restarted where ``step_count == 0``."""
        step = tensordict.get(self.step_count_key, None)
        if step is None:
            raise KeyError(f"correlated noise restarts at every episode's first step: the tensordict needs "
                           f"{self.step_count_key!r} (TorchRL's StepCounter)")
        start = step.reshape(noise.shape[:-1]).cpu().eq(0).unsqueeze(-1)
        last = self._noise
        if last is None or last.shape != noise.shape:
            if not bool(start.all()):
                raise ValueError(f"correlated noise: the batch {tuple(noise.shape[:-1])} changed shape or "
                                 "began mid-episode (every step_count must be 0 at the first call)")
            last = noise
        rho = self.correlation
        noise = torch.where(start, noise, rho * last + (1.0 - rho ** 2) ** 0.5 * noise)
        self._noise = noise
        return noise
