"""Benchmark 1: training-step throughput of our DT against TorchRL's ``DTActor`` (HF GPT2 inside).

One training step = forward + action-MSE loss + backward + AdamW step, on Meta-World sizes
(39-dim observations, 4-dim actions), context ``K = 20`` (60 tokens), dropout 0.1 everywhere
(the paper's DT; GPT2's ``resid/attn/embd_pdrop``), at the same embedding / blocks / heads
(GELU MLP of width 4d on both sides):

* ``small``: (128, 3, 1), batch 256;
* ``paper``: (512, 4, 8), batch 64 (HDT's DT, Tables 6-7).

Our DT sees the windows the multi-task sampler makes (ends drawn uniformly in 200-step episodes,
so some are left-padded and the padding mask is on); ``DTActor`` has no padding mask and sees the
same windows without it.

Contenders, all timed round-robin in the same run (see :mod:`hdt_benchmarks.common`):

* ``peer_fp32``: ``DTActor`` as users run it: fp32, ``torch.optim.AdamW`` defaults;
* ``peer_bf16``: the same under ``torch.autocast("cpu", torch.bfloat16)`` (AMX): its best;
* ``ours_fp32``: our DT, fp32, default AdamW: the numerical reference;
* ``ours_eager``: our training configuration, eager: bf16 autocast where bf16 is fast
  (:func:`torchrl_hdt.precision.bf16_is_fast`, what ``autocast="auto"`` picks), fused AdamW;
* ``ours_best``: ``ours_eager`` with ``torch.compile`` (inductor) of forward + loss.

On a CPU without native bf16 (no AMX / AVX512-BF16) bf16 autocast is slower than fp32 by one or
two orders of magnitude, so there ``peer_bf16`` is skipped (it is not the peer's best; its fp32
is), ``ours_eager`` / ``ours_best`` run in fp32, and the ``vs_peer_bf16`` check says "skipped".

Without Hugging Face ``transformers`` (the ``bench`` extra) the ``DTActor`` peer cannot be built:
both peers are skipped, and so are their checks (``NO_PEER``).

The loss check trains copies of one model on one fixed batch (dropout off, so the runs are
deterministic) with ``ours_fp32`` and ``ours_best`` for a few steps and reports the largest
relative difference of their losses.
"""
from __future__ import annotations

import copy
import importlib.util
from typing import Callable

import torch
from torch.nn import functional as F

from hdt_benchmarks.common import check, interleaved, median, ratio
from torchrl_hdt.precision import bf16_is_fast

NAME = "train_step"
OBS_DIM, ACT_DIM, CONTEXT, EPISODE = 39, 4, 20, 200
SIZES = {"small": dict(embed_dim=128, n_layers=3, n_heads=1, batch=256),
         "paper": dict(embed_dim=512, n_layers=4, n_heads=8, batch=64)}
SMOKE_SIZES = {"small": dict(embed_dim=32, n_layers=1, n_heads=1, batch=8),
               "paper": dict(embed_dim=64, n_layers=2, n_heads=2, batch=4)}
VARIANTS = ("peer_fp32", "peer_bf16", "ours_fp32", "ours_eager", "ours_best")
#: relative tolerance of ``ours_best``'s losses against ``ours_fp32``'s (bf16 has 8 mantissa bits)
LOSS_RTOL = 0.02
TARGETS = {"vs_peer_fp32": 3.0, "vs_peer_bf16": 2.0}
FIELDS = ("sizes", "variants", "loss_rtol", "loss_max_rel_diff", "compile_backend", "checks")
SIZE_FIELDS = ("embed_dim", "n_layers", "n_heads", "batch", "bf16", "seq_per_s", "vs_peer_fp32",
               "vs_peer_bf16", "best_vs_ours_fp32", "eager_vs_ours_fp32", "compile_speedup",
               "params_ours", "params_peer")
NO_BF16 = "no native bf16 on this CPU (bf16 autocast is slower than fp32 here)"
NO_PEER = "no transformers (pip install 'torchrl_hdt[bench]'): TorchRL's DTActor peer not built"


def has_peer() -> bool:
    """Whether TorchRL's ``DTActor`` (HF GPT2 inside) can be built here."""
    return importlib.util.find_spec("transformers") is not None


def make_batch(batch: int, context: int = CONTEXT, episode: int = EPISODE, seed: int = 0) -> dict:
    """Random windows shaped like the sampler's: ends uniform in ``[0, episode)``, left padding."""
    g = torch.Generator().manual_seed(seed)
    end = torch.randint(0, episode, (batch,), generator=g)
    steps = end[:, None] + torch.arange(1 - context, 1)
    mask = steps >= 0
    m = mask[..., None].float()
    return {"observation": torch.randn(batch, context, OBS_DIM, generator=g) * m,
            "action": (torch.rand(batch, context, ACT_DIM, generator=g) * 2 - 1) * m,
            "return_to_go": torch.rand(batch, context, 1, generator=g) * 400 * m,
            "timestep": steps.clamp_min(0), "mask": mask}


def make_ours(embed_dim: int, n_layers: int, n_heads: int, dropout: float = 0.1):
    from torchrl_hdt.modules import DecisionTransformer

    return DecisionTransformer(OBS_DIM, ACT_DIM, embed_dim, n_layers, n_heads, context=CONTEXT,
                               dropout=dropout)


def make_peer(embed_dim: int, n_layers: int, n_heads: int, dropout: float = 0.1):
    """TorchRL's ``DTActor`` at our sizes (GELU, MLP 4d, 1024 positions, dropout everywhere)."""
    import transformers
    from torchrl.modules import DTActor

    transformers.logging.set_verbosity_error()
    cfg = dict(n_embd=embed_dim, n_layer=n_layers, n_head=n_heads, n_inner=4 * embed_dim,
               activation="gelu", n_positions=1024, resid_pdrop=dropout, attn_pdrop=dropout)
    return DTActor(OBS_DIM, ACT_DIM, transformer_config=cfg)


def ours_loss(model, batch: dict) -> torch.Tensor:
    """The stages' loss (``make_dt_loss``: ``DTLoss`` with ``loss_mask_key="mask"``) on plain tensors:
    padded steps are out of the mean."""
    pred = model(batch["observation"], batch["action"], batch["return_to_go"], batch["timestep"],
                 batch["mask"])
    err = (pred.float() - batch["action"]).pow(2).mean(-1)
    mask = batch["mask"].to(err.dtype)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


def peer_loss(model, batch: dict) -> torch.Tensor:
    """TorchRL's ``DTLoss``: MSE over every position."""
    pred = model(batch["observation"], batch["action"], batch["return_to_go"])
    return F.mse_loss(pred.float(), batch["action"])


def make_step(model, loss_fn: Callable, batch: dict, bf16: bool, fused: bool = False,
              compile: bool = False, backend: str = "inductor", lr: float = 1e-4) -> Callable:
    """A zero-argument training step of ``model`` on ``batch``; returns the loss tensor."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, fused=True) if fused else torch.optim.AdamW(params, lr=lr)

    device = params[0].device.type

    def forward(batch):
        with torch.autocast(device, torch.bfloat16, enabled=bf16):
            return loss_fn(model, batch)

    if compile:
        forward = torch.compile(forward, backend=backend)

    def step():
        loss = forward(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    return step


def variant_steps(size: dict, batch: dict, bf16: bool, dropout: float = 0.1,
                  backend: str = "inductor", seed: int = 0
                  ) -> tuple[dict[str, Callable], tuple[int, int]]:
    """The contenders' training steps (``peer_bf16`` only where ``bf16``, no peer without
    ``transformers``); the parameter counts of ours and the peer (``None`` without it)."""
    torch.manual_seed(seed)
    dims = (size["embed_dim"], size["n_layers"], size["n_heads"])
    peer = make_peer(*dims, dropout) if has_peer() else None
    ours = make_ours(*dims, dropout)
    variants = [v for v in VARIANTS if (bf16 or v != "peer_bf16") and (peer is not None or not v.startswith("peer"))]
    models = {name: copy.deepcopy(peer if name.startswith("peer") else ours) for name in variants}
    for m in models.values():
        m.train()
    steps = {
        "ours_fp32": make_step(models["ours_fp32"], ours_loss, batch, bf16=False),
        "ours_eager": make_step(models["ours_eager"], ours_loss, batch, bf16=bf16, fused=True),
        "ours_best": make_step(models["ours_best"], ours_loss, batch, bf16=bf16, fused=True,
                               compile=True, backend=backend),
    }
    if peer is not None:
        steps["peer_fp32"] = make_step(models["peer_fp32"], peer_loss, batch, bf16=False)
    if peer is not None and bf16:
        steps["peer_bf16"] = make_step(models["peer_bf16"], peer_loss, batch, bf16=True)
    return ({v: steps[v] for v in variants},
            (sum(p.numel() for p in ours.parameters()), None if peer is None else sum(p.numel() for p in peer.parameters())))


def loss_match(size: dict, steps: int, backend: str, bf16: bool) -> float:
    """Largest relative difference between ``ours_best``'s and ``ours_fp32``'s losses over
    ``steps`` training steps of copies of one model on one batch (dropout 0: deterministic)."""
    torch.manual_seed(1)
    base = make_ours(size["embed_dim"], size["n_layers"], size["n_heads"], dropout=0.0)
    batch = make_batch(size["batch"], seed=1)
    ref = make_step(copy.deepcopy(base), ours_loss, batch, bf16=False, lr=1e-3)
    best = make_step(copy.deepcopy(base), ours_loss, batch, bf16=bf16, fused=True, compile=True,
                     backend=backend, lr=1e-3)
    diffs = []
    for _ in range(steps):
        a, b = ref().item(), best().item()
        diffs.append(abs(a - b) / abs(a))
    return max(diffs)


def run(smoke: bool = False, repeats: int | None = None) -> dict:
    sizes = SMOKE_SIZES if smoke else SIZES
    repeats = repeats or (1 if smoke else 7)
    backend = "eager" if smoke else "inductor"
    bf16 = bf16_is_fast("cpu")
    out_sizes, checks, loss_diffs = {}, [], []
    for size_name, size in sizes.items():
        batch = make_batch(size["batch"])
        steps, (n_ours, n_peer) = variant_steps(size, batch, bf16, backend=backend)
        times = interleaved(steps, repeats, warmup=1 if smoke else 3)
        b = size["batch"]
        row = {**size, "bf16": bf16, "seq_per_s": {k: b / median(v) for k, v in times.items()},
               "vs_peer_fp32": ratio(times["peer_fp32"], times["ours_best"]) if "peer_fp32" in times else None,
               "vs_peer_bf16": ratio(times["peer_bf16"], times["ours_best"]) if "peer_bf16" in times else None,
               "best_vs_ours_fp32": ratio(times["ours_fp32"], times["ours_best"]),
               "eager_vs_ours_fp32": ratio(times["ours_fp32"], times["ours_eager"]),
               "compile_speedup": ratio(times["ours_eager"], times["ours_best"]),
               "params_ours": n_ours, "params_peer": n_peer}
        out_sizes[size_name] = row
        for key, target in TARGETS.items():
            why = None if row[key] is not None else NO_PEER if not has_peer() else NO_BF16
            checks.append(check(f"{size_name}: ours/{key.removeprefix('vs_')} seq/s", row[key], target, skipped=why))
        loss_diffs.append(loss_match(size, 2 if smoke else 10, backend, bf16))
    loss_diff = max(loss_diffs)
    checks.append(check("loss |best-fp32|/fp32 (rel.)", loss_diff, LOSS_RTOL, "<="))
    return {"sizes": out_sizes, "variants": list(VARIANTS), "loss_rtol": LOSS_RTOL,
            "loss_max_rel_diff": loss_diff, "compile_backend": backend, "checks": checks}
