"""Benchmark 2: model FLOP utilisation of our DT's training step at the paper size.

``MFU = (training FLOPs per step / step time) / (matmul FLOP/s of the step's precision)``, where

* the FLOPs per step are counted by ``torch.utils.flop_counter.FlopCounterMode`` on one eager
  training step (forward + backward) of the very module that is timed: every ``mm`` / ``addmm`` /
  ``bmm`` / ``baddbmm`` (and SDPA, were it used), i.e. the matmul FLOPs actually executed. The
  DT's last block skips the queries, projections and MLP of the tokens whose outputs nobody reads,
  so this count is below the dense ``6 x params x tokens`` estimate, which is reported beside it
  (``dense_flops_per_step``: every matmul at every token, plus attention);
* the step is :mod:`hdt_benchmarks.train_step`'s ``ours_best`` (bf16 autocast where bf16 is fast,
  fused AdamW, ``torch.compile``), batch 64, dropout 0.1;
* the peak is the runner's own ``4096 x 4096`` matmul in the step's precision (bf16 on AMX: the
  issue's definition; fp32 on a CPU without native bf16, where bf16 matmuls are far slower than
  fp32 ones and the step runs in fp32), timed in the same rounds as the steps; MFU is the median
  of the per-round values. The other precision's rate is reported beside it (on a small matmul
  where it is the slow one).
"""
from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode

from hdt_benchmarks import train_step as ts
from hdt_benchmarks.common import check, interleaved, median
from torchrl_hdt.precision import bf16_is_fast

NAME = "mfu"
TARGET = 0.30
FIELDS = ("embed_dim", "n_layers", "n_heads", "batch", "flops_per_step", "dense_flops_per_step",
          "step_s", "achieved_flops", "matmul_bf16_flops", "matmul_fp32_flops", "mfu",
          "matmul_sizes", "peak", "mfu_of_bf16", "mfu_of_fp32", "flop_counter", "checks")


def count_step_flops(model, batch: dict) -> int:
    """Matmul FLOPs of one training step (forward + backward), from ``FlopCounterMode``."""
    counter = FlopCounterMode(display=False)
    with counter:
        ts.ours_loss(model, batch).backward()
    model.zero_grad(set_to_none=True)
    return int(counter.get_total_flops())


def dense_flops(embed_dim: int, n_layers: int, batch: int, context: int = ts.CONTEXT) -> int:
    """``6 x (matmul params of the blocks) x tokens`` + attention (``QKᵀ`` and ``PV``, fwd + bwd);
    the embeddings and the action head (< 0.5% at the paper size) are left out."""
    tokens = batch * 3 * context
    block = 12 * embed_dim ** 2
    attention = 2 * 2 * batch * (3 * context) ** 2 * embed_dim
    return 6 * n_layers * block * tokens + 3 * n_layers * attention


def _mm(n: int, dtype: torch.dtype):
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return lambda: a @ b


def run(smoke: bool = False, repeats: int | None = None) -> dict:
    size = ts.SMOKE_SIZES["paper"] if smoke else ts.SIZES["paper"]
    repeats = repeats or (1 if smoke else 7)
    backend = "eager" if smoke else "inductor"
    bf16 = bf16_is_fast("cpu")
    n_mm = 256 if smoke else 4096
    #: the slow precision's matmul is timed small (an emulated bf16 4096^3 takes minutes)
    n_slow = 256 if smoke else 512
    n = {"bf16": n_mm if bf16 else n_slow, "fp32": n_mm}
    batch = ts.make_batch(size["batch"])
    torch.manual_seed(0)
    model = ts.make_ours(size["embed_dim"], size["n_layers"], size["n_heads"]).train()
    flops = count_step_flops(model, batch)
    step = ts.make_step(model, ts.ours_loss, batch, bf16=bf16, fused=True, compile=True,
                        backend=backend)
    mm_bf16, mm_fp32 = _mm(n["bf16"], torch.bfloat16), _mm(n["fp32"], torch.float32)
    for _ in range(1 if smoke else 3):
        step(), mm_bf16(), mm_fp32()
    times = interleaved({"step": step, "bf16": mm_bf16, "fp32": mm_fp32}, repeats, warmup=0)
    mm_flops = {k: 2 * v ** 3 for k, v in n.items()}
    peak = "bf16" if bf16 else "fp32"
    per_round = [(flops / s) / (mm_flops[peak] / p) for s, p in zip(times["step"], times[peak])]
    per_round_bf16 = [(flops / s) / (mm_flops["bf16"] / b) for s, b in zip(times["step"], times["bf16"])]
    per_round_fp32 = [(flops / s) / (mm_flops["fp32"] / f) for s, f in zip(times["step"], times["fp32"])]
    mfu = median(per_round)
    return {"embed_dim": size["embed_dim"], "n_layers": size["n_layers"], "n_heads": size["n_heads"],
            "batch": size["batch"], "flops_per_step": flops,
            "dense_flops_per_step": dense_flops(size["embed_dim"], size["n_layers"], size["batch"]),
            "step_s": median(times["step"]), "achieved_flops": flops / median(times["step"]),
            "matmul_bf16_flops": mm_flops["bf16"] / median(times["bf16"]),
            "matmul_fp32_flops": mm_flops["fp32"] / median(times["fp32"]),
            "matmul_sizes": n, "peak": peak, "mfu": mfu, "mfu_of_bf16": median(per_round_bf16),
            "mfu_of_fp32": median(per_round_fp32), "flop_counter": "torch.utils.flop_counter",
            "checks": [check(f"MFU (train FLOP/s / {peak} matmul FLOP/s)", mfu, TARGET)]}
