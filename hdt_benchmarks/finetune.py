"""Benchmark 4: adapter-only fine-tuning against full fine-tuning, at the paper size.

The model is model preset ``"hdt"``'s DT (512 / 4 / 8, Meta-World sizes, dropout 0.1); windows of
``K = 20`` steps, batch 64, one training step = forward + action-MSE loss + backward + AdamW step,
bf16 autocast where bf16 is fast (``autocast="auto"``) and fused AdamW for both (eager; what the
adaptation stages run).

* ``adapter``: bottleneck-16 adapters injected in every block, ``freeze_all_but_adapters``: AdamW
  over ψ only (69,632 parameters) and no gradient computed for any frozen weight;
* ``full``: the plain DT, every parameter trained (the paper's "DT fine-tune all" baseline).

Memory: bytes of the parameters, of the gradients and of the optimiser state, counted from the
tensors after a step; and the peak RSS growth over a few steps, each configuration in a fresh
spawned process (peak RSS ``VmHWM``, reset before the steps, minus the RSS before them: activations
and the allocator's slack included, so it is the less exact of the two).
"""
from __future__ import annotations

import multiprocessing as mp

import torch

from hdt_benchmarks import train_step as ts
from hdt_benchmarks.common import check, interleaved, median, ratio, set_threads
from torchrl_hdt.precision import bf16_is_fast

NAME = "finetune"
TARGETS = {"step_time_ratio": 0.7, "optimizer_state_ratio": 0.01}
FIELDS = ("preset", "batch", "bottleneck", "trainable", "step_s", "step_time_ratio", "memory_bytes",
          "optimizer_state_ratio", "train_memory_ratio", "peak_rss_delta_bytes", "peak_rss_ratio",
          "checks")
SMOKE_SIZE = dict(embed_dim=64, n_layers=2, n_heads=2, batch=4)


def build(kind: str, size: dict | None = None, bottleneck: int = 16):
    """``(model, trainable params)`` for ``kind`` in ``("adapter", "full")``."""
    from torchrl_hdt.modules import freeze_all_but_adapters, inject_adapters
    from torchrl_hdt.presets import get_model

    torch.manual_seed(0)
    if size is None:
        model = get_model("hdt").backbone.build(ts.OBS_DIM, ts.ACT_DIM)
    else:
        model = ts.make_ours(size["embed_dim"], size["n_layers"], size["n_heads"])
    model.train()
    if kind == "adapter":
        inject_adapters(model, "adapter", bottleneck, init="random")
        return model, freeze_all_but_adapters(model)
    return model, list(model.parameters())


def make_step(model, params: list, batch: dict):
    opt = torch.optim.AdamW(params, lr=1e-4, fused=True)
    bf16 = bf16_is_fast("cpu")

    def step():
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            loss = ts.ours_loss(model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step, opt


def _nbytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def memory(model, params: list, opt) -> dict:
    state = [v for s in opt.state.values() for v in s.values() if torch.is_tensor(v)]
    out = {"params": _nbytes(model.parameters()),
           "grads": _nbytes(p.grad for p in model.parameters() if p.grad is not None),
           "optimizer_state": _nbytes(state)}
    out["train_total"] = out["params"] + out["grads"] + out["optimizer_state"]
    return out


def _status_bytes(field: str) -> int:
    """``VmRSS`` / ``VmHWM`` (peak RSS) of this process, from ``/proc/self/status``."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise OSError(f"no {field} in /proc/self/status")


def _reset_peak_rss() -> None:
    """Resets ``VmHWM`` to the current RSS (Linux ``clear_refs`` 5); harmless if refused."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _peak_rss_worker(kind: str, size: dict | None, batch_size: int, steps: int, threads: int,
                     queue) -> None:
    set_threads(threads)
    model, params = build(kind, size)
    batch = ts.make_batch(batch_size)
    step, _ = make_step(model, params, batch)
    _reset_peak_rss()
    before = _status_bytes("VmRSS")
    for _ in range(steps):
        step()
    queue.put(_status_bytes("VmHWM") - before)


def peak_rss_delta(kind: str, size: dict | None, batch_size: int, steps: int) -> int | None:
    """Peak RSS growth over ``steps`` training steps, measured in a fresh spawned process."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_peak_rss_worker,
                       args=(kind, size, batch_size, steps, torch.get_num_threads(), queue))
    proc.start()
    try:
        value = queue.get(timeout=600)
    except Exception:  # noqa: BLE001 - a failed measurement is reported as missing
        value = None
    proc.join(timeout=60)
    return value


def run(smoke: bool = False, repeats: int | None = None) -> dict:
    size = SMOKE_SIZE if smoke else None
    batch_size = SMOKE_SIZE["batch"] if smoke else 64
    repeats = repeats or (1 if smoke else 9)
    batch = ts.make_batch(batch_size)
    steps, mems, trainable = {}, {}, {}
    for kind in ("adapter", "full"):
        model, params = build(kind, size)
        step, opt = make_step(model, params, batch)
        step()
        steps[kind] = step
        mems[kind] = memory(model, params, opt)
        trainable[kind] = sum(p.numel() for p in params)
    times = interleaved(steps, repeats, warmup=1 if smoke else 2)
    rss = {kind: peak_rss_delta(kind, size, batch_size, 2 if smoke else 5) for kind in steps}
    step_ratio = ratio(times["adapter"], times["full"])
    opt_ratio = mems["adapter"]["optimizer_state"] / mems["full"]["optimizer_state"]
    rss_ratio = None if None in rss.values() or not rss["full"] else rss["adapter"] / rss["full"]
    return {"preset": "hdt" if size is None else "smoke", "batch": batch_size, "bottleneck": 16,
            "trainable": trainable, "step_s": {k: median(v) for k, v in times.items()},
            "step_time_ratio": step_ratio, "memory_bytes": mems, "optimizer_state_ratio": opt_ratio,
            "train_memory_ratio": mems["adapter"]["train_total"] / mems["full"]["train_total"],
            "peak_rss_delta_bytes": rss, "peak_rss_ratio": rss_ratio,
            "checks": [check("adapter/full step time", step_ratio, TARGETS["step_time_ratio"], "<="),
                       check("adapter/full optimiser state", opt_ratio,
                             TARGETS["optimizer_state_ratio"], "<=")]}
