"""The baselines' networks: TorchRL ``MLP`` s on the normalised agent observation, wrapped as
TorchRL actors and value operators.

* :func:`make_actor`: deterministic (BC, TD3+BC: ``tanh`` of an MLP, writes ``"action"``) or a
  ``ProbabilisticActor``: a ``TanhNormal`` (CQL, SAC's) or a Gaussian around a ``tanh`` mean with
  a state-independent scale (IQL's own actor, :class:`TanhMeanScale`);
* :func:`make_qvalue`: ``Q(observation, action)`` writing ``"state_action_value"``;
* :func:`make_value`: ``V(observation)`` writing ``"state_value"`` (IQL);
* :class:`GreedyPolicy`: the env policy of evaluation and online collection (a probabilistic
  actor's deterministic action, whatever exploration type the caller set).

Every network normalises its observation with the training tasks' statistics
(:class:`NormalizedMLP`, buffers saved with the weights), as the DT does.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator

from torchrl_hdt.device import module_device

__all__ = ["NormalizedMLP", "TanhMeanScale", "make_actor", "make_qvalue", "make_value", "GreedyPolicy", "action_spec",
           "ACTORS"]

#: the actors :func:`make_actor` builds
ACTORS = ("deterministic", "tanh-normal", "normal")


class NormalizedMLP(nn.Module):
    """``mlp(cat((observation - obs_loc) / obs_scale, *others))``, then ``head``.

    Args:
        obs_dim: observation size.
        extra_dim: size of the other inputs (the action of a Q-network).
        out_features: output size.
        hidden: hidden layer sizes (ReLU).
        head: module applied to the output (``nn.Tanh()``, ``NormalParamExtractor()``, ...).

    Examples:
        >>> import torch
        >>> net = NormalizedMLP(3, 2, 1, hidden=(16,))
        >>> net.set_stats(obs_loc=[1.0, 0.0, 0.0], obs_scale=[2.0, 1.0, 1.0])
        >>> net(torch.zeros(5, 3), torch.zeros(5, 2)).shape
        torch.Size([5, 1])
    """

    def __init__(self, obs_dim: int, extra_dim: int, out_features: int, hidden: Sequence[int],
                 head: nn.Module | None = None):
        super().__init__()
        self.register_buffer("obs_loc", torch.zeros(obs_dim))
        self.register_buffer("obs_scale", torch.ones(obs_dim))
        self.mlp = MLP(in_features=obs_dim + extra_dim, out_features=out_features, num_cells=list(hidden),
                       activation_class=nn.ReLU)
        self.head = head if head is not None else nn.Identity()

    @torch.no_grad()
    def set_stats(self, obs_loc, obs_scale) -> None:
        """Copies the observation statistics in (lists, arrays or tensors)."""
        obs_scale = torch.as_tensor(obs_scale, dtype=torch.float32)
        if obs_scale.shape != self.obs_scale.shape or not bool((obs_scale > 0).all()):
            raise ValueError(f"obs_scale must be {tuple(self.obs_scale.shape)} positive values, got {obs_scale}")
        self.obs_loc.copy_(torch.as_tensor(obs_loc, dtype=torch.float32))
        self.obs_scale.copy_(obs_scale)

    def forward(self, observation: torch.Tensor, *others: torch.Tensor) -> torch.Tensor:
        return self.head(self.mlp((observation - self.obs_loc) / self.obs_scale, *others))


def action_spec(act_dim: int) -> Bounded:
    """The suites' action space: ``[-1, 1]`` per dimension."""
    return Bounded(-1.0, 1.0, shape=(act_dim,))


class TanhMeanScale(nn.Module):
    """``x -> (tanh(x), exp(log_scale))``: a Gaussian's mean inside ``[-1, 1]`` and one learned,
    state-independent scale per action dimension (clamped to ``exp([-5, 2])``), IQL's own actor
    head (its ``tanh_squash_distribution=False``): the log-likelihood of an action at the bound
    stays finite, where a ``TanhNormal``'s ``atanh(±1)`` makes it -28 and its gradient ~80x
    any other's (expert actions clipped at ±1 then drive the fit).

    Examples:
        >>> import torch
        >>> loc, scale = TanhMeanScale(2)(torch.full((3, 2), 10.0))
        >>> bool((loc <= 1).all()), scale.shape
        (True, torch.Size([3, 2]))
    """

    def __init__(self, act_dim: int):
        super().__init__()
        self.log_scale = nn.Parameter(torch.zeros(act_dim))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return x.tanh(), self.log_scale.clamp(-5.0, 2.0).exp().expand_as(x)


def make_actor(obs_dim: int, act_dim: int, hidden: Sequence[int], kind: str = "deterministic") -> TensorDictModuleBase:
    """``"observation" -> "action"``, one of :data:`ACTORS`: ``tanh(MLP)`` (``"deterministic"``),
    a ``TanhNormal`` (``"tanh-normal"``) or a Gaussian with :class:`TanhMeanScale`'s mean and
    scale (``"normal"``, its samples clamped into ``[-1, 1]``); the probabilistic ones also
    write ``"loc"`` and ``"scale"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_actor(4, 2, (32,), "tanh-normal")
        >>> actor(TensorDict(observation=torch.randn(3, 4), batch_size=[3]))["action"].shape
        torch.Size([3, 2])
    """
    if kind not in ACTORS:
        raise ValueError(f"actor must be one of {', '.join(ACTORS)}, got {kind!r}")
    if kind == "deterministic":
        return TensorDictModule(NormalizedMLP(obs_dim, 0, act_dim, hidden, nn.Tanh()), ["observation"], ["action"])
    if kind == "tanh-normal":
        net = NormalizedMLP(obs_dim, 0, 2 * act_dim, hidden, NormalParamExtractor())
        dist = dict(distribution_class=TanhNormal, distribution_kwargs={"low": -1.0, "high": 1.0})
    else:
        net = NormalizedMLP(obs_dim, 0, act_dim, hidden, TanhMeanScale(act_dim))
        dist = dict(distribution_class=IndependentNormal, safe=True)
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              spec=action_spec(act_dim), return_log_prob=False, **dist)


def make_qvalue(obs_dim: int, act_dim: int, hidden: Sequence[int]) -> ValueOperator:
    """``("observation", "action") -> "state_action_value"``."""
    return ValueOperator(NormalizedMLP(obs_dim, act_dim, 1, hidden), in_keys=["observation", "action"])


def make_value(obs_dim: int, hidden: Sequence[int]) -> ValueOperator:
    """``"observation" -> "state_value"``."""
    return ValueOperator(NormalizedMLP(obs_dim, 0, 1, hidden), in_keys=["observation"])


class GreedyPolicy(TensorDictModuleBase):
    """Runs ``actor`` under ``ExplorationType.DETERMINISTIC`` (a ``TanhNormal``'s deterministic
    action), whatever the caller set: TorchRL's ``Collector`` samples by default, and the
    baselines explore online as HDT does, ε-greedily around the greedy action. The actor runs on
    its device: observations are moved in and actions out, the envs' tensordicts stay where they
    are.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = GreedyPolicy(make_actor(4, 2, (32,), "tanh-normal"))
        >>> td = TensorDict(observation=torch.randn(3, 4), batch_size=[3])
        >>> torch.equal(policy(td.clone())["action"], policy(td.clone())["action"])
        True
    """

    def __init__(self, actor: TensorDictModuleBase):
        super().__init__()
        self.actor = actor
        self.in_keys, self.out_keys = ["observation"], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        device = module_device(self.actor, obs.device)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            if device == obs.device:
                return self.actor(tensordict)
            out = self.actor(TensorDict(observation=obs.to(device), batch_size=tensordict.batch_size, device=device))
        return tensordict.set("action", out.get("action").to(obs.device))
