"""Benchmark: data-parallel update throughput, ``torchrun`` with 2 CPU processes (gloo) against one.

One update = :class:`~torchrl_hdt.train.learner.Learner.update` (forward, action-MSE loss with the
padding mask, backward, the gradients' all-reduce, clipping, AdamW) of the paper-size DT (512, 4,
8; Meta-World sizes, K = 20) on a global batch of 64 windows: one process takes all 64, each of
2 data-parallel processes 32 (:mod:`torchrl_hdt.train.distributed`). Every process runs 1
intra-op thread, so the ratio measures the scaling of the data-parallel path; the single process
with 2 threads (the whole 2-core machine for one process) is reported beside it.

Contenders are launched round-robin (one launch each per round, the order rotated every round):
``single_1t`` and ``single_2t`` as one process, ``ddp_2x1t`` through ``torch.distributed.run``, and
``pair_1t``: two independent ``single_1t`` processes at once, each on the full 64 windows, which is
the most two processes of this machine's cores can do with no communication at all (shared caches
and memory bandwidth); ``ddp_vs_pair`` says how much of that ceiling the data-parallel path keeps.
Each launch times ``updates`` updates after 2 warm-up updates; its rate is global windows per
second. Run it alone on the machine: any other load breaks the comparison.

Budget (``budget_s``, default ``BUDGET_S`` = 180 s at the paper size; ``python -m benchmarks.run
--only ddp --budget 180``): a first ``single_1t`` launch of 2 timed updates measures the launch
overhead (start-up, imports, warm-up) and one update's time; the number of timed updates per
launch is then what lets every round fit the rest of the budget (at least 2), charging every
launch the single process's update time (the slowest of the three); where not even the default 2
rounds of 2 updates fit, fewer rounds run (at least 1), so a budget below about 4 launch
overheads is overrun. The calibration launch is not one of the timed rounds.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from hdt_benchmarks.common import check, median, ratio

NAME = "ddp"
FIELDS = ("size", "updates", "repeats", "calibration", "windows_per_s", "ddp_vs_single_1t",
          "ddp_vs_single_2t", "pair_vs_single_1t", "ddp_vs_pair", "checks")
#: seconds the paper-size measurement aims to take (calibration launch included)
BUDGET_S = 180.0
SIZES = {"paper": dict(embed_dim=512, n_layers=4, n_heads=8, batch=64),
         "smoke": dict(embed_dim=32, n_layers=1, n_heads=1, batch=8)}


def worker(size: str, updates: int, threads: int) -> None:
    """One process of a launch: prints ``{"seconds": ...}`` (rank 0)."""
    import torch
    from tensordict import TensorDict

    from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
    from torchrl_hdt.objectives import make_dt_loss
    from torchrl_hdt.train.distributed import init_distributed, is_main, world
    from torchrl_hdt.train.learner import Learner

    torch.set_num_threads(threads)
    rank, n = init_distributed(torch.device("cpu"))
    s = SIZES[size]
    torch.manual_seed(0)
    dt = DecisionTransformer(39, 4, s["embed_dim"], s["n_layers"], s["n_heads"], context=20)
    learner = Learner(make_dt_loss(make_dt_actor(dt)), dt.parameters(), lr=1e-4)
    b, k = s["batch"] // n, 20
    g = torch.Generator().manual_seed(rank)
    ends = torch.randint(0, 200, (b,), generator=g)
    mask = torch.arange(k)[None] > (k - 2 - ends[:, None])  # left padding where the episode starts late
    timestep = (ends[:, None] - k + 1 + torch.arange(k)).clamp_min(0)
    batch = TensorDict(observation=torch.randn(b, k, 39, generator=g),
                       action=torch.rand(b, k, 4, generator=g) * 2 - 1,
                       return_to_go=torch.rand(b, k, 1, generator=g), timestep=timestep, mask=mask, batch_size=[b])
    for _ in range(2):
        learner.update(batch)
    if n > 1:
        torch.distributed.barrier()
    tic = time.perf_counter()
    for _ in range(updates):
        learner.update(batch)
    seconds = time.perf_counter() - tic
    if is_main():
        print(json.dumps({"seconds": seconds, "world": world()[1]}))


def _launch(size: str, updates: int, procs: int, threads: int, copies: int = 1) -> float:
    """Runs one launch (``copies`` independent ones at once); returns the seconds its ``updates``
    timed updates took (rank 0; the slowest copy)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    cmd = [sys.executable, "-m", "hdt_benchmarks.ddp", size, str(updates), str(threads)]
    if procs > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs),
               "-m", "hdt_benchmarks.ddp", size, str(updates), str(threads)]
    running = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
               for _ in range(copies)]
    seconds = []
    for proc in running:
        out, _ = proc.communicate(timeout=1800)
        if proc.returncode:
            raise subprocess.CalledProcessError(proc.returncode, cmd)
        seconds.append(json.loads(out.strip().splitlines()[-1])["seconds"])
    return max(seconds)


def updates_for_budget(budget_s: float, launch_s: float, update_s: float, repeats: int,
                       launches: int = 3) -> int:
    """Timed updates per launch so that ``repeats`` rounds of ``launches`` launches fit
    ``budget_s``, given one launch's fixed cost ``launch_s`` and one update's ``update_s``.

    Examples:
        >>> updates_for_budget(180.0, launch_s=10.0, update_s=1.0, repeats=2)
        20
        >>> updates_for_budget(10.0, launch_s=10.0, update_s=1.0, repeats=2)  # never under 2
        2
    """
    per_launch = budget_s / (repeats * launches) - launch_s
    return max(2, int(per_launch / max(update_s, 1e-9)))


def _calibrate(size: str) -> tuple[float, float, float]:
    """One ``single_1t`` launch of 2 timed updates: ``(its wall time, launch overhead, one update)``."""
    tic = time.perf_counter()
    seconds = _launch(size, 2, 1, 1)
    wall = time.perf_counter() - tic
    return wall, wall - seconds, seconds / 2


def run(smoke: bool = False, repeats: int | None = None, budget_s: float | None = None) -> dict:
    """``budget_s``: aim for this many seconds (default ``BUDGET_S`` at the paper size, none for the
    smoke run: 2 updates); the timed updates per launch follow from a calibration launch."""
    size = "smoke" if smoke else "paper"
    repeats = repeats or (1 if smoke else 2)
    budget_s = budget_s if budget_s is not None else (None if smoke else BUDGET_S)
    updates, calibration = 2, None
    if budget_s is not None:
        wall, overhead, update_s = _calibrate(size)
        rounds_that_fit = int((budget_s - wall) / (4 * (overhead + 2 * update_s)))
        repeats = max(1, min(repeats, rounds_that_fit))  # fewer rounds before fewer updates
        updates = updates_for_budget(budget_s - wall, overhead, update_s, repeats, launches=4)
        calibration = {"launch_s": overhead, "update_s": update_s, "budget_s": budget_s}
    launches = {"single_1t": (1, 1, 1), "single_2t": (1, 2, 1), "ddp_2x1t": (2, 1, 1), "pair_1t": (1, 1, 2)}
    times = {name: [] for name in launches}
    names = list(launches)
    for r in range(repeats):
        for name in names[r % 4:] + names[:r % 4]:
            times[name].append(_launch(size, updates, *launches[name]))
    batch = SIZES[size]["batch"]
    rate = {name: batch * updates * launches[name][2] / median(t) for name, t in times.items()}
    vs_1t, vs_2t = ratio(times["single_1t"], times["ddp_2x1t"]), ratio(times["single_2t"], times["ddp_2x1t"])
    # the pair does twice the single process's work in its time
    pair = median([2 * a / b for a, b in zip(times["single_1t"], times["pair_1t"])])
    return {"size": size, "updates": updates, "repeats": repeats, "calibration": calibration,
            "windows_per_s": rate, "ddp_vs_single_1t": vs_1t, "ddp_vs_single_2t": vs_2t,
            "pair_vs_single_1t": pair, "ddp_vs_pair": vs_1t / pair,
            "checks": [check("paper: 2 procs / 1 proc (1 thread each) windows/s", vs_1t, 1.6),
                       check("paper: 2 procs x 1 thread / 1 proc x 2 threads", vs_2t, 1.0),
                       check("paper: 2 DDP procs / 2 independent procs (the cores' ceiling)", vs_1t / pair, 0.9)]}


if __name__ == "__main__":
    worker(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
