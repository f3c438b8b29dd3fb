"""State normalisation carried by the models themselves.

The statistics come from the training tasks only (see :mod:`torchrl_hdt.data.dataset`); holding them
as buffers of the DT and of the hypernetwork means training batches and rollouts are normalised by
the very same numbers, and a checkpoint carries them.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["StateNormalizer"]


class StateNormalizer(nn.Module):
    """``(observation - obs_loc) / obs_scale`` and ``return_to_go / return_scale``.

    Examples:
        >>> import torch
        >>> norm = StateNormalizer(2)
        >>> norm.set(obs_loc=[1.0, 0.0], obs_scale=[2.0, 1.0], return_scale=10.0)
        >>> obs, rtg = norm(torch.tensor([[3.0, 1.0]]), torch.tensor([[5.0]]))
        >>> obs.tolist(), rtg.tolist()
        ([[1.0, 1.0]], [[0.5]])
    """

    def __init__(self, obs_dim: int):
        super().__init__()
        self.register_buffer("obs_loc", torch.zeros(obs_dim))
        self.register_buffer("obs_scale", torch.ones(obs_dim))
        self.register_buffer("return_scale", torch.ones(()))

    @torch.no_grad()
    def set(self, obs_loc, obs_scale, return_scale) -> None:
        """Copies statistics in (lists, arrays or tensors)."""
        obs_scale = torch.as_tensor(obs_scale, dtype=torch.float32)
        return_scale = torch.as_tensor(return_scale, dtype=torch.float32)
        if not (bool((obs_scale > 0).all()) and bool(return_scale > 0)):
            raise ValueError("normalisation scales must be positive")
        self.obs_loc.copy_(torch.as_tensor(obs_loc, dtype=torch.float32))
        self.obs_scale.copy_(obs_scale)
        self.return_scale.copy_(return_scale)

    def forward(self, observation: torch.Tensor, return_to_go: torch.Tensor):
        return (observation - self.obs_loc) / self.obs_scale, return_to_go / self.return_scale
