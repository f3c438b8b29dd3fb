"""The levers behind :mod:`hdt_benchmarks.train_step`'s numbers, each measured on its own.

For each size (``small``: 128 / 3 / 1, batch 256; ``paper``: 512 / 4 / 8, batch 64), a training
step of our DT in our eager training configuration (bf16 autocast where bf16 is fast, fused AdamW,
dropout 0.1) against the
same step with one lever undone, timed round-robin; ``speedup`` = time without / time with
(> 1: the lever pays). The lever is undone by swapping one function of
:mod:`torchrl_hdt.modules.decision_transformer` for the plain version during the "without"
calls only:

* ``fused_adamw``: ``AdamW(fused=True)`` vs the default (per-parameter for-loop on CPU);
* ``int16_dropout``: dropout masks from 16-bit uniform integers vs ``F.dropout`` (``bernoulli_``);
* ``written_out_attention``: ``baddbmm`` / fp32 softmax / dropout / ``bmm`` vs
  ``F.scaled_dot_product_attention`` (with its dropout; math kernel on CPU);
* ``last_block_state_queries``: the last block on the state tokens only vs on every token;
* ``bf16_layer_norm``: LayerNorm on the bf16-cast input vs LayerNorm in fp32, then cast (only
  measured where bf16 is fast: without autocast the two are the same code);
* ``dropout_off`` (not a lever: the price of the paper's dropout 0.1): dropout 0 vs 0.1
  (``speedup`` = time at 0.1 / time at 0).

And one hypernetwork lever (``hypernet``, not per DT size): ``first_conv_once``, the
:class:`~torchrl_hdt.modules.HyperNetwork`'s forward + backward on the small preset's demo batch
(one 300-step demo per PointMaze training task, 50, for ``hdt-small``'s 3 layers of width 128)
as written in the module (the first convolution once, the layer embedding's term as a convolution
of the mask) vs :func:`per_layer_encode`, eq. 3 as the paper writes it (the layer embedding added
to every token, both convolutions once per layer).

``bf16 autocast`` and ``torch.compile`` are in :mod:`hdt_benchmarks.train_step`
(``eager_vs_ours_fp32``, ``compile_speedup``).
"""
from __future__ import annotations

import contextlib
import copy

import torch
from torch.nn import functional as F

from hdt_benchmarks import train_step as ts
from hdt_benchmarks.common import interleaved, median, ratio
from torchrl_hdt.precision import bf16_is_fast

NAME = "levers"
LEVERS = ("fused_adamw", "int16_dropout", "written_out_attention", "last_block_state_queries",
          "bf16_layer_norm", "dropout_off")
FIELDS = ("sizes", "levers", "hypernet", "bf16", "checks")


def _sdpa_attend(q3, k3, v3, bias, dropout_p):
    mask = None if bias is None else bias.expand(q3.shape[0], *bias.shape[1:])
    return F.scaled_dot_product_attention(q3, k3, v3, attn_mask=mask, is_causal=bias is None,
                                          dropout_p=dropout_p)


def _fp32_layer_norm(ln, x):
    return ln(x)


def _bernoulli_dropout(x, p):
    return F.dropout(x, p, training=p > 0)


@contextlib.contextmanager
def _swapped(name: str):
    """Undoes lever ``name`` inside the block (a no-op for optimiser / config levers)."""
    from torchrl_hdt.modules import decision_transformer as dtm

    swaps = {"int16_dropout": ("dropout", _bernoulli_dropout),
             "written_out_attention": ("_attend", _sdpa_attend),
             "bf16_layer_norm": ("_layer_norm", _fp32_layer_norm)}
    if name == "last_block_state_queries":
        block = dtm.DecisionTransformerBlock
        original = block.forward

        def every_token(self, x, attn_mask, adapter=None, ia3=None, queries=None):
            out = original(self, x, attn_mask, adapter, ia3, None)
            return out if queries is None else out[:, queries]

        block.forward = every_token
        try:
            yield
        finally:
            block.forward = original
        return
    if name not in swaps:
        yield
        return
    attr, plain = swaps[name]
    original = getattr(dtm, attr)
    setattr(dtm, attr, plain)
    try:
        yield
    finally:
        setattr(dtm, attr, original)


def per_layer_encode(hn, observation, return_to_go, timestep, mask=None):
    """:meth:`HyperNetwork.encode` as eq. 3 is written: ``e_l`` added to every token, both
    convolutions run once per layer id (the reference the module's exact rewrite is tested
    and timed against)."""
    n, h = observation.shape[:2]
    obs, rtg = hn.normalizer(observation, return_to_go)
    t = hn.embed_timestep(timestep.reshape(n, h, 1).float() / hn.max_timestep)
    valid = torch.ones(n, 1, h) if mask is None else mask.reshape(n, 1, h).float()
    z = []
    for layer in range(hn.n_layers):
        e_l = hn.embed_layer(hn.layer_ids[layer])
        e = torch.cat([hn.embed_state(obs) + t + e_l, hn.embed_return(rtg) + t + e_l], -1)
        x = hn.conv2(F.gelu(hn.conv1(e.transpose(1, 2) * valid)) * valid)
        z.append((x * valid).sum(-1) / valid.sum(-1))
    return torch.stack(z, 1)


def hypernet_steps(smoke: bool) -> dict:
    from torchrl_hdt.modules import HyperNetwork

    torch.manual_seed(0)
    n, h, width = (4, 20, 32) if smoke else (50, 300, 128)
    hn = HyperNetwork(6, width, 3, 16, embed_dim=width, z_dim=width)
    demo = (torch.randn(n, h, 6), torch.rand(n, h, 1), torch.arange(h).expand(n, h),
            torch.ones(n, h, dtype=torch.bool))

    def step():
        hn.zero_grad(set_to_none=True)
        sum(o.square().sum() for o in hn(*demo)).backward()

    def per_layer_step():
        hn.encode = lambda *a: per_layer_encode(hn, *a)  # the instance attribute shadows the method
        try:
            step()
        finally:
            del hn.encode

    return {"with": step, "without": per_layer_step}


def lever_steps(name: str, size: dict, batch: dict, base, bf16: bool) -> dict:
    with_, without = copy.deepcopy(base), copy.deepcopy(base)
    if name == "dropout_off":  # "with" = dropout 0, "without" = the paper's dropout 0.1
        for m in with_.modules():
            if isinstance(m, torch.nn.Dropout):
                m.p = 0.0
    on = ts.make_step(with_, ts.ours_loss, batch, bf16=bf16, fused=True)
    off = ts.make_step(without, ts.ours_loss, batch, bf16=bf16, fused=name != "fused_adamw")

    def off_step():
        with _swapped(name):
            return off()

    return {"with": on, "without": off_step}


def run(smoke: bool = False, repeats: int | None = None) -> dict:
    sizes = ts.SMOKE_SIZES if smoke else ts.SIZES
    repeats = repeats or (1 if smoke else 7)
    bf16 = bf16_is_fast("cpu")
    out = {}
    for size_name, size in sizes.items():
        batch = ts.make_batch(size["batch"])
        torch.manual_seed(0)
        base = ts.make_ours(size["embed_dim"], size["n_layers"], size["n_heads"]).train()
        row = {}
        for name in LEVERS:
            if name == "bf16_layer_norm" and not bf16:
                row[name] = {"speedup": None, "with_s": None, "without_s": None,
                             "skipped": ts.NO_BF16}
                continue
            times = interleaved(lever_steps(name, size, batch, base, bf16), repeats,
                                warmup=1 if smoke else 2)
            row[name] = {"speedup": ratio(times["without"], times["with"]),
                         "with_s": median(times["with"]), "without_s": median(times["without"])}
        out[size_name] = row
    times = interleaved(hypernet_steps(smoke), repeats, warmup=1)
    hypernet = {"first_conv_once": {"speedup": ratio(times["without"], times["with"]),
                                    "with_s": median(times["with"]), "without_s": median(times["without"])}}
    return {"sizes": out, "levers": list(LEVERS), "hypernet": hypernet, "bf16": bf16, "checks": []}
