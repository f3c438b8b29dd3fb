"""The action-MSE loss of every HDT stage: TorchRL's ``DTLoss`` with the padding mask.

``DTLoss`` computes ``||a_pred - a||²`` per action dimension and reduces it with
:meth:`~torchrl.objectives.LossModule._reduce_loss`; with ``loss_mask_key`` set to the windows'
``"mask"`` the padded steps are out of the mean, which is then ``mean over valid steps of the mean
over action dims``, exactly the loss the stages have always used (tested against that formula in
``tests/test_dt_loss.py``). Nothing needs subclassing: the reduction is the default ``"mean"``.

``DTLoss`` runs the actor with the parameters it captured at construction (``convert_to_functional``
keeps the same ``nn.Parameter`` objects, so the optimiser's parameters get the gradients and a
frozen parameter stays frozen). Build the loss **after** the actor is complete: adapters injected,
prompt attached. Which parameters a stage trains (all of the DT, the hypernetwork, only the
adapters, only the prompt) is chosen by the optimiser and ``requires_grad``, as before.
"""
from __future__ import annotations

from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import DTLoss

__all__ = ["make_dt_loss"]


def make_dt_loss(actor: TensorDictModuleBase, action_pred: NestedKey = "action_pred",
                 mask: NestedKey | None = "mask", action_target: NestedKey = "action") -> DTLoss:
    """TorchRL's ``DTLoss`` on ``actor``'s ``action_pred``, averaged over the steps where ``mask``
    is true (``mask=None``: over every step).

    Args:
        actor: a window actor writing ``action_pred`` (see :mod:`torchrl_hdt.modules.actors`).
        action_pred: where the actor writes its actions.
        mask: the validity mask of the windows (``bool [*B, K]``), the loss's ``loss_mask_key``;
            a batch without it averages over every step.
        action_target: the executed (expert) actions.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
        >>> loss_fn = make_dt_loss(make_dt_actor(DecisionTransformer(6, 2, embed_dim=32)))
        >>> td = TensorDict(observation=torch.randn(4, 20, 6), action=torch.zeros(4, 20, 2),
        ...                 return_to_go=torch.ones(4, 20, 1), timestep=torch.arange(20).expand(4, 20),
        ...                 mask=torch.ones(4, 20, dtype=torch.bool), batch_size=[4])
        >>> loss_fn(td)["loss"].shape, loss_fn.loss_mask_key
        (torch.Size([]), 'mask')
    """
    loss = DTLoss(actor, loss_function="l2")
    loss.set_keys(action_pred=action_pred, action_target=action_target)
    loss.loss_mask_key = mask
    return loss
