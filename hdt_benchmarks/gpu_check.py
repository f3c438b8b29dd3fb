"""The GPU check: paper-size training on one GPU against TorchRL's ``DTActor``, MFU, and a few
hundred updates of real ML45 pre-training; meant to take under 8 minutes (not yet timed on a GPU).

    python -m hdt_benchmarks.gpu_check --save gpu.json          # on a machine with a CUDA GPU
    python -m hdt_benchmarks.gpu_check --smoke --device cpu     # the same code path, tiny, on a CPU

1. The card's bf16 matmul rate (``8192³``, the MFU's peak) and its fp32 rate.
2. One training step at the paper size (DT 512 / 4 / 8, K = 20, Meta-World sizes) on the paper's
   batch (45 tasks x 16 windows = 720), timed round-robin with CUDA synchronisation:
   ``ours``: our DT under bf16 autocast, fused AdamW, ``torch.compile``; ``peer``: TorchRL's
   ``DTActor`` (GPT2) under the same bf16 autocast, AdamW (:mod:`hdt_benchmarks.train_step`'s models).
   ``ours / peer`` windows/s (target >= 3), and MFU = the step's counted matmul FLOPs per second /
   the bf16 matmul rate (target >= 0.40).
3. Real pre-training: ML45 expert data (``--episodes`` per training task, collected with
   ``--workers`` processes), the ``paper`` training preset's model and settings, ``--updates`` updates
   through :func:`torchrl_hdt.train.offline.pretrain_dt` on the GPU; the measured updates/s gives
   the paper's 40,000 updates' time.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time

import torch

from hdt_benchmarks import train_step as ts
from hdt_benchmarks.common import check, machine_info, median
from hdt_benchmarks.mfu import count_step_flops

PAPER = dict(embed_dim=512, n_layers=4, n_heads=8, batch=720)
SMOKE = dict(embed_dim=32, n_layers=1, n_heads=1, batch=8)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fns: dict, device: torch.device, repeats: int, inner: int) -> dict[str, list[float]]:
    """Seconds per call of every callable, round-robin, synchronised around each sample."""
    names, out = list(fns), {n: [] for n in fns}
    for n in names:
        fns[n]()
    for r in range(repeats):
        for n in names[r % len(names):] + names[:r % len(names)]:
            _sync(device)
            tic = time.perf_counter()
            for _ in range(inner):
                fns[n]()
            _sync(device)
            out[n].append((time.perf_counter() - tic) / inner)
    return out


def matmul_rates(device: torch.device, n: int, repeats: int) -> dict[str, float]:
    rates = {}
    for name, dtype in (("bf16", torch.bfloat16), ("fp32", torch.float32)):
        a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
        rates[name] = 2 * n ** 3 / median(timed({"mm": lambda: a @ b}, device, repeats, 5)["mm"])
    return rates


def train_steps(device: torch.device, size: dict, repeats: int, compile: bool) -> dict:
    torch.manual_seed(0)
    dims = (size["embed_dim"], size["n_layers"], size["n_heads"])
    batch = {k: v.to(device) for k, v in ts.make_batch(size["batch"]).items()}
    ours, peer = ts.make_ours(*dims).to(device).train(), ts.make_peer(*dims).to(device).train()
    bf16 = device.type == "cuda" and torch.cuda.is_bf16_supported()
    steps = {"ours": ts.make_step(ours, ts.ours_loss, batch, bf16=bf16, fused=device.type == "cuda",
                                  compile=compile),
             "peer": ts.make_step(peer, ts.peer_loss, batch, bf16=bf16)}
    times = timed(steps, device, repeats, 3)
    flops = count_step_flops(ts.make_ours(*dims).to(device), batch)
    step_s = median(times["ours"])
    return {"bf16": bf16, "batch": size["batch"], "ours_step_s": step_s, "peer_step_s": median(times["peer"]),
            "ours_vs_peer": median([p / o for p, o in zip(times["peer"], times["ours"])]),
            "flops_per_step": flops, "achieved_flops": flops / step_s}


def pretraining(device: torch.device, episodes: int, updates: int, workers: int, smoke: bool) -> dict:
    from torchrl_hdt.data.collect import collect
    from torchrl_hdt.data.dataset import ExpertDataset
    from torchrl_hdt.presets import build_model, get_model
    from torchrl_hdt.train import get_training_preset
    from torchrl_hdt.train.offline import pretrain_dt, set_normalization

    suite, model = ("pointmaze", "hdt-small") if smoke else ("metaworld-ml45", "hdt")
    per_iteration = 1 if smoke else 10
    cfg = get_training_preset("paper").replace(
        model=model, device=str(device), checkpoint_interval=10 ** 6,
        offline={"updates_per_iteration": per_iteration, "pretrain_iterations": max(2, updates // per_iteration),
                 **({"batch_per_task": 2} if smoke else {})})
    root = tempfile.mkdtemp(prefix="gpu_check-")
    tic = time.perf_counter()
    kwargs = {"max_episode_steps": 20} if smoke else {}
    collect(suite, f"{root}/data", episodes=episodes, demos=1, workers=workers, progress=False,
            suite_kwargs=kwargs, tasks=["s3_3-g1_1", "s4_4-g2_2"] if smoke else None)
    collect_s = time.perf_counter() - tic
    dataset = ExpertDataset(f"{root}/data")
    spec = get_model(model)
    backbone, _ = build_model(spec, dataset.meta["obs_dim"], dataset.meta["act_dim"])
    backbone.to(device)
    set_normalization(dataset, backbone)
    tic = time.perf_counter()
    out = pretrain_dt(spec, backbone, dataset, cfg, f"{root}/pretrain", progress=False)
    _sync(device)
    seconds = time.perf_counter() - tic
    n = cfg.offline.pretrain_iterations * cfg.offline.updates_per_iteration
    losses = [h["loss"] for h in out["history"]]
    return {"suite": suite, "model": model, "episodes_per_task": episodes, "collect_s": round(collect_s, 1),
            "updates": n, "seconds": round(seconds, 1), "updates_per_s": n / seconds,
            "loss_first": losses[0], "loss_last": losses[-1],
            "paper_40000_updates_h": 40_000 / (n / seconds) / 3600}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--smoke", action="store_true", help="tiny sizes (exercises the code, measures nothing)")
    p.add_argument("--episodes", type=int, default=20, help="ML45 expert episodes per training task")
    p.add_argument("--updates", type=int, default=300, help="real pre-training updates")
    p.add_argument("--workers", type=int, default=12, help="collection processes")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--save", default="", help="also write the JSON here")
    args = p.parse_args(argv)
    from torchrl_hdt.device import resolve_device

    device = resolve_device(args.device)
    smoke = args.smoke
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    result = {"machine": machine_info(), "device": card}
    result["matmul_flops"] = matmul_rates(device, 256 if smoke else 8192, 1 if smoke else args.repeats)
    result["train_step"] = train_steps(device, SMOKE if smoke else PAPER, 1 if smoke else args.repeats,
                                       compile=not smoke)
    ts_ = result["train_step"]
    peak = result["matmul_flops"]["bf16" if ts_["bf16"] else "fp32"]
    result["mfu"] = ts_["achieved_flops"] / peak
    result["pretraining"] = pretraining(device, 2 if smoke else args.episodes, 10 if smoke else args.updates,
                                        min(args.workers, 2) if smoke else args.workers, smoke)
    result["checks"] = [check("paper: ours / DTActor windows/s", ts_["ours_vs_peer"], 3.0),
                        check("MFU (of the bf16 matmul rate)", result["mfu"], 0.40)]
    text = json.dumps(result, indent=1, default=float)
    print(text)
    if args.save:
        with open(args.save, "w") as f:
            f.write(text)
    return result


if __name__ == "__main__":
    main()
