"""Our Decision Transformer backbone (Chen et al., 2021), written for adapters and hypernetworks.

TorchRL's ``DecisionTransformer`` wraps Hugging Face's GPT2: it has no timestep embedding, no padding
mask and no hook inside the blocks, all three of which HDT needs. This one is a plain ``nn.Module``
with tensors in and out:

* tokens ``(R̂_t, s_t, a_t)`` per step, each a linear embedding plus a learned timestep embedding;
* causal pre-LN blocks: ``scaled_dot_product_attention`` and a GELU MLP, with an ``adapter`` and an
  ``ia3`` slot each (see :mod:`torchrl_hdt.modules.adapters` for where the adapter sits);
* a padding mask for left-padded windows (``mask`` False on padding);
* a tanh action head predicting ``a_t`` from the state token ``s_t``;
* optional prompt tokens (Prompt-DT) prepended to the context;
* a :class:`~torchrl_hdt.modules.StateNormalizer` applied inside forward, so training and rollouts
  normalise identically and a checkpoint carries its statistics.

There is no Python-level per-token work: the whole window goes through each block as one batched
tensor, so ``torch.autocast("cpu", torch.bfloat16)`` runs every matmul on bf16 kernels.
"""
from __future__ import annotations

from typing import Mapping

import torch
from torch import nn
from torch.nn import functional as F

from torchrl_hdt.modules.adapters import adapter_delta, ia3_scale
from torchrl_hdt.modules.normalization import StateNormalizer

__all__ = ["DecisionTransformer", "DecisionTransformerBlock"]


class DecisionTransformerBlock(nn.Module):
    """One causal pre-LN block with an adapter slot and an IA3 slot.

    ``forward(x, attn_mask, adapter=None, ia3=None)``: ``adapter`` / ``ia3`` are optional mappings of
    per-sample weights for this layer (``down [N', d, h]``, ... / ``l_k [N', d]``, ...); when absent,
    the block's own injected :class:`~torchrl_hdt.modules.Adapter` / ``IA3`` is used, if any.
    """

    def __init__(self, hidden_dim: int, n_heads: int, dropout: float = 0.1, mlp_ratio: int = 4):
        super().__init__()
        if hidden_dim % n_heads:
            raise ValueError(f"embed_dim {hidden_dim} is not divisible by n_heads {n_heads}")
        self.hidden_dim, self.n_heads, self.dropout = hidden_dim, n_heads, dropout
        self.ln1 = nn.LayerNorm(hidden_dim)
        self.qkv = nn.Linear(hidden_dim, 3 * hidden_dim)
        self.proj = nn.Linear(hidden_dim, hidden_dim)
        self.ln2 = nn.LayerNorm(hidden_dim)
        self.fc = nn.Linear(hidden_dim, mlp_ratio * hidden_dim)
        self.fc_out = nn.Linear(mlp_ratio * hidden_dim, hidden_dim)
        self.drop = nn.Dropout(dropout)
        self.adapter: nn.Module | None = None
        self.ia3: nn.Module | None = None

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None,
                adapter: Mapping[str, torch.Tensor] | None = None,
                ia3: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        n, t, d = x.shape
        if ia3 is None and self.ia3 is not None:
            ia3 = self.ia3.as_mapping()
        q, k, v = self.qkv(self.ln1(x)).split(d, dim=-1)
        if ia3 is not None:
            k, v = ia3_scale(k, ia3["l_k"]), ia3_scale(v, ia3["l_v"])
        q, k, v = (z.view(n, t, self.n_heads, d // self.n_heads).transpose(1, 2) for z in (q, k, v))
        a = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, is_causal=attn_mask is None,
            dropout_p=self.dropout if self.training else 0.0)
        x = x + self.drop(self.proj(a.transpose(1, 2).reshape(n, t, d)))
        y = self.fc_out(F.gelu(self.fc(self.ln2(x))))
        if ia3 is not None:
            y = ia3_scale(y, ia3["l_ff"])
        y = self.drop(y)
        if adapter is not None:
            y = y + adapter_delta(y, adapter["down"], adapter["up"], adapter["gamma"], adapter["beta"])
        elif self.adapter is not None:
            y = y + self.adapter(y)
        return x + y


class DecisionTransformer(nn.Module):
    """The base DT policy: windows of ``K`` steps in, one action per step out.

    Args:
        obs_dim: observation size.
        act_dim: action size (actions in ``[-1, 1]``).
        embed_dim: token size ``d_x``.
        n_layers: number of blocks.
        n_heads: attention heads.
        context: the context length ``K`` (longest window accepted).
        max_timestep: size of the timestep embedding table (timesteps are clamped into it).
        dropout: dropout rate in the blocks and on the embeddings.
        prompt_length: if > 0, Prompt-DT: a demonstration without actions, subsampled to
            ``prompt_length`` steps, is embedded as 2 tokens per step and prepended to the context.

    Forward args (leading batch dims ``*B`` are arbitrary, none included):
        observation: ``[*B, K, obs_dim]`` raw (unnormalised) observations.
        action: ``[*B, K, act_dim]``; the action at step t is never seen by the prediction of step t.
        return_to_go: ``[*B, K, 1]`` raw returns-to-go.
        timestep: ``[*B, K]`` int.
        mask: ``[*B, K]`` bool, False on left padding (optional: all valid).
        adapter: optional per-sample adapter weights ``{down: [*B', L, d, h], up, gamma, beta}``
            where ``*B'`` equals ``*B`` or a prefix of it (weights shared by trailing batch dims).
        ia3: optional per-sample IA3 scales ``{l_k: [*B', L, d], l_v, l_ff}``.
        prompt: optional ``{observation: [*B, P, obs], return_to_go, timestep, mask}`` (Prompt-DT).

    Returns:
        ``[*B, K, act_dim]`` predicted actions.

    Examples:
        >>> import torch
        >>> dt = DecisionTransformer(obs_dim=39, act_dim=4, embed_dim=128, n_layers=3, n_heads=1)
        >>> obs, act = torch.randn(8, 20, 39), torch.rand(8, 20, 4) * 2 - 1
        >>> rtg, t = torch.rand(8, 20, 1) * 100, torch.arange(20).expand(8, 20)
        >>> dt(obs, act, rtg, t).shape
        torch.Size([8, 20, 4])
    """

    def __init__(self, obs_dim: int, act_dim: int, embed_dim: int = 128, n_layers: int = 3,
                 n_heads: int = 1, context: int = 20, max_timestep: int = 1000,
                 dropout: float = 0.1, prompt_length: int = 0):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden_dim = obs_dim, act_dim, embed_dim
        self.n_layers, self.context, self.max_timestep = n_layers, context, max_timestep
        self.embed_state = nn.Linear(obs_dim, embed_dim)
        self.embed_action = nn.Linear(act_dim, embed_dim)
        self.embed_return = nn.Linear(1, embed_dim)
        self.embed_timestep = nn.Embedding(max_timestep, embed_dim)
        self.embed_ln = nn.LayerNorm(embed_dim)
        self.embed_drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(
            DecisionTransformerBlock(embed_dim, n_heads, dropout) for _ in range(n_layers))
        self.ln_f = nn.LayerNorm(embed_dim)
        self.action_head = nn.Linear(embed_dim, act_dim)
        self.prompt_embed = None
        if prompt_length > 0:
            from torchrl_hdt.modules.prompt import PromptEmbedding

            self.prompt_embed = PromptEmbedding(obs_dim, embed_dim, prompt_length)
        self.normalizer = StateNormalizer(obs_dim)
        self.apply(_init_weights)

    # -- forward -------------------------------------------------------------------------------
    def forward(self, observation: torch.Tensor, action: torch.Tensor, return_to_go: torch.Tensor,
                timestep: torch.Tensor, mask: torch.Tensor | None = None,
                adapter: Mapping[str, torch.Tensor] | None = None,
                ia3: Mapping[str, torch.Tensor] | None = None,
                prompt: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has size {observation.shape[-1]} in its last dim, "
                             f"this DT was built for obs_dim={self.obs_dim}")
        if action.shape[-1] != self.act_dim:
            raise ValueError(f"action has size {action.shape[-1]}, expected act_dim={self.act_dim}")
        if observation.dim() < 2:
            raise ValueError("observation must be [*batch, K, obs_dim]")
        batch, k = observation.shape[:-2], observation.shape[-2]
        if k > self.context:
            raise ValueError(f"window of {k} steps is longer than the context K={self.context}")
        n = batch.numel()
        obs, rtg = self.normalizer(observation.reshape(n, k, -1), return_to_go.reshape(n, k, 1))
        te = self.embed_timestep(timestep.reshape(n, k).long().clamp(0, self.max_timestep - 1))
        tokens = torch.stack([self.embed_return(rtg) + te, self.embed_state(obs) + te,
                              self.embed_action(action.reshape(n, k, -1)) + te], dim=2)
        tokens = tokens.reshape(n, 3 * k, self.hidden_dim)
        token_mask = None if mask is None else mask.reshape(n, k).repeat_interleave(3, dim=1)
        n_prompt = 0
        if prompt is not None:
            if self.prompt_embed is None:
                raise ValueError("this DT was built with prompt_length=0 and takes no prompt")
            p_obs, p_rtg = self.normalizer(prompt["observation"], prompt["return_to_go"])
            p_tokens, p_mask = self.prompt_embed(
                p_obs.reshape(n, -1, self.obs_dim), p_rtg.reshape(n, -1, 1),
                prompt["timestep"].reshape(n, -1), self.embed_timestep,
                None if prompt.get("mask") is None else prompt["mask"].reshape(n, -1))
            n_prompt = p_tokens.shape[1]
            tokens = torch.cat([p_tokens, tokens], dim=1)
            if token_mask is None:
                token_mask = torch.ones(n, 3 * k, dtype=torch.bool, device=tokens.device)
            token_mask = torch.cat([p_mask, token_mask], dim=1)
        x = self.embed_drop(self.embed_ln(tokens))
        attn_mask = self._attention_mask(token_mask, x.shape[1])
        for layer, block in enumerate(self.blocks):
            x = block(x, attn_mask, _layer(adapter, layer, batch), _layer(ia3, layer, batch))
        state_tokens = self.ln_f(x[:, n_prompt + 1::3])
        return torch.tanh(self.action_head(state_tokens)).float().reshape(*batch, k, self.act_dim)

    @staticmethod
    def _attention_mask(token_mask: torch.Tensor | None, t: int) -> torch.Tensor | None:
        """Causal mask with padded keys removed; ``None`` (SDPA's fused causal path) when no key
        is padded. Every token keeps itself, so padded queries stay finite (and unused)."""
        if token_mask is None or bool(token_mask.all()):
            return None
        causal = torch.ones(t, t, dtype=torch.bool, device=token_mask.device).tril_()
        eye = torch.eye(t, dtype=torch.bool, device=token_mask.device)
        return ((causal & token_mask[:, None, :]) | eye).unsqueeze(1)


def _layer(weights: Mapping[str, torch.Tensor] | None, layer: int,
           batch: torch.Size) -> dict[str, torch.Tensor] | None:
    """Layer ``layer`` of per-sample weights ``[*B', L, ...]``, flattened to ``[N', ...]``."""
    if weights is None:
        return None
    out = {}
    for name, w in weights.items():
        n_batch = w.dim() - _WEIGHT_DIMS[name] - 1
        if tuple(w.shape[:n_batch]) != tuple(batch[:n_batch]):
            raise ValueError(f"generated weight {name!r} has batch {tuple(w.shape[:n_batch])}, "
                             f"which is not a prefix of the input batch {tuple(batch)}")
        out[name] = w.select(n_batch, layer).reshape(-1, *w.shape[n_batch + 1:]) if n_batch \
            else w[layer]
    return out


_WEIGHT_DIMS = {"down": 2, "up": 2, "gamma": 1, "beta": 1, "l_k": 1, "l_v": 1, "l_ff": 1}


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, (nn.Linear, nn.Embedding)):
        nn.init.normal_(module.weight, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)
