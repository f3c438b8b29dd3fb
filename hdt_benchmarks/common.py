"""Shared timing helpers of the benchmarks: interleaved repeats, medians, matmul rates, machine info.

Every figure the benchmarks report is a ratio between two things measured in the same run, because
absolute times on a shared CPU are noisy. To fight drifting load, the contenders of one comparison
are timed *round-robin* (one repeat of each per round, the order rotated every round), and a ratio
is the median of the per-round ratios rather than a ratio of medians.
"""
from __future__ import annotations

import os
import platform
import statistics
import subprocess
import time
from typing import Callable, Mapping

import torch

from torchrl_hdt.precision import bf16_is_fast

__all__ = ["set_threads", "interleaved", "median", "ratio", "matmul_rate", "machine_info",
           "check", "Timer"]

DEFAULT_THREADS = 2


def set_threads(n: int = DEFAULT_THREADS) -> int:
    """``torch.set_num_threads(n)`` (the benchmarks' default: the 2 cores of the reference box)."""
    torch.set_num_threads(n)
    return torch.get_num_threads()


class Timer:
    """``with Timer() as t: ...; t.seconds``."""

    def __enter__(self):
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.start


def interleaved(fns: Mapping[str, Callable[[], object]], repeats: int, warmup: int = 1,
                inner: int = 1) -> dict[str, list[float]]:
    """Times every callable ``repeats`` times, round-robin, after ``warmup`` untimed calls each.

    Args:
        fns: ``{name: zero-argument callable}``; one call is one unit of work.
        repeats: timed rounds; each round times every callable once, the order rotated per round.
        warmup: untimed calls of each callable first (compilation, allocator, caches).
        inner: calls per timed sample (the sample is their mean).

    Returns:
        ``{name: [seconds per call, one per round]}`` in round order.
    """
    names = list(fns)
    for name in names:
        for _ in range(warmup):
            fns[name]()
    out: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        order = names[r % len(names):] + names[:r % len(names)]
        for name in order:
            start = time.perf_counter()
            for _ in range(inner):
                fns[name]()
            out[name].append((time.perf_counter() - start) / inner)
    return out


def median(xs) -> float:
    return float(statistics.median(xs))


def ratio(num: list[float], den: list[float]) -> float:
    """Median over rounds of ``num[i] / den[i]`` (e.g. peer time / our time = our speed-up)."""
    return median([a / b for a, b in zip(num, den)])


def matmul_rate(dtype: torch.dtype = torch.bfloat16, n: int = 2048, repeats: int = 7) -> float:
    """FLOP/s of an ``n x n @ n x n`` matmul in ``dtype`` (median of ``repeats``)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    times = interleaved({"mm": lambda: a @ b}, repeats, warmup=0)["mm"]
    return 2 * n ** 3 / median(times)


def machine_info() -> dict:
    """CPU model line (``lscpu``), logical CPUs, torch threads, versions."""
    model = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
        flags = next((line for line in out.splitlines() if line.startswith("Flags:")), "")
        amx = "amx_bf16" in flags
    except (OSError, subprocess.SubprocessError):
        amx = False
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    return {"cpu_model": model, "logical_cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "amx_bf16": amx, "bf16_is_fast": bf16_is_fast("cpu"), "load_avg_1min": round(load, 2), "torch": torch.__version__,
            "python": platform.python_version()}


def check(metric: str, value: float | None, target: float, op: str = ">=",
          skipped: str | None = None) -> dict:
    """One row of the runner's table: ``value op target`` (``">="`` or ``"<="``).

    ``skipped``: why it was not measured on this machine (``value`` is then ``None`` and ``pass``
    ``None``: neither a pass nor a miss)."""
    if skipped is not None:
        return {"metric": metric, "value": None, "target": float(target), "op": op, "pass": None,
                "skipped": skipped}
    ok = value >= target if op == ">=" else value <= target
    return {"metric": metric, "value": float(value), "target": float(target), "op": op,
            "pass": bool(ok), "skipped": None}
