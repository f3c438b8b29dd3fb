"""Benchmark 5: expert data collection, env steps/s with 2 workers against 1.

:func:`torchrl_hdt.data.collect.collect` end to end (worker start-up, env creation, the scripted
experts with action noise 0.1, writing the memmap datasets), into a fresh temporary directory per
run, for the same tasks with ``workers=1`` and ``workers=2``, rounds interleaved:

* PointMaze: 8 training tasks x (``EPISODES`` noisy episodes + 1 demo) x 300 steps;
* Meta-World ML45: 8 training tasks x (``EPISODES`` noisy episodes + 1 demo) x 200 steps.

``collect`` parallelises over tasks (one spawned process per worker, ``torch`` threads 1 each),
so the speed-up is bounded by the 2 cores and by the workers' start-up (imports, env creation),
which a larger collection amortises; ``startup_s`` estimates it as
``2-worker time - (1-worker time / 2)``.
"""
from __future__ import annotations

import shutil
import tempfile

from hdt_benchmarks.common import check, median, ratio

NAME = "collection"
TARGET = 1.7
TASKS = 8
SUITES = {"pointmaze": 10, "metaworld-ml45": 10}  # noisy episodes per task
SMOKE_SUITES = {"pointmaze": 1}
FIELDS = ("suites", "checks")
SUITE_FIELDS = ("tasks", "episodes", "steps", "steps_per_s_1", "steps_per_s_2", "speedup",
                "startup_s", "skipped")


def _collect_once(suite, tasks, episodes: int, workers: int, suite_kwargs: dict) -> tuple[int, float]:
    from torchrl_hdt.data.collect import collect

    out = tempfile.mkdtemp(prefix="hdt-bench-collect-")
    try:
        summary = collect(suite, out, episodes=episodes, demos=1, noise=0.1, workers=workers,
                          tasks=tasks, suite_kwargs=suite_kwargs, progress=False)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return summary["steps"], summary["seconds"]


def bench_suite(name: str, episodes: int, repeats: int, smoke: bool) -> dict:
    from torchrl_hdt.envs.suite import get_suite

    suite_kwargs = {"max_episode_steps": 5} if smoke else {}
    suite = get_suite(name, **suite_kwargs)
    tasks = [t.name for t in suite.tasks_in("train")[:2 if smoke else TASKS]]
    seconds = {1: [], 2: []}
    steps = 0
    for r in range(repeats):
        for workers in ((1, 2) if r % 2 == 0 else (2, 1)):
            steps, s = _collect_once(name, tasks, episodes, workers, suite_kwargs)
            seconds[workers].append(s)
    return {"tasks": tasks, "episodes": episodes, "steps": steps,
            "steps_per_s_1": steps / median(seconds[1]), "steps_per_s_2": steps / median(seconds[2]),
            "speedup": ratio(seconds[1], seconds[2]),
            "startup_s": median(seconds[2]) - median(seconds[1]) / 2, "skipped": None}


def run(smoke: bool = False, repeats: int | None = None) -> dict:
    repeats = repeats or (1 if smoke else 2)
    out, checks = {}, []
    for name, episodes in (SMOKE_SUITES if smoke else SUITES).items():
        try:
            row = bench_suite(name, episodes, repeats, smoke)
        except ImportError as err:
            row = {k: None for k in SUITE_FIELDS}
            row["skipped"] = f"skipped: {type(err).__name__}: {err}"
        out[name] = row
        if row["skipped"] is None:
            checks.append(check(f"{name}: 2 workers / 1 worker steps/s", row["speedup"], TARGET))
    return {"suites": out, "checks": checks}
