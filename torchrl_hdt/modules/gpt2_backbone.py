"""TorchRL's own GPT2-based ``DecisionTransformer`` as an HDT backbone: the worked backbone swap.

``torchrl.modules.DecisionTransformer`` (Hugging Face's GPT2 under TorchRL's token embeddings)
returns the hidden states of the state tokens. :class:`GPT2Backbone` wraps it with what the
pipeline needs of a backbone (see :mod:`torchrl_hdt.modules.specs`): a tanh action head, the
:class:`~torchrl_hdt.modules.StateNormalizer`, ``hidden_dim`` / ``n_layers`` / ``max_timestep``,
and ``blocks`` (GPT2's blocks) each with an ``adapter`` and an ``ia3`` slot, used where our
:class:`~torchrl_hdt.modules.DecisionTransformer` uses them, through forward hooks on GPT2's
modules (GPT2's code is not changed):

* ``adapter``: added to the MLP's output before the block's residual connection
  (``h + y + Adapter(y)``, paper eq. 2);
* ``ia3``: ``l_k`` and ``l_v`` rescale the attention's keys and values (the output of ``c_attn``),
  ``l_ff`` the MLP's output (of ``c_proj``).

Per-sample weights (the hypernetwork's) are passed to ``forward`` as for our DT. What TorchRL's DT
does not have, this backbone does not either: no timestep embedding (GPT2's position embeddings
order the tokens; ``timestep`` is not read), no padding mask (``mask`` is not read: left padding
is attended to, the same in training and in rollouts) and no prompt (PDT). Needs ``transformers``.

    python examples/meta_lfo.py model/backbone=torchrl_gpt2     # or BackboneSpec(name="torchrl_gpt2")

Examples:
    >>> import torch
    >>> gpt2 = GPT2Backbone(obs_dim=6, act_dim=2, embed_dim=32, n_layers=2, n_heads=2)
    >>> obs, act = torch.randn(4, 20, 6), torch.rand(4, 20, 2) * 2 - 1
    >>> rtg, t = torch.rand(4, 20, 1), torch.arange(20).expand(4, 20)
    >>> gpt2(obs, act, rtg, t).shape
    torch.Size([4, 20, 2])
"""
from __future__ import annotations

from functools import partial
from typing import Mapping

import torch
from torch import nn

from torchrl_hdt.modules.adapters import adapter_delta, ia3_scale
from torchrl_hdt.modules.decision_transformer import _layer
from torchrl_hdt.modules.normalization import StateNormalizer

__all__ = ["GPT2Backbone"]


class GPT2Backbone(nn.Module):
    """``torchrl.modules.DecisionTransformer`` with adapter slots (see the module docstring).

    Args: those of :class:`~torchrl_hdt.modules.DecisionTransformer` (``BackboneSpec``'s sizes):
    ``embed_dim`` is GPT2's ``n_embd``, ``n_layers`` its ``n_layer``, ``n_heads`` its ``n_head``
    (MLP width ``4 * embed_dim``, GELU), ``context`` sets ``n_positions = 3 * context``, ``dropout``
    the residual and attention dropout; ``prompt_length`` must be 0.
    """

    def __init__(self, obs_dim: int, act_dim: int, embed_dim: int = 128, n_layers: int = 3, n_heads: int = 1,
                 context: int = 20, max_timestep: int = 1000, dropout: float = 0.1, prompt_length: int = 0):
        super().__init__()
        if prompt_length:
            raise ValueError(f"the torchrl_gpt2 backbone takes no prompt (PDT): prompt_length must be 0, "
                             f"got {prompt_length}")
        from torchrl.modules import DecisionTransformer

        config = DecisionTransformer.DTConfig(n_embd=embed_dim, n_layer=n_layers, n_head=n_heads,
                                              n_inner=4 * embed_dim, activation="gelu", n_positions=3 * context,
                                              resid_pdrop=dropout, attn_pdrop=dropout)
        self.obs_dim, self.act_dim, self.hidden_dim = obs_dim, act_dim, embed_dim
        self.n_layers, self.context, self.max_timestep = n_layers, context, max_timestep
        self.dt = DecisionTransformer(obs_dim, act_dim, config)
        self.action_head = nn.Linear(embed_dim, act_dim)
        self.normalizer = StateNormalizer(obs_dim)
        self.blocks = self.dt.transformer.h
        for layer, block in enumerate(self.blocks):
            block.adapter, block.ia3 = None, None
            block.attn.c_attn.register_forward_hook(partial(self._keys_values, layer))
            block.mlp.c_proj.register_forward_hook(partial(self._feed_forward, layer))
            block.mlp.register_forward_hook(partial(self._adapter, layer))
        self._generated: tuple | None = None  # per-sample (adapter, ia3, batch) during a forward

    def forward(self, observation: torch.Tensor, action: torch.Tensor, return_to_go: torch.Tensor,
                timestep: torch.Tensor, mask: torch.Tensor | None = None,
                adapter: Mapping[str, torch.Tensor] | None = None, ia3: Mapping[str, torch.Tensor] | None = None,
                prompt: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        if prompt is not None:
            raise ValueError("the torchrl_gpt2 backbone takes no prompt (PDT)")
        if observation.dim() < 2 or observation.shape[-1] != self.obs_dim or action.shape[-1] != self.act_dim:
            raise ValueError(f"expected observation [*B, K, {self.obs_dim}] and action [*B, K, {self.act_dim}], "
                             f"got {list(observation.shape)} and {list(action.shape)}")
        batch, k = observation.shape[:-2], observation.shape[-2]
        if k > self.context:
            raise ValueError(f"window of {k} steps is longer than the context K={self.context}")
        n = batch.numel()
        obs, rtg = self.normalizer(observation.reshape(n, k, -1), return_to_go.reshape(n, k, 1))
        self._generated = (adapter, ia3, batch)
        try:
            states = self.dt(obs, action.reshape(n, k, -1).to(obs.dtype), rtg)
        finally:
            self._generated = None
        return torch.tanh(self.action_head(states)).float().reshape(*batch, k, self.act_dim)

    def _weights(self, kind: str, layer: int) -> Mapping[str, torch.Tensor] | None:
        """This layer's ``kind`` weights: generated per sample, else the block's injected module's."""
        generated = None if self._generated is None else self._generated[0 if kind == "adapter" else 1]
        if generated is not None:
            return _layer(generated, layer, self._generated[2])
        module = getattr(self.blocks[layer], kind)
        if module is None:
            return None
        return module.as_mapping() if kind == "ia3" else dict(down=module.down, up=module.up, gamma=module.gamma,
                                                                beta=module.beta)

    def _keys_values(self, layer: int, module, inputs, qkv: torch.Tensor) -> torch.Tensor | None:
        w = self._weights("ia3", layer)
        if w is None:
            return None
        q, k, v = qkv.split(self.hidden_dim, dim=-1)
        return torch.cat([q, ia3_scale(k, w["l_k"]), ia3_scale(v, w["l_v"])], -1)

    def _feed_forward(self, layer: int, module, inputs, y: torch.Tensor) -> torch.Tensor | None:
        w = self._weights("ia3", layer)
        return None if w is None else ia3_scale(y, w["l_ff"])

    def _adapter(self, layer: int, module, inputs, y: torch.Tensor) -> torch.Tensor | None:
        w = self._weights("adapter", layer)
        return None if w is None else y + adapter_delta(y, w["down"], w["up"], w["gamma"], w["beta"])
