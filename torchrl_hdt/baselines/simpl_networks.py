"""SiMPL's networks: plain modules, and the TorchRL actor, critic and env policy built from them.

* :class:`SkillModel`: SPiRL's skill VAE and skill prior: the encoder ``q(z | a_{1:H})`` (an MLP
  over the ``H`` flattened actions: SPiRL's is an LSTM), the closed-loop decoder
  ``(state, z) -> action`` (SiMPL's) and the prior ``p(z | s_1)``, diagonal Gaussians;
* :class:`TaskEncoder`: SiMPL's permutation-invariant encoder of high-level transitions
  ``(s, z, R, s')`` into a Gaussian task embedding ``e`` (mean-pooled MLP features, PEARL-style;
  SiMPL's is a set transformer);
* :func:`make_high_level_actor`, :func:`make_high_level_qvalue`: ``pi(z | s, e)`` (a TorchRL
  ``ProbabilisticActor`` with a :class:`RegularisedNormal`: skills are unbounded Gaussians, as the
  prior, scored against a regulariser) and ``Q(s, e, z)``, the networks of TorchRL's ``SACLoss``
  (the skill is its ``"action"``);
* :class:`SkillPolicy`: the env policy: every ``H`` steps the high-level policy picks a skill
  (its mean, or a sample where an env explores), and the decoder turns it into actions.

Every network normalises states with the training tasks' statistics
(:class:`~torchrl_hdt.baselines.networks.NormalizedMLP`, see :func:`set_observation_stats`).
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torch import nn
from torch.distributions import Normal, kl_divergence
from torchrl.data import Unbounded
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

from torchrl_hdt.baselines.networks import NormalizedMLP
from torchrl_hdt.device import module_device

__all__ = ["SkillModel", "TaskEncoder", "RegularisedNormal", "make_high_level_actor", "make_high_level_qvalue",
           "SkillPolicy", "skill_params", "start_at_prior", "set_observation_stats", "TASK_KEY", "POLICY_TASK_KEY",
           "REGULARISER_KEYS"]

#: the task embedding the critic reads (meta-training: with gradients into the task encoder)
TASK_KEY = "task_embedding"
#: the task embedding the actor reads (meta-training: detached, as PEARL trains the encoder
#: through the critic only)
POLICY_TASK_KEY = "policy_task_embedding"
#: the regulariser's Gaussian ``(loc, scale)`` at a state, which the high-level actor's
#: distribution reads beside its own (:class:`RegularisedNormal`)
REGULARISER_KEYS = ("regulariser_loc", "regulariser_scale")


def set_observation_stats(module: nn.Module, stats: dict | None) -> nn.Module:
    """Copies the observation statistics into every
    :class:`~torchrl_hdt.baselines.networks.NormalizedMLP` of ``module``, tiled where one
    normalises several states at once (the task encoder's ``(s, s')``)."""
    if stats is not None:
        loc, scale = (torch.as_tensor(stats[k], dtype=torch.float32) for k in ("obs_loc", "obs_scale"))
        for m in module.modules():
            if isinstance(m, NormalizedMLP):
                copies = m.obs_loc.numel() // loc.numel()
                m.set_stats(loc.repeat(copies), scale.repeat(copies))
    return module


class SkillModel(nn.Module):
    """The skill VAE (encoder, closed-loop decoder) and the skill prior.

    Args:
        obs_dim, act_dim: sizes.
        horizon: ``H``.
        skill_dim: size of ``z``.
        hidden: hidden layer sizes.

    Examples:
        >>> import torch
        >>> skills = SkillModel(obs_dim=4, act_dim=2, horizon=3, skill_dim=5, hidden=(16,))
        >>> losses = skills.loss(torch.randn(8, 3, 4), torch.rand(8, 3, 2) * 2 - 1, beta=5e-4)
        >>> sorted(losses)
        ['loss_kl', 'loss_prior', 'loss_reconstruction']
        >>> skills.encode(torch.zeros(8, 3, 2)).shape, skills.decoder(torch.zeros(8, 4), torch.zeros(8, 5)).shape
        (torch.Size([8, 5]), torch.Size([8, 2]))
    """

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, skill_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.horizon, self.act_dim = horizon, act_dim
        self.encoder = nn.Sequential(MLP(in_features=horizon * act_dim, out_features=2 * skill_dim,
                                         num_cells=list(hidden), activation_class=nn.ReLU), NormalParamExtractor())
        self.decoder = NormalizedMLP(obs_dim, skill_dim, act_dim, hidden, nn.Tanh())
        self.prior = NormalizedMLP(obs_dim, 0, 2 * skill_dim, hidden, NormalParamExtractor())

    def posterior(self, action: torch.Tensor) -> Normal:
        """``q(z | a_{1:H})`` from actions ``[..., H, act_dim]``."""
        if action.shape[-2:] != (self.horizon, self.act_dim):
            raise ValueError(f"action must be [..., {self.horizon}, {self.act_dim}] (H actions), "
                             f"got {tuple(action.shape)}")
        return Normal(*self.encoder(action.flatten(-2)))

    def prior_dist(self, observation: torch.Tensor) -> Normal:
        """``p(z | s)``."""
        return Normal(*self.prior(observation))

    def encode(self, action: torch.Tensor) -> torch.Tensor:
        """The posterior mean: the skill a window of ``H`` actions is labelled with."""
        return self.posterior(action).loc

    def loss(self, observation: torch.Tensor, action: torch.Tensor, beta: float) -> dict[str, torch.Tensor]:
        """SPiRL's losses on windows ``[N, H, *]``: the decoder's action MSE (summed over action
        dims, SPiRL's unit-variance Gaussian likelihood), ``beta`` times the posterior's KL to
        ``N(0, I)`` and the prior's KL from the (detached) posterior, ``KL(q || p)``."""
        if observation.shape[:-1] != action.shape[:-1]:
            raise ValueError(f"observation {tuple(observation.shape)} and action {tuple(action.shape)} "
                             "windows differ in shape")
        q = self.posterior(action)
        z = q.rsample()
        recon = self.decoder(observation, z.unsqueeze(-2).expand(*observation.shape[:-1], z.shape[-1]))
        standard = Normal(torch.zeros_like(q.loc), torch.ones_like(q.scale))
        detached = Normal(q.loc.detach(), q.scale.detach())
        return {"loss_reconstruction": (recon - action).pow(2).sum(-1).mean(),
                "loss_kl": beta * kl_divergence(q, standard).sum(-1).mean(),
                "loss_prior": kl_divergence(detached, self.prior_dist(observation[..., 0, :])).sum(-1).mean()}


class TaskEncoder(nn.Module):
    """``(s, z, R, s')`` high-level transitions ``[..., C, *]`` -> ``(loc, scale)`` of the task
    embedding ``[..., task_dim]``: per-transition MLP features, averaged over the ``C``
    transitions (any ``C``, in any order), then a linear Gaussian head.

    Examples:
        >>> import torch
        >>> enc = TaskEncoder(obs_dim=4, skill_dim=3, task_dim=2, hidden=(16,))
        >>> s, z, r = torch.randn(5, 7, 4), torch.randn(5, 7, 3), torch.randn(5, 7, 1)
        >>> loc, scale = enc(s, z, r, s)
        >>> loc.shape, bool((scale > 0).all())
        (torch.Size([5, 2]), True)
        >>> perm = torch.randperm(7)
        >>> torch.allclose(enc(s[:, perm], z[:, perm], r[:, perm], s[:, perm])[0], loc, atol=1e-6)
        True
    """

    def __init__(self, obs_dim: int, skill_dim: int, task_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.features = NormalizedMLP(2 * obs_dim, skill_dim + 1, hidden[-1], hidden[:-1])
        self.head = nn.Sequential(nn.ReLU(), nn.Linear(hidden[-1], 2 * task_dim), NormalParamExtractor())

    def forward(self, observation: torch.Tensor, skill: torch.Tensor, reward: torch.Tensor,
                next_observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if observation.dim() < 2 or observation.shape[-2] == 0:
            raise ValueError(f"the task encoder needs a non-empty set of transitions [..., C, obs_dim], "
                             f"got observation {tuple(observation.shape)}")
        h = self.features(torch.cat([observation, next_observation], -1), skill, reward)
        return self.head(h.mean(-2))


class RegularisedNormal(IndependentNormal):
    """The high-level policy ``pi = N(loc, scale)`` whose ``log_prob(z)`` is
    ``log pi(z) - log q(z)``, ``q = N(regulariser_loc, regulariser_scale)``: sampling is ``pi``'s.

    Given to TorchRL's ``SACLoss``, its entropy term ``alpha log pi(z)`` (``z ~ pi``, in the actor
    loss and the critic's target) becomes the one-sample estimate of ``alpha KL(pi || q)``: the
    KL-regularised SAC of SPiRL and SiMPL, with ``q`` the skill prior ``p(z | s)`` in
    meta-training and the frozen meta-trained policy in fine-tuning. The penalty acts on the
    policy's own skills, where an unbounded Gaussian's plain entropy bonus would grow its scale
    without end.

    Examples:
        >>> import torch
        >>> pi = RegularisedNormal(torch.zeros(3), torch.ones(3), torch.zeros(3), torch.ones(3))
        >>> float(pi.log_prob(torch.randn(3)))  # pi == q: no penalty
        0.0
        >>> far = RegularisedNormal(torch.zeros(3), torch.ones(3), torch.full((3,), 4.0), torch.ones(3))
        >>> bool(far.log_prob(torch.zeros(3)) > 0)
        True
    """

    num_params: int = 4

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, regulariser_loc: torch.Tensor,
                 regulariser_scale: torch.Tensor, **kwargs):
        super().__init__(loc, scale, **kwargs)
        self.regulariser = Normal(regulariser_loc, regulariser_scale)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return super().log_prob(value) - self.regulariser.log_prob(value).sum(-1)


def make_high_level_actor(obs_dim: int, task_dim: int, skill_dim: int, hidden: Sequence[int],
                          task_key: str = POLICY_TASK_KEY) -> ProbabilisticActor:
    """``pi(z | s, e)``: ``("observation", task_key) -> "action"`` (the skill), a diagonal
    Gaussian (``"loc"``, ``"scale"``) scored against the regulariser the tensordict carries
    (:data:`REGULARISER_KEYS`, :class:`RegularisedNormal`); :func:`skill_params` reads ``pi``
    alone.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_high_level_actor(4, 2, 3, (16,))
        >>> td = TensorDict(observation=torch.randn(6, 4), policy_task_embedding=torch.zeros(6, 2),
        ...                 regulariser_loc=torch.zeros(6, 3), regulariser_scale=torch.ones(6, 3), batch_size=[6])
        >>> actor(td)["action"].shape
        torch.Size([6, 3])
        >>> skill_params(actor, torch.randn(6, 4), torch.zeros(2))[0].shape
        torch.Size([6, 3])
    """
    net = NormalizedMLP(obs_dim, task_dim, 2 * skill_dim, hidden, NormalParamExtractor())
    return ProbabilisticActor(TensorDictModule(net, ["observation", task_key], ["loc", "scale"]),
                              in_keys=["loc", "scale", *REGULARISER_KEYS], spec=Unbounded(skill_dim),
                              distribution_class=RegularisedNormal, return_log_prob=False)


def skill_params(actor: ProbabilisticActor, observation: torch.Tensor,
                 task_embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``pi(z | s, e)``'s ``(loc, scale)`` for states ``[N, obs_dim]`` and one embedding
    ``[task_dim]``, on the actor's device (no regulariser needed)."""
    n = observation.shape[0]
    td = TensorDict({"observation": observation, POLICY_TASK_KEY: task_embedding.expand(n, -1)}, batch_size=[n])
    params = actor.get_dist_params(td)
    return params["loc"], params["scale"]


@torch.no_grad()
def start_at_prior(actor: ProbabilisticActor, prior: NormalizedMLP) -> ProbabilisticActor:
    """Sets ``pi(z | s, e)``'s weights to the skill prior's, ``e``'s input weights to zero: the
    policy starts as ``p(z | s)`` for every ``e``, at zero KL, as SiMPL's meta-policy (a residual
    on the prior) starts. Both networks must have the same hidden sizes.

    Examples:
        >>> import torch
        >>> skills = SkillModel(4, 2, horizon=3, skill_dim=5, hidden=(16,))
        >>> actor = start_at_prior(make_high_level_actor(4, 2, 5, (16,)), skills.prior)
        >>> s = torch.randn(6, 4)
        >>> torch.allclose(skill_params(actor, s, torch.randn(2))[0], skills.prior_dist(s).loc)
        True
    """
    net = actor.module[0].module
    mine = [m for m in net.mlp.modules() if isinstance(m, nn.Linear)]
    theirs = [m for m in prior.mlp.modules() if isinstance(m, nn.Linear)]
    if [m.out_features for m in mine] != [m.out_features for m in theirs]:
        raise ValueError("the high-level actor and the skill prior differ in their layers")
    for i, (a, b) in enumerate(zip(mine, theirs)):
        extra = a.in_features - b.in_features
        a.weight.copy_(torch.cat([b.weight, b.weight.new_zeros(b.out_features, extra)], 1) if i == 0 else b.weight)
        a.bias.copy_(b.bias)
    net.obs_loc.copy_(prior.obs_loc)
    net.obs_scale.copy_(prior.obs_scale)
    return actor


def make_high_level_qvalue(obs_dim: int, task_dim: int, skill_dim: int, hidden: Sequence[int]) -> ValueOperator:
    """``Q(s, e, z)``: ``("observation", "task_embedding", "action") -> "state_action_value"``."""
    return ValueOperator(NormalizedMLP(obs_dim, task_dim + skill_dim, 1, hidden),
                         in_keys=["observation", TASK_KEY, "action"])


class SkillPolicy(TensorDictModuleBase):
    """The hierarchical env policy: where ``step_count`` is a multiple of ``horizon`` the
    high-level ``actor`` picks a new skill for ``task_embedding`` (its mean, or a sample for the
    envs flagged in ``explore``); every step the ``decoder`` maps ``(observation, skill)`` to the
    action. Writes ``"action"`` and ``"skill"`` (the skill in use). The skills of the running
    episodes are kept between calls; the networks run on their device, the envs' tensordicts stay
    where they are.

    Args:
        actor: ``pi(z | s, e)`` (:func:`make_high_level_actor`).
        decoder: ``(observation, z) -> action`` (:attr:`SkillModel.decoder`).
        horizon: ``H``.
        task_embedding: ``e`` ``[task_dim]`` (read at every decision: an in-place change is seen).
        explore: one flag per env (sample the skill) or ``None`` (every env greedy).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> skills = SkillModel(4, 2, horizon=3, skill_dim=5, hidden=(16,))
        >>> policy = SkillPolicy(make_high_level_actor(4, 2, 5, (16,)), skills.decoder, 3, torch.zeros(2))
        >>> td = TensorDict(observation=torch.randn(6, 4), step_count=torch.zeros(6, 1, dtype=torch.long),
        ...                 batch_size=[6])
        >>> out = policy(td)
        >>> out["action"].shape, out["skill"].shape
        (torch.Size([6, 2]), torch.Size([6, 5]))
    """

    def __init__(self, actor: TensorDictModuleBase, decoder: nn.Module, horizon: int, task_embedding: torch.Tensor,
                 explore: Sequence[bool] | None = None):
        super().__init__()
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.actor, self.decoder, self.horizon, self.task_embedding = actor, decoder, horizon, task_embedding
        self.explore = None if explore is None else torch.as_tensor(explore, dtype=torch.bool)
        self.in_keys, self.out_keys = ["observation", "step_count"], ["action", "skill"]
        self._skill: torch.Tensor | None = None

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        env_obs = tensordict.get("observation")
        batch, device = env_obs.shape[:-1], module_device(self.decoder, env_obs.device)
        obs = env_obs.reshape(-1, env_obs.shape[-1]).to(device).float()
        n = obs.shape[0]
        if self.explore is not None and self.explore.numel() != n:
            raise ValueError(f"{self.explore.numel()} exploration flags for a batch of {n} envs")
        new = tensordict.get("step_count").reshape(n).to(device) % self.horizon == 0
        stale = self._skill is None or self._skill.shape[0] != n or self._skill.device != device
        if stale or bool(new.any()):
            loc, scale = skill_params(self.actor, obs, self.task_embedding.to(device))
            skill = loc
            if self.explore is not None and bool(self.explore.any()):
                skill = torch.where(self.explore.to(device).unsqueeze(-1), Normal(loc, scale).sample(), skill)
            self._skill = skill if stale else torch.where(new.unsqueeze(-1), skill, self._skill)
        action = self.decoder(obs, self._skill)
        tensordict.set("action", action.reshape(*batch, -1).to(env_obs.device))
        tensordict.set("skill", self._skill.reshape(*batch, -1).to(env_obs.device))
        return tensordict
