"""One baseline's learner: its networks, TorchRL loss, optimiser and target-network updates.

The losses are TorchRL's, never re-implemented: ``TD3BCLoss``, ``CQLLoss`` and ``IQLLoss`` (two
Q-networks each, targets updated by ``SoftUpdate``), and for BC the action-MSE loss every HDT stage
uses (:func:`~torchrl_hdt.objectives.make_dt_loss`, TorchRL's ``DTLoss`` on the actor's ``"action"``). Every
``loss_*`` term of a loss is summed into one backward pass and one Adam step (TorchRL's losses
detach what each term must not train), CQL's actor term being ``loss_actor_bc`` for the first
``spec.bc_warmup`` updates and ``loss_actor`` after, with the actor's parameters at ``actor_lr`` and the rest
(critics, CQL's entropy coefficient) at ``critic_lr``. The networks live on ``device``; batches
come from the CPU and are moved there (:func:`~torchrl_hdt.device.to_device`), as the DT's.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_hdt.baselines.specs import BaselineSpec
    >>> agent = Agent(BaselineSpec("td3bc", hidden=(32,), batch_size=8), obs_dim=4, act_dim=2)
    >>> n = 8
    >>> batch = TensorDict({"observation": torch.randn(n, 4), "action": torch.rand(n, 2) * 2 - 1,
    ...                     ("next", "observation"): torch.randn(n, 4), ("next", "reward"): torch.ones(n, 1),
    ...                     ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
    ...                     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
    >>> sorted(agent.update(batch))
    ['loss', 'loss_actor', 'loss_qvalue']
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.objectives import CQLLoss, IQLLoss, LossModule, SoftUpdate, TD3BCLoss

from torchrl_hdt.baselines.networks import (GreedyPolicy, NormalizedMLP, action_spec, make_actor, make_qvalue,
                                            make_value)
from torchrl_hdt.baselines.specs import BaselineSpec
from torchrl_hdt.device import to_device
from torchrl_hdt.objectives import make_dt_loss

__all__ = ["Agent", "make_loss"]


def make_loss(spec: BaselineSpec, actor: TensorDictModuleBase, obs_dim: int, act_dim: int,
              stats: dict | None = None, device: torch.device | str = "cpu") -> LossModule:
    """The TorchRL loss of ``spec.algorithm`` training ``actor`` and fresh critics on ``device``
    (``actor``'s; normalising with ``stats``: they are copied into the loss's target networks as
    it is built)."""
    if spec.algorithm == "bc":
        # the actor overwrites "action" in a copy; the target is read first
        return make_dt_loss(actor, action_pred="action")
    qvalue = _with_stats(make_qvalue(obs_dim, act_dim, spec.hidden), stats).to(device)
    kwargs = dict(loss_function="l2", **spec.loss_kwargs)
    if spec.algorithm == "td3bc":
        loss = TD3BCLoss(actor, qvalue, action_spec=action_spec(act_dim), **kwargs)
    elif spec.algorithm == "cql":
        loss = CQLLoss(actor, qvalue, action_spec=action_spec(act_dim), **kwargs)
    else:
        loss = IQLLoss(actor, qvalue, _with_stats(make_value(obs_dim, spec.hidden), stats).to(device), **kwargs)
    loss.make_value_estimator(gamma=spec.gamma)
    return loss


def _with_stats(module: nn.Module, stats: dict | None) -> nn.Module:
    if stats is not None:
        for m in module.modules():
            if isinstance(m, NormalizedMLP):
                m.set_stats(stats["obs_loc"], stats["obs_scale"])
    return module


class Agent:
    """The networks, loss, Adam optimiser and target updates of one baseline.

    Args:
        spec: the baseline's settings.
        obs_dim, act_dim: sizes.
        stats: the training tasks' observation statistics (``obs_loc``, ``obs_scale``, see
            :func:`~torchrl_hdt.data.dataset.compute_stats`); every network normalises with them.
        device: where the networks (and their target copies) live.

    Attributes:
        actor: the trained actor (``"observation" -> "action"``).
        loss: the TorchRL loss (holds every network and the target copies).
        policy: the greedy env policy (:class:`~torchrl_hdt.baselines.networks.GreedyPolicy`).
    """

    def __init__(self, spec: BaselineSpec, obs_dim: int, act_dim: int, stats: dict | None = None,
                 device: torch.device | str = "cpu"):
        self.spec, self.device = spec, torch.device(device)
        self.actor = _with_stats(make_actor(obs_dim, act_dim, spec.hidden, spec.actor),
                                 stats).to(self.device)
        self.loss = make_loss(spec, self.actor, obs_dim, act_dim, stats, self.device)
        actor_ids = {id(p) for p in self.actor.parameters()}
        rest = [p for p in self.loss.parameters() if id(p) not in actor_ids]
        groups = [{"params": list(self.actor.parameters()), "lr": spec.actor_lr}]
        if rest:
            groups.append({"params": rest, "lr": spec.critic_lr})
        self.optimizer = torch.optim.Adam(groups)
        self.target_updater = None if spec.algorithm == "bc" else SoftUpdate(self.loss, tau=spec.tau)
        self.policy = GreedyPolicy(self.actor)
        self.updates = 0  # gradient steps taken (CQL's warm-up ends after spec.bc_warmup)

    def parameters(self) -> list[nn.Parameter]:
        """Everything the optimiser trains."""
        return [p for group in self.optimizer.param_groups for p in group["params"]]

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step on ``batch`` (transitions, moved to the agent's device); returns
        ``"loss"`` and every ``loss_*`` term optimised."""
        out = self.loss(to_device(batch, self.device).clone(False))
        unused = None  # CQL trains its actor on one term: the BC one during the warm-up, through Q after
        if self.spec.algorithm == "cql":
            unused = "loss_actor" if self.updates < self.spec.bc_warmup else "loss_actor_bc"
        terms = {k: v for k, v in out.items() if k.startswith("loss") and k != unused}
        loss = sum(terms.values())
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite {self.spec.algorithm} loss {terms}: check the data and learning rates")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.target_updater is not None:
            self.target_updater.step()
        self.updates += 1
        return {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items() if k != "loss"}}

    @property
    def num_parameters(self) -> int:
        """Trained parameters (the actor, and the critics of the RL baselines)."""
        return sum(p.numel() for p in self.parameters())

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = state.get("updates", 0)  # a checkpoint from before the count had no warm-up
