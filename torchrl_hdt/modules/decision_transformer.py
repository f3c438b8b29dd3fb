"""Our Decision Transformer backbone (Chen et al., 2021), written for adapters and hypernetworks.

TorchRL's ``DecisionTransformer`` wraps Hugging Face's GPT2: it has no timestep embedding, no padding
mask and no hook inside the blocks, all three of which HDT needs. This one is a plain ``nn.Module``
with tensors in and out:

* tokens ``(R̂_t, s_t, a_t)`` per step, each a linear embedding plus a learned timestep embedding;
* causal pre-LN blocks: multi-head attention and a GELU MLP, with an ``adapter`` and an ``ia3``
  slot each (see :mod:`torchrl_hdt.modules.adapters` for where the adapter sits);
* a padding mask for left-padded windows (``mask`` False on padding);
* a tanh action head predicting ``a_t`` from the state token ``s_t``;
* optional prompt tokens (Prompt-DT) prepended to the context;
* a :class:`~torchrl_hdt.modules.StateNormalizer` applied inside forward, so training and rollouts
  normalise identically and a checkpoint carries its statistics.

There is no Python-level per-token work: the whole window goes through each block as one batched
tensor, so ``torch.autocast("cpu", torch.bfloat16)`` runs every matmul on bf16 kernels (AMX).

Speed choices, each measured on a 2-core CPU (``hdt_benchmarks/``, ``BENCHMARKS.md``); none changes
the function computed, only float rounding and which (equally distributed) dropout masks are drawn:

* the last block computes queries, projections and MLP for the state tokens only (the only
  outputs read): ~13-18% fewer matmul FLOPs; in rollouts (:func:`predict_last_step`), for the
  last state token only, and the last action token (seen by no prediction) is dropped;
* the attention bias (causal + padding) is built once per forward, not per block;
* training attention is ``baddbmm`` -> fp32 softmax -> dropout -> ``bmm`` on heads split in one
  copy (SDPA has no CPU kernel with dropout, and its flash backward was several times slower);
  inference attention is SDPA;
* dropout masks come from 16-bit uniform integers (:func:`dropout`), ~8x cheaper than
  ``bernoulli_``;
* under autocast, LayerNorm runs on the bf16-cast input and writes bf16;
* under ``torch.compile``: linear biases are added outside the matmul (fused by inductor) and GELU
  stays ATen's kernel (inductor's was ~2x slower).
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Mapping

import torch
from torch import nn
from torch.nn import functional as F

from torchrl_hdt.modules.adapters import WEIGHT_DIMS, apply_adapter, apply_ia3_ff, apply_ia3_kv
from torchrl_hdt.modules.normalization import StateNormalizer

__all__ = ["DecisionTransformer", "DecisionTransformerBlock", "dropout",
           "predict_last_step"]


class DecisionTransformerBlock(nn.Module):
    """One causal pre-LN block with an adapter slot and an IA3 slot.

    ``forward(x, attn_mask, adapter=None, ia3=None, queries=None)``:

    * ``attn_mask``: ``None`` (causal), a boolean mask ``[N, 1, T, T]`` (True: attend) or an
      additive float bias ``[N * n_heads | 1, T, T]`` (what :class:`DecisionTransformer` passes:
      built once per forward, shared by all blocks);
    * ``adapter`` / ``ia3``: optional mappings of per-sample weights for this layer
      (``down [N', d, h]``, ... / ``l_k [N', d]``, ...); when absent, the block's own injected
      :class:`~torchrl_hdt.modules.Adapter` / ``IA3`` is used, if any;
    * ``queries``: optional slice of the positions whose outputs are wanted (all positions are
      still attended to); the block then returns ``[N, len(queries), d]`` and spends no work on the
      other positions' queries, projections and MLP (the DT's last block only needs its state
      tokens).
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
        self.drop = nn.Dropout(dropout)  # kept for its ``p``; see :func:`dropout` for the kernel
        self.adapter: nn.Module | None = None
        self.ia3: nn.Module | None = None

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None,
                adapter: Mapping[str, torch.Tensor] | None = None,
                ia3: Mapping[str, torch.Tensor] | None = None,
                queries: slice | None = None) -> torch.Tensor:
        n, t, d = x.shape
        if ia3 is None and self.ia3 is not None:
            ia3 = self.ia3.as_mapping()
        h = _layer_norm(self.ln1, x)
        w, b = self.qkv.weight, self.qkv.bias
        if queries is None:
            qkv = _linear(h, w, b)
        else:  # the key/value rows of every position, the query rows of the wanted ones only
            q, qkv = _linear(h[:, queries], w[:d], b[:d]), _linear(h, w[d:], b[d:])
            x = x[:, queries]
        if ia3 is not None:
            first = 0 if queries is not None else d
            k, v = qkv[..., first:first + d], qkv[..., first + d:]
            qkv = torch.cat([qkv[..., :first], *apply_ia3_kv(k, v, ia3)], -1)
        if queries is None:
            q3, k3, v3 = _split_heads(qkv, 3, self.n_heads)
        else:
            (q3,), (k3, v3) = _split_heads(q, 1, self.n_heads), _split_heads(qkv, 2, self.n_heads)
        p = self.drop.p if self.training else 0.0
        a = _merge_heads(_attend(q3, k3, v3, _query_rows(attn_mask, queries, t, q3), p), n)
        x = x + dropout(_linear(a, self.proj.weight, self.proj.bias), p)
        y = _linear(_gelu(_linear(_layer_norm(self.ln2, x), self.fc.weight, self.fc.bias)),
                    self.fc_out.weight, self.fc_out.bias)
        if ia3 is not None:
            y = apply_ia3_ff(y, ia3)
        y = dropout(y, p)
        if adapter is not None:
            y = apply_adapter(y, adapter)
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
        ``[*B, K, act_dim]`` predicted actions (``[*B, 1, act_dim]``, the last step's only, inside
        :func:`predict_last_step`).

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
        self.last_step_only = False  #: set by :func:`predict_last_step`
        self.apply(_init_weights)

    # -- forward -------------------------------------------------------------------------------
    def forward(self, observation: torch.Tensor, action: torch.Tensor, return_to_go: torch.Tensor,
                timestep: torch.Tensor, mask: torch.Tensor | None = None,
                adapter: Mapping[str, torch.Tensor] | None = None,
                ia3: Mapping[str, torch.Tensor] | None = None,
                prompt: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        _check_window(observation, action, return_to_go, timestep, mask)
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
        last = self.last_step_only
        if last:  # no prediction attends to the last action token (causal)
            tokens = tokens[:, :-1]
            token_mask = None if token_mask is None else token_mask[:, :-1]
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
        x = dropout(self.embed_ln(tokens), self.embed_drop.p if self.training else 0.0)
        attn_mask = self._attention_bias(token_mask, x, self.blocks[0].n_heads) \
            if len(self.blocks) else None
        # the state tokens: the only outputs read (in rollouts, the last one)
        states = slice(x.shape[1] - 1, None) if last else slice(n_prompt + 1, None, 3)
        for layer, block in enumerate(self.blocks):
            x = block(x, attn_mask, _layer(adapter, layer, batch), _layer(ia3, layer, batch),
                      queries=states if layer == len(self.blocks) - 1 else None)
        state_tokens = self.ln_f(x if len(self.blocks) else x[:, states])
        return torch.tanh(self.action_head(state_tokens)).float().reshape(*batch, -1, self.act_dim)

    @staticmethod
    def _attention_bias(token_mask: torch.Tensor | None, x: torch.Tensor,
                        n_heads: int) -> torch.Tensor:
        """The additive attention bias shared by every block, ``[N * n_heads | 1, T, T]`` in the
        dtype the attention scores will have (bf16 under CPU autocast): 0 where a query attends,
        ``-inf`` on future and padded keys. Every token keeps itself, so padded queries stay
        finite (and unused). Built once per forward instead of once per block."""
        n, t = x.shape[:2]
        dtype = torch.get_autocast_dtype(x.device.type) \
            if torch.is_autocast_enabled(x.device.type) else x.dtype
        allowed = torch.ones(t, t, dtype=torch.bool, device=x.device).tril_()
        if token_mask is not None:
            eye = torch.eye(t, dtype=torch.bool, device=x.device)
            allowed = (allowed & token_mask[:, None, :]) | eye  # [N, T, T]
            if n_heads > 1:
                allowed = allowed.repeat_interleave(n_heads, dim=0)
        else:
            allowed = allowed[None]
        zero = torch.zeros((), dtype=dtype, device=x.device)
        return torch.where(allowed, zero, torch.tensor(float("-inf"), dtype=dtype, device=x.device))


@contextmanager
def predict_last_step(module: nn.Module) -> Iterator[None]:
    """Within it, every :class:`DecisionTransformer` in ``module`` predicts the action of the
    window's last step only (``[*B, 1, act_dim]``), with the same value it has in the full output,
    spending no work on the other steps' queries, projections and MLP in the last block (what a
    rollout needs: :class:`~torchrl_hdt.modules.RolloutContext` uses it).

    Examples:
        >>> import torch
        >>> dt = DecisionTransformer(obs_dim=6, act_dim=2, embed_dim=32).eval()
        >>> obs, act = torch.randn(4, 20, 6), torch.zeros(4, 20, 2)
        >>> rtg, t = torch.ones(4, 20, 1), torch.arange(20).expand(4, 20)
        >>> with predict_last_step(dt):
        ...     last = dt(obs, act, rtg, t)
        >>> last.shape, torch.allclose(last[:, 0], dt(obs, act, rtg, t)[:, -1], atol=1e-6)
        (torch.Size([4, 1, 2]), True)
    """
    dts = [m for m in module.modules() if isinstance(m, DecisionTransformer)]
    before = [dt.last_step_only for dt in dts]
    for dt in dts:
        dt.last_step_only = True
    try:
        yield
    finally:
        for dt, flag in zip(dts, before):
            dt.last_step_only = flag


def _layer_norm(ln: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """``ln(x)``; under autocast, on ``x`` cast to the autocast dtype first (statistics are still
    accumulated in fp32), so the normalised activations are written once, in bf16, instead of
    in fp32 and then cast again for the next matmul."""
    if torch.is_autocast_enabled(x.device.type):
        x = x.to(torch.get_autocast_dtype(x.device.type))
    return F.layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.linear``; under ``torch.compile`` the bias is added outside the matmul, so inductor fuses
    it into the next pointwise kernel instead of running ``addmm`` (which first broadcasts the
    bias into the whole output on CPU)."""
    if bias is None or not torch.compiler.is_compiling():
        return F.linear(x, weight, bias)
    out = F.linear(x, weight)
    return out + bias.to(out.dtype)


def _split_heads(z: torch.Tensor, parts: int, n_heads: int) -> tuple[torch.Tensor, ...]:
    """``z [N, T, parts * d]`` (e.g. the fused qkv) -> ``parts`` contiguous ``[N * n_heads, T, d_h]``
    tensors, in one copy (strided slices would be copied again by every ``bmm`` using them)."""
    n, t, pd = z.shape
    hd = pd // parts // n_heads
    return z.view(n, t, parts, n_heads, hd).permute(2, 0, 3, 1, 4).contiguous().view(
        parts, n * n_heads, t, hd).unbind(0)


def _merge_heads(a: torch.Tensor, n: int) -> torch.Tensor:
    """``[N * n_heads, T, d_h]`` -> ``[N, T, n_heads * d_h]``."""
    nh, t, hd = a.shape
    h = nh // n
    return a if h == 1 else a.view(n, h, t, hd).transpose(1, 2).reshape(n, t, h * hd)


def _causal_bias(t: int, like: torch.Tensor) -> torch.Tensor:
    allowed = torch.ones(t, t, dtype=torch.bool, device=like.device).tril_()
    return torch.zeros(1, t, t, dtype=like.dtype, device=like.device).masked_fill_(
        ~allowed, float("-inf"))


def _query_rows(attn_mask: torch.Tensor | None, queries: slice | None, t: int,
                q3: torch.Tensor) -> torch.Tensor | None:
    """The additive bias ``[N * n_heads | 1, Tq, T]`` of the queried rows (``None``: causal)."""
    if attn_mask is not None and attn_mask.dtype == torch.bool:  # [N, 1, T, T] -> bias
        n = attn_mask.shape[0]
        attn_mask = torch.zeros(attn_mask.shape, dtype=q3.dtype, device=q3.device).masked_fill_(
            ~attn_mask, float("-inf")).expand(n, q3.shape[0] // n, t, t).reshape(-1, t, t)
    if queries is None:
        return attn_mask
    return (_causal_bias(t, q3) if attn_mask is None else attn_mask)[:, queries]


def _attend(q3: torch.Tensor, k3: torch.Tensor, v3: torch.Tensor, bias: torch.Tensor | None,
            dropout_p: float) -> torch.Tensor:
    """Attention of head-split ``q3 [B, Tq, d_h]`` over ``k3, v3 [B, T, d_h]`` with an additive
    ``bias`` (``None``: causal).

    With gradients (training), the attention is written out, ``softmax(q kᵀ / √d_h + bias)`` as
    one ``baddbmm``, then :func:`dropout` and a ``bmm``: on CPU, SDPA has no fused kernel with
    dropout and its fused (flash) backward was measured several times slower than these batched
    matmuls at DT sizes (60 tokens). Without gradients it is SDPA (the flash kernel).
    """
    if torch.is_grad_enabled() or dropout_p > 0:
        if bias is None:
            bias = _causal_bias(k3.shape[1], q3)
        scores = torch.baddbmm(bias, q3, k3.transpose(1, 2), alpha=q3.shape[-1] ** -0.5)
        # softmax accumulated and written in fp32 (CPU's bf16 softmax is ~3x slower on rows of 60)
        weights = torch.softmax(scores, dim=-1, dtype=torch.float32).to(v3.dtype)
        return torch.bmm(dropout(weights, dropout_p), v3)
    mask = None if bias is None else bias.expand(q3.shape[0], *bias.shape[1:])
    return F.scaled_dot_product_attention(q3, k3, v3, attn_mask=mask, is_causal=bias is None)


@torch.library.custom_op("torchrl_hdt::gelu", mutates_args=())
def _gelu_op(x: torch.Tensor) -> torch.Tensor:
    """ATen's exact GELU as an opaque op: under ``torch.compile`` on CPU, inductor's own erf-based
    GELU kernels were measured ~2x slower than ATen's (forward and backward)."""
    return F.gelu(x)


@_gelu_op.register_fake
def _(x):
    return torch.empty_like(x)


@torch.library.custom_op("torchrl_hdt::gelu_backward", mutates_args=())
def _gelu_backward_op(grad: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.gelu_backward(grad, x)


@_gelu_backward_op.register_fake
def _(grad, x):
    return torch.empty_like(x)


def _gelu_backward(ctx, grad):
    return _gelu_backward_op(grad, ctx.saved_tensors[0])


_gelu_op.register_autograd(_gelu_backward,
                           setup_context=lambda ctx, inputs, output: ctx.save_for_backward(inputs[0]))


def _gelu(x: torch.Tensor) -> torch.Tensor:
    return _gelu_op(x) if torch.compiler.is_compiling() else F.gelu(x)


@torch.library.custom_op("torchrl_hdt::uniform_int16", mutates_args=())
def _uniform_int16(like: torch.Tensor) -> torch.Tensor:
    """Uniform int16 values shaped like ``like``: four per 64-bit draw of torch's default
    generator (``torch.manual_seed`` applies). An opaque op, so ``torch.compile`` keeps this fast
    generator instead of lowering to its own per-element RNG."""
    words = torch.empty((like.numel() + 3) // 4, dtype=torch.int64, device=like.device)
    words.random_(-2 ** 63, 2 ** 63 - 1)
    bits = words.view(torch.int16)
    return (bits if bits.numel() == like.numel() else bits[:like.numel()].clone()).view(like.shape)


@_uniform_int16.register_fake
def _(like):
    return torch.empty(like.shape, dtype=torch.int16, device=like.device)


def dropout(x: torch.Tensor, p: float) -> torch.Tensor:
    """Inverted dropout, zeroing each element with probability ``p`` (rounded to 1/65536).

    The same distribution as ``F.dropout``, with its keep mask drawn from 16-bit uniform integers,
    four per 64-bit draw: on CPU that is ~8x cheaper than ``bernoulli_`` (which was ~15% of a
    training step). ``p = 0`` returns ``x`` itself.
    """
    if p <= 0.0:
        return x
    if p >= 1.0:
        return x * 0.0
    drop = round(p * 65536)
    bits = _uniform_int16(x.detach())
    scale = torch.full((), 65536 / (65536 - drop), dtype=x.dtype, device=x.device)
    keep = torch.where(bits >= drop - 32768, scale, torch.zeros((), dtype=x.dtype, device=x.device))
    return x * keep


def _layer(weights: Mapping[str, torch.Tensor] | None, layer: int,
           batch: torch.Size) -> dict[str, torch.Tensor] | None:
    """Layer ``layer`` of per-sample weights ``[*B', L, ...]``, flattened to ``[N', ...]``."""
    if weights is None:
        return None
    out = {}
    for name, w in weights.items():
        n_batch = w.dim() - WEIGHT_DIMS[name] - 1
        if tuple(w.shape[:n_batch]) != tuple(batch[:n_batch]):
            raise ValueError(f"generated weight {name!r} has batch {tuple(w.shape[:n_batch])}, "
                             f"which is not a prefix of the input batch {tuple(batch)}")
        out[name] = w.select(n_batch, layer).reshape(-1, *w.shape[n_batch + 1:]) if n_batch \
            else w[layer]
    return out


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, (nn.Linear, nn.Embedding)):
        nn.init.normal_(module.weight, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)


def _check_window(observation, action, return_to_go, timestep, mask) -> None:
    """Every window entry present and agreeing in ``[*B, K]``, or one error naming the entry."""
    entries = {"observation": (observation, 1), "action": (action, 1), "return_to_go": (return_to_go, 1),
               "timestep": (timestep, 0), "mask": (mask, 0)}
    for key, (value, _) in entries.items():
        if value is None and key != "mask":
            raise ValueError(f"the window has no {key!r}: a DT window needs 'observation' [*B, K, obs_dim], "
                             "'action' [*B, K, act_dim], 'return_to_go' [*B, K, 1], 'timestep' [*B, K] "
                             "(and optionally 'mask' [*B, K])")
    if observation.dim() < 2:
        raise ValueError(f"observation must be [*B, K, obs_dim], got shape {list(observation.shape)}")
    lead = observation.shape[:-1]
    for key, (value, event_dims) in entries.items():
        if value is None:
            continue
        shape = value.shape[:value.dim() - event_dims] if event_dims else value.shape
        if shape != lead or (key == "return_to_go" and value.shape[-1] != 1):
            expected = list(lead) + ([{"action": "act_dim", "return_to_go": 1}.get(key, "obs_dim")]
                                     if event_dims else [])
            raise ValueError(f"window entry {key!r} has shape {list(value.shape)}, expected {expected} "
                             f"(observation is {list(observation.shape)})")
