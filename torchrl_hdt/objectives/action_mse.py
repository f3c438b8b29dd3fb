"""The action-MSE loss of every HDT stage, with the padding mask.

TorchRL's ``DTLoss`` computes the same squared error but over every position of the window,
left padding included, and swaps the actor's parameters for functional ones; HDT's stages need the
padded steps out of the mean and optimise different subsets of the actor's parameters (all of
the DT, the hypernetwork, only the adapters, only the prompt), chosen by the optimiser. So this is a
small ``LossModule`` that calls the actor as it is.
"""
from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

__all__ = ["ActionMSELoss"]


class ActionMSELoss(LossModule):
    """``mean over valid steps of ||a_pred - a||²`` (mean over action dims too).

    Args:
        actor: a window actor writing ``action_pred`` (see :mod:`torchrl_hdt.modules.actors`).

    Keys (``loss.set_keys(...)``): ``action_target`` (``"action"``), ``action_pred``
    (``"action_pred"``), ``mask`` (``"mask"``; absent means every step counts).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
        >>> loss_fn = ActionMSELoss(make_dt_actor(DecisionTransformer(6, 2, embed_dim=32)))
        >>> td = TensorDict(observation=torch.randn(4, 20, 6), action=torch.zeros(4, 20, 2),
        ...                 return_to_go=torch.ones(4, 20, 1), timestep=torch.arange(20).expand(4, 20),
        ...                 mask=torch.ones(4, 20, dtype=torch.bool), batch_size=[4])
        >>> loss_fn(td)["loss"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        action_target: NestedKey = "action"
        action_pred: NestedKey = "action_pred"
        mask: NestedKey = "mask"

    default_keys = _AcceptedKeys

    def __init__(self, actor: TensorDictModuleBase):
        super().__init__()
        self.actor = actor

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        target = tensordict.get(self.tensor_keys.action_target).detach()
        pred = self.actor(tensordict.copy()).get(self.tensor_keys.action_pred)
        err = (pred.float() - target.float()).pow(2).mean(-1)
        mask = tensordict.get(self.tensor_keys.mask, None)
        if mask is None:
            loss = err.mean()
        else:
            mask = mask.to(err.dtype)
            loss = (err * mask).sum() / mask.sum().clamp_min(1.0)
        return TensorDict(loss=loss)
