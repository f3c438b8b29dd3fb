"""One gradient update of the action-MSE loss, shared by every stage.

Holds the optimiser (AdamW over exactly the parameters the stage trains: the whole DT, the
hypernetwork, the adapters ψ or the prompt), a linear warm-up, an optional cosine decay, gradient
clipping and optional bf16 autocast (``"auto"``: where bf16 is fast, see
:mod:`torchrl_hdt.precision`). Batches come from the
CPU and are moved to the parameters' device here (:func:`~torchrl_hdt.device.to_device`).
Parameters outside ``params`` get ``requires_grad=False`` from the caller, so no gradient is
computed for them.
"""
from __future__ import annotations

import math
from typing import Iterable

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

from torchrl_hdt.device import to_device
from torchrl_hdt.precision import resolve_autocast
from torchrl_hdt.train.distributed import all_reduce_gradients, world

__all__ = ["Learner", "lr_factor"]

#: where the cosine decay ends, as a fraction of the peak learning rate
FINAL_LR_FRACTION = 0.1


def lr_factor(step: int, warmup_steps: int = 0, cosine_steps: int = 0) -> float:
    """The learning rate of update ``step`` (from 0) as a fraction of the peak: a linear warm-up
    over ``warmup_steps`` updates, then constant (``cosine_steps=0``, the paper's) or a cosine
    from 1 down to ``FINAL_LR_FRACTION`` at update ``cosine_steps`` (the stage's last), flat after.

    Examples:
        >>> [round(lr_factor(s, warmup_steps=2, cosine_steps=6), 3) for s in range(8)]
        [0.5, 1.0, 0.868, 0.55, 0.232, 0.1, 0.1, 0.1]
        >>> lr_factor(10**6, warmup_steps=2)
        1.0
    """
    warmup = max(1, warmup_steps)
    if step < warmup:
        return (step + 1) / warmup
    if cosine_steps <= warmup:
        return 1.0
    progress = min(1.0, (step + 1 - warmup) / (cosine_steps - warmup))
    return FINAL_LR_FRACTION + (1 - FINAL_LR_FRACTION) * 0.5 * (1 + math.cos(math.pi * progress))


class Learner:
    """AdamW + warm-up (+ cosine decay) + clipping around the stages' loss
    (:func:`~torchrl_hdt.objectives.make_dt_loss`).

    Args:
        loss: the loss module (its actor is run on every batch).
        params: the trained parameters.
        lr, weight_decay, warmup_steps, grad_clip: optimisation settings.
        cosine_steps: 0 keeps ``lr`` after the warm-up; else a cosine decay to a tenth of it by
            that update (:func:`lr_factor`).
        data_parallel: under ``torchrun``, all-reduce every update's gradients across the ranks
            (the offline stages, whose ranks share each batch); ``False`` keeps the updates local
            (an adaptation: each rank adapts its own (task, seed)).
        autocast: run forward and backward under ``torch.autocast(device, torch.bfloat16)``:
            ``True``, ``False`` or ``"auto"`` (where bf16 is fast on the parameters' device).

    Examples:
        >>> import torch
        >>> from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
        >>> from torchrl_hdt.objectives import make_dt_loss
        >>> dt = DecisionTransformer(6, 2, embed_dim=32)
        >>> learner = Learner(make_dt_loss(make_dt_actor(dt)), dt.parameters(), lr=1e-3)
        >>> learner.state_dict().keys()
        dict_keys(['optimizer', 'scheduler'])
    """

    def __init__(self, loss: LossModule, params: Iterable[torch.nn.Parameter], lr: float = 1e-4,
                 weight_decay: float = 1e-4, warmup_steps: int = 0, grad_clip: float | None = 0.25,
                 autocast: bool | str = False, cosine_steps: int = 0, data_parallel: bool = False):
        self.loss = loss
        self.data_parallel = data_parallel
        self.params = [p for p in params]
        if not self.params:
            raise ValueError("no parameters to train")
        self.optimizer = torch.optim.AdamW(self.params, lr=lr, weight_decay=weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: lr_factor(step, warmup_steps, cosine_steps))
        self.grad_clip = grad_clip
        self.last_lr: float | None = None  #: the learning rate the last update used
        self.autocast = resolve_autocast(autocast, self.params[0].device)

    def update(self, batch: TensorDictBase) -> float:
        """One step on ``batch``; returns the loss."""
        device = self.params[0].device
        batch = to_device(batch, device)
        with torch.autocast(device.type, torch.bfloat16, enabled=self.autocast):
            loss = self.loss(batch)["loss"]
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss {loss.item()}: check the data and the learning rate")
        self.optimizer.zero_grad(set_to_none=True)
        if self.data_parallel and world()[1] > 1:  # the mean over every rank's valid steps (distributed.py)
            count = self._count(batch)
            (loss * count).backward()
            loss = torch.tensor(all_reduce_gradients(self.params, loss.detach() * count, count))
        else:
            loss.backward()
        if self.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip)
        self.last_lr = self.optimizer.param_groups[0]["lr"]  # what this update used (logged)
        self.optimizer.step()
        self.scheduler.step()
        return float(loss.detach())

    def _count(self, batch: TensorDictBase) -> torch.Tensor:
        """The number of steps the loss averages over (its ``loss_mask_key``'s, else every step)."""
        key = self.loss.loss_mask_key
        mask = None if key is None else batch.get(key, None)
        if mask is None:
            return torch.tensor(float(batch.get(self.loss.tensor_keys.action_target).shape[:-1].numel()))
        return mask.sum().float().clamp_min(1.0)

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
