"""The HDT hypernetwork (paper eq. 3): a demonstration without actions in, adapter weights out.

For each layer id ``l`` of the backbone::

    e_s = L_s(s) + L_t(t) + L_l(l)          e_r = L_r(R̂) + L_t(t) + L_l(l)
    z   = Conv(concat(e_s, e_r))             (then masked mean over time)
    D_l, U_l, γ_l, β_l = L_D z, L_U z, L_γ z, L_β z

Choices where the paper is silent or ambiguous, fixed here:

* ``L_t`` and ``L_l`` are linear maps of the scalars ``t / max_timestep`` and ``l / n_layers``
  (the paper gives them shape ``1 × d``);
* ``concat`` is along channels: a ``[H, 2·embed_dim]`` sequence, one position per demo step;
* ``Conv`` is two ``Conv1d`` layers, kernel size 3 (``same`` padding), GELU between, channels
  ``2·embed_dim → z_dim → z_dim``; padded steps are zeroed before each convolution;
* pooling over time: mean over the valid steps, so ``z ∈ R^{z_dim}`` per (demo, layer) and
  ``L_D ∈ R^{d_x d_h × z_dim}`` as in the paper (``z_dim = 128`` reproduces its sizes);
* the heads ``L_D, L_U, L_γ, L_β`` are shared across layers (the layer id is an input); the FiLM
  heads start small so generated adapters start close to the identity of the block.

The same module generates IA3 scales (HDT-IA3, appendix A.3) with ``kind="ia3"``: heads
``l_k, l_v, l_ff``, each ``1 + L z``.

It reads a demonstration's ``observation``, ``return_to_go``, ``timestep`` and ``mask`` only: a
demonstration's actions are never an input.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from torchrl_hdt.modules.adapters import MODULATION, weight_shapes
from torchrl_hdt.modules.normalization import StateNormalizer

__all__ = ["HyperNetwork"]


class HyperNetwork(nn.Module):
    """Generates every layer's adapter (or IA3) weights from one action-free demonstration.

    Args:
        obs_dim: observation size of the demonstrations.
        hidden_dim: the backbone's ``d_x``.
        n_layers: the backbone's number of blocks.
        bottleneck: the adapter's ``d_h`` (unused for IA3).
        kind: ``"adapter"`` or ``"ia3"``.
        embed_dim: size of the demo token embeddings.
        z_dim: size of the task encoding ``z``.
        kernel_size: of both convolutions.
        max_timestep: timesteps are divided by it before ``L_t``.

    Forward args: ``observation [*B, H, obs_dim]``, ``return_to_go [*B, H, 1]``,
    ``timestep [*B, H]``, ``mask [*B, H]`` (optional). Raw (unnormalised) values: the statistics
    are in :attr:`normalizer`, as in the DT.

    Returns:
        a tuple of tensors ``[*B, n_layers, *shape]`` in the order of :attr:`out_names`
        (``down, up, gamma, beta`` or ``l_k, l_v, l_ff``).

    Examples:
        >>> import torch
        >>> hyper = HyperNetwork(obs_dim=39, hidden_dim=128, n_layers=3, bottleneck=16)
        >>> down, up, gamma, beta = hyper(torch.randn(5, 200, 39), torch.rand(5, 200, 1),
        ...                               torch.arange(200).expand(5, 200))
        >>> down.shape, gamma.shape
        (torch.Size([5, 3, 128, 16]), torch.Size([5, 3, 128]))
    """

    def __init__(self, obs_dim: int, hidden_dim: int, n_layers: int, bottleneck: int = 16,
                 kind: str = "adapter", embed_dim: int = 128, z_dim: int = 128,
                 kernel_size: int = 3, max_timestep: int = 1000):
        super().__init__()
        shapes = weight_shapes(kind, hidden_dim, bottleneck)  # checks the kind
        self._offset = 1.0 if kind == "ia3" else 0.0  # IA3 scales are generated around 1
        self.kind, self.obs_dim, self.n_layers, self.max_timestep = kind, obs_dim, n_layers, max_timestep
        self.shapes = shapes
        self.out_names = tuple(shapes)
        self.embed_state = nn.Linear(obs_dim, embed_dim)
        self.embed_return = nn.Linear(1, embed_dim)
        self.embed_timestep = nn.Linear(1, embed_dim)
        self.embed_layer = nn.Linear(1, embed_dim)
        pad = kernel_size // 2
        self.conv1 = nn.Conv1d(2 * embed_dim, z_dim, kernel_size, padding=pad)
        self.conv2 = nn.Conv1d(z_dim, z_dim, kernel_size, padding=pad)
        self.heads = nn.ModuleDict({name: nn.Linear(z_dim, _numel(s)) for name, s in shapes.items()})
        for name in MODULATION:
            if name in self.heads:  # generated FiLM / IA3 weights start near their identity
                self.heads[name].weight.data.mul_(0.1)
                self.heads[name].bias.data.zero_()
        self.normalizer = StateNormalizer(obs_dim)
        self.register_buffer("layer_ids", torch.arange(n_layers, dtype=torch.float32)[:, None] / n_layers)

    def encode(self, observation: torch.Tensor, return_to_go: torch.Tensor, timestep: torch.Tensor,
               mask: torch.Tensor | None = None) -> torch.Tensor:
        """The task encodings ``z [N, n_layers, z_dim]`` of ``N`` flattened demonstrations."""
        n, h = observation.shape[:2]
        obs, rtg = self.normalizer(observation, return_to_go)
        t = self.embed_timestep(timestep.reshape(n, h, 1).float() / self.max_timestep)
        e = torch.cat([self.embed_state(obs) + t, self.embed_return(rtg) + t], dim=-1)  # [N, H, 2e]
        valid = (torch.ones(n, 1, h, dtype=e.dtype, device=e.device) if mask is None
                 else mask.reshape(n, 1, h).to(e.dtype))
        # Conv(e + e_l) = Conv(e) + Conv_without_bias(e_l): the layer embedding is constant over
        # time, so its term is the convolution of the mask with one vector per kernel tap, and
        # the expensive convolution of the demo runs once instead of once per layer (exact)
        base = self.conv1(e.transpose(1, 2) * valid)  # [N, z, H]
        e_l = self.embed_layer(self.layer_ids).repeat(1, 2)  # [L, 2e]
        taps = torch.einsum("zck,lc->lzk", self.conv1.weight, e_l)  # [L, z, k]
        layer = F.conv1d(valid, taps.reshape(-1, 1, taps.shape[-1]), padding=self.conv1.padding)
        z = base[:, None] + layer.reshape(n, self.n_layers, -1, h)  # [N, L, z, H]
        z = F.gelu(z) * valid[:, None]
        z = self.conv2(z.reshape(n * self.n_layers, -1, h)).reshape(n, self.n_layers, -1, h)
        z = (z * valid[:, None]).sum(-1) / valid[:, None].sum(-1).clamp_min(1.0)
        return z.reshape(n, self.n_layers, -1)

    def forward(self, observation: torch.Tensor, return_to_go: torch.Tensor, timestep: torch.Tensor,
                mask: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        _check_demo(observation, return_to_go, timestep, mask, self.obs_dim)
        batch, h = observation.shape[:-2], observation.shape[-2]
        n = batch.numel()
        z = self.encode(observation.reshape(n, h, -1), return_to_go.reshape(n, h, 1),
                        timestep.reshape(n, h), None if mask is None else mask.reshape(n, h))
        return tuple(
            (self.heads[name](z).float() + self._offset).reshape(*batch, self.n_layers, *shape)
            for name, shape in self.shapes.items())


def _check_demo(observation, return_to_go, timestep, mask, obs_dim: int) -> None:
    """Clear errors for demonstrations that cannot be encoded."""
    if observation.dim() < 2 or observation.shape[-2] == 0:
        raise ValueError(f"empty demonstration: observation has shape {tuple(observation.shape)}, "
                         "expected [*batch, H, obs_dim] with H >= 1")
    if observation.shape[-1] != obs_dim:
        raise ValueError(f"demo observation has size {observation.shape[-1]}, expected {obs_dim}")
    if return_to_go.shape[:-1] != observation.shape[:-1] or timestep.shape != observation.shape[:-1]:
        raise ValueError("demo return_to_go must be [*batch, H, 1] and timestep [*batch, H], got "
                         f"{tuple(return_to_go.shape)} and {tuple(timestep.shape)} for observation "
                         f"{tuple(observation.shape)}")
    if mask is not None and not bool(mask.any(-1).all()):
        raise ValueError("a demonstration has no valid step (its mask is all False)")
    if not (bool(torch.isfinite(observation).all()) and bool(torch.isfinite(return_to_go).all())):
        raise ValueError("demonstration contains NaN or inf values")


def _numel(shape: tuple[int, ...]) -> int:
    out = 1
    for s in shape:
        out *= s
    return out
