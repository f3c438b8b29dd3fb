"""Collects expert datasets: noisy expert episodes for training tasks, clean demos for every task.

Command line (``python -m torchrl_hdt.data.collect --help``)::

    python -m torchrl_hdt.data.collect --suite pointmaze --episodes 100 --demos 1 --noise 0.1 \\
        --out data/pointmaze --workers 2 --report

For every training task, ``--episodes`` episodes of the suite's scripted expert with Gaussian action
noise (``action = clip(expert + N(0, noise^2), -1, 1)``, the executed action is recorded); for every
task (train and test), ``--demos`` noise-free demonstrations. The layout is described in
:mod:`torchrl_hdt.data.dataset`.

* Episodes are ``env.rollout(T, policy, break_when_any_done=False)`` of a batch of up to
  ``BATCH`` envs of the task stepped as one (``suite.make_env(task, num_envs=n)``, gymnasium's
  ``SyncVectorEnv``: one TorchRL step per batch), every env seeded for its episode with a seed
  derived from ``(seed, task_id, part, episode index)``, and its action noise drawn from its own
  generator: a task's data does not depend on which worker collects it, in which order, or on
  earlier interruptions. (A TorchRL ``SerialEnv`` of 10 envs was measured only ~20% faster than one
  env on PointMaze; the vector env removes TorchRL's per-env step overhead.)
* ``--workers W`` runs tasks in ``W`` processes (``concurrent.futures``, so a crashed worker is an
  error, not a hang; forked on Linux, spawned elsewhere); each worker writes whole task parts
  atomically. A script calling ``collect(..., workers=W > 1)`` should guard it with
  ``if __name__ == "__main__":`` (where workers are spawned, they re-import the main module).
* Resumable: re-running the same command skips the complete task parts and collects the rest;
  re-running with other settings on an existing directory is an error unless ``--overwrite``.
  One collection per directory at a time: a second one refuses at once (:func:`lock_directory`).
* A full disk stops the collection cleanly (free space is checked before each task part, whose
  size is known): the completed parts are kept, the partial one is removed, and the message says
  how much space the rest needs. Workers die with their parent (Linux), kill -9 included.
* ``--report`` writes ``report.md`` / ``report.json`` beside the data: per-task success rate (the
  suite's paper criterion, :meth:`Suite.episode_success`) and mean return of the demos and of the
  noisy episodes, and the tasks whose demo fails that criterion (also a logged warning).

* ``--collector-workers C`` instead steps the episodes of one task part in ``C`` processes of
  TorchRL's ``MultiSyncCollector`` (each a contiguous slice of them, seeded as above: the same
  data as in one process, tested); its workers start anew for every task part (~3 s, forked),
  so ``--workers`` stays the faster way to collect many tasks.

Multi-machine collection is out of scope here; TorchRL's ``RayCollector`` / ``DistributedCollector``
are the engines to reach for then (README, "Beyond one CPU").

Examples:
    >>> import tempfile
    >>> out = tempfile.mkdtemp()
    >>> summary = collect("pointmaze", out, episodes=2, demos=1, noise=0.1, tasks=["s3_3-g1_1"],
    ...                   suite_kwargs={"max_episode_steps": 20}, progress=False)
    >>> summary["steps"]
    60
    >>> ExpertDataset(out).episodes("s3_3-g1_1").shape
    torch.Size([2, 20])
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import ctypes
import errno
import functools
import json
import logging
import multiprocessing as mp
import os
import queue
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from torchrl_hdt.collectors.multi import EnvSlice, make_multi_collector, split_batch
from torchrl_hdt.data.dataset import (FORMAT_VERSION, PARTS, ExpertDataset, compute_stats,
                                      episode_layout, part_bytes, write_task)
from torchrl_hdt.envs.noisy import NoisyPolicy
from torchrl_hdt.envs.suite import Suite, Task, get_suite, seed_episodes, task_names
from torchrl_hdt.io import read_json, remove_stale, write_json, write_text
from torchrl_hdt.lock import LOCK_FILE, lock_directory

__all__ = ["collect", "episode_seeds", "main"]

log = logging.getLogger("torchrl_hdt")

_OWN_ENTRIES = ("meta.json", "stats.json", "report.md", "report.json", *PARTS)


def episode_seeds(seed: int, task_id: int, part: str, index: int) -> tuple[int, int]:
    """The ``(env seed, action-noise seed)`` of one episode, a pure function of its coordinates.

    Examples:
        >>> episode_seeds(0, 3, "episodes", 7) == episode_seeds(0, 3, "episodes", 7)
        True
        >>> episode_seeds(0, 3, "episodes", 7) != episode_seeds(0, 3, "demos", 7)
        True
    """
    state = np.random.SeedSequence([seed, task_id, PARTS.index(part), index]).generate_state(2)
    return int(state[0] >> 1), int(state[1] >> 1)


# ----------------------------------------------------------------------------------- the workers

_progress: Any = None  # the worker's progress queue (set by _init_worker), or a callable in-process


#: ``prctl`` option: the signal a process gets when its parent dies (Linux)
PR_SET_PDEATHSIG = 1


def _init_worker(progress_queue, parent: int) -> None:
    """A worker runs one torch thread, dies with its parent (Linux: the kernel sends it SIGKILL
    then, kill -9 of the parent included, so no orphan keeps collecting) and leaves Ctrl-C to the
    parent (which stops the pool)."""
    global _progress
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:  # the parent died before the line above
            os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    _progress = progress_queue.put


_ROLLOUT_KEYS = ("observation", "action", ("next", "reward"), ("next", "success"), ("next", "done"))


#: most episodes of one task stepped together
BATCH = 10


def _make_env(suite: Suite, task: Task, num_envs: int | None, start: str):
    """The task's env (a batch of ``num_envs``); ``start`` other than ``"task"`` is passed to
    ``make_env`` (suites that offer no other start do not take the argument)."""
    return suite.make_env(task, num_envs=num_envs, **({} if start == "task" else {"start": start}))


def _seeded_env(suite: Suite, task: Task, env_seeds: list[int], start: str = "task"):
    """A batch of envs seeded with ``env_seeds`` before every reset (:class:`EnvSlice`), so the
    episodes start alike however many resets the collector issues."""
    return _make_env(suite, task, len(env_seeds), start).append_transform(EnvSlice(0, env_seeds))


class _NoisyExpertFromFirstStep(NoisyPolicy):
    """A :class:`NoisyPolicy` whose generators are (re)seeded at the first step of the episodes:
    TorchRL's collector calls its policy once when it starts (to learn its outputs), which would
    otherwise use up noise."""

    def __init__(self, suite: Suite, task: Task, noise: float, noise_seeds: list[int]):
        super().__init__(suite.make_expert(task), noise, noise_seeds)
        self.seeds = noise_seeds

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if not bool(td.get("step_count").any()):
            for generator, seed in zip(self.generators, self.seeds):
                generator.manual_seed(int(seed))
        return super().__call__(td)


def _collect_part_multi(suite: Suite, task: Task, part: str, n: int, noise: float, seed: int, length: int,
                        workers: int, start: str = "task") -> TensorDictBase:
    """One task part over TorchRL's ``MultiSyncCollector``: every worker steps a contiguous slice of
    the part's episodes as one batch, seeded with the same per-episode seeds as in one process."""
    seeds = [episode_seeds(seed, task.task_id, part, i) for i in range(n)]
    slices = split_batch(n, workers)
    collector = make_multi_collector(
        [functools.partial(_seeded_env, suite, task, [seeds[i][0] for i in rows], start) for rows in slices],
        policy_factories=[functools.partial(_NoisyExpertFromFirstStep, suite, task, noise if part == "episodes" else 0.0,
                                            [seeds[i][1] for i in rows]) for rows in slices],
        frames_per_batch=[len(rows) * length for rows in slices], total_frames=n * length,
        reset_at_each_iter=False)
    try:
        rollout = next(iter(collector)).select(*_ROLLOUT_KEYS)
    finally:
        collector.shutdown()
    _progress(n)
    return episode_layout(rollout.to_tensordict())


def _collect_part(suite: Suite, task: Task, part: str, n: int, noise: float, seed: int,
                  length: int, collector_workers: int = 1, episode_starts: str = "task") -> TensorDictBase:
    start = episode_starts if part == "episodes" else "task"  # demos start where the task does
    if collector_workers > 1:
        return _collect_part_multi(suite, task, part, n, noise, seed, length, collector_workers, start)
    rollouts, env = [], None
    batch = BATCH if suite.vectorized else 1
    for first in range(0, n, batch):
        index = range(first, min(n, first + batch))
        if env is None or (suite.vectorized and env.batch_size[0] != len(index)):
            env = _make_env(suite, task, len(index) if suite.vectorized else None, start)
        seeds = [episode_seeds(seed, task.task_id, part, i) for i in index]
        seed_episodes(env, [env_seed for env_seed, _ in seeds])
        policy = NoisyPolicy(suite.make_expert(task), noise if part == "episodes" else 0.0,
                             [noise_seed for _, noise_seed in seeds])
        rollout = env.rollout(length, policy, break_when_any_done=False).select(*_ROLLOUT_KEYS)
        rollouts.append(rollout if suite.vectorized else rollout.unsqueeze(0))
        _progress(len(index))
    env.close()
    return episode_layout(torch.cat(rollouts))


def _collect_task(job: dict) -> int:
    """Collects and writes the missing parts of one task; returns the number of env steps."""
    steps = 0
    for part, n in job["parts"].items():
        _check_space(job["root"], job["bytes"][part])
        td = _collect_part(job["suite"], job["task"], part, n, job["noise"], job["seed"], job["length"],
                           job["collector_workers"], job["episode_starts"])
        write_task(job["root"], part, job["task"].name, td)
        steps += td.numel()
    return steps


def _check_space(root: str | Path, need: int) -> None:
    """Raises ``OSError(ENOSPC)`` if ``root``'s filesystem has less than ``need`` bytes free."""
    free = shutil.disk_usage(root).free
    if free < need:
        raise OSError(errno.ENOSPC, f"{free / 2**20:.1f} MB free in {root}, the next task part needs "
                      f"{need / 2**20:.1f} MB")


def _start_method() -> str:
    """``fork`` on Linux: a worker inherits the imported modules instead of importing torch,
    TorchRL and the simulator anew (~6 s each, measured); it runs one torch thread and never
    touches state of the parent's threads. ``spawn`` elsewhere (macOS, Windows)."""
    return "fork" if sys.platform.startswith("linux") else "spawn"


def _run_jobs(jobs: list[dict], workers: int, bar: tqdm) -> int:
    global _progress
    if workers <= 1:
        _progress = bar.update
        return sum(_collect_task(job) for job in jobs)
    ctx = mp.get_context(_start_method())
    progress_queue = ctx.Queue()
    steps = 0
    with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                initargs=(progress_queue, os.getpid())) as pool:
        pending = {pool.submit(_collect_task, job) for job in jobs}
        try:
            while pending:
                try:
                    bar.update(progress_queue.get(timeout=0.2))
                except queue.Empty:
                    pass
                done = {f for f in pending if f.done()}
                pending -= done
                steps += sum(f.result() for f in done)  # re-raises a worker's error
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)  # running tasks still finish and land
            raise
    while not progress_queue.empty():
        bar.update(progress_queue.get())
    return steps


# --------------------------------------------------------------------------------- the collection

def _settings(suite: Suite, suite_kwargs: dict, tasks: list[Task], task_names, episodes: int,
              demos: int, noise: float, seed: int, episode_starts: str = "task") -> dict:
    meta = {"format_version": FORMAT_VERSION, "suite": suite.name, "suite_kwargs": suite_kwargs,
            "episodes": episodes, "demos": demos, "noise": noise, "seed": seed,
            # only where not the default, so datasets collected before the option read back alike
            **({} if episode_starts == "task" else {"episode_starts": episode_starts}),
            "obs_dim": suite.obs_dim, "act_dim": suite.act_dim,
            "episode_length": suite.max_episode_steps, "task_names": task_names,
            "tasks": [{"task_id": t.task_id, "name": t.name, "split": t.split} for t in tasks]}
    return json.loads(json.dumps(meta))  # as it reads back from meta.json


def _prepare(root: Path, meta: dict, overwrite: bool) -> None:
    """Checks ``root`` against ``meta`` (or wipes it), writes ``meta.json``, drops stale temporaries."""
    meta_path = root / "meta.json"
    if overwrite:
        for name in _OWN_ENTRIES:
            path = root / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    if meta_path.is_file():
        old = read_json(meta_path, "use --overwrite to discard the dataset, or restore the file")
        if old != meta:
            diff = {k: (old.get(k), meta.get(k)) if k != "tasks" else "differ"
                    for k in sorted(set(old) | set(meta)) if old.get(k) != meta.get(k)}
            raise ValueError(f"{root} holds a dataset collected with other settings "
                             f"(setting: (existing, requested)): {diff}; use another --out, the same "
                             "settings to resume, or --overwrite to discard it")
    elif root.exists() and any(p.name != LOCK_FILE for p in root.iterdir()):
        raise ValueError(f"{root} exists, is not empty and is not a dataset (no meta.json); choose "
                         "another --out")
    root.mkdir(parents=True, exist_ok=True)
    for part in PARTS:
        remove_stale(root / part)
    write_json(meta_path, meta)


def collect(suite: str | Suite, out: str | Path, episodes: int, demos: int = 1, noise: float = 0.1,
            workers: int = 1, *, tasks: Sequence[str | int] | None = None, seed: int = 0,
            suite_kwargs: dict | None = None, overwrite: bool = False, report: bool = False,
            progress: bool = True, collector_workers: int = 1, episode_starts: str = "task") -> dict:
    """Collects (or finishes) an expert dataset; what the command line runs.

    Args:
        suite: registry name (built with ``get_suite(suite, **suite_kwargs)``) or a :class:`Suite`
            (picklable for ``workers > 1``); ``meta.json`` records ``suite.name`` and ``suite_kwargs``.
        out: the dataset directory.
        episodes: noisy expert episodes per training task (``>= 1``).
        demos: noise-free demonstrations per task, train and test (``>= 1``).
        noise: std of the Gaussian noise added to the expert's actions (then clipped to [-1, 1]).
        workers: processes collecting tasks in parallel (1: in this process).
        tasks: task names or ids to collect (default: all of the suite's tasks).
        seed: base seed; every episode's seeds derive from ``(seed, task_id, part, index)``.
        suite_kwargs: suite constructor kwargs (e.g. ``{"max_episode_steps": 200}``).
        overwrite: discard an existing dataset in ``out`` instead of resuming it.
        report: also write ``report.md`` and ``report.json`` (see :func:`write_report`).
        progress: show a tqdm progress bar over episodes.
        collector_workers: processes stepping the episodes of one task part together (TorchRL's
            ``MultiSyncCollector``, each worker a contiguous slice of them as one batch; a
            vectorized suite; not with ``workers > 1``); the same data as in one process.
        episode_starts: where the noisy episodes start, one of the suite's
            :attr:`~torchrl_hdt.envs.suite.Suite.starts`: ``"task"`` (the task's start, the paper's
            data) or, on PointMaze, ``"any"`` (a free cell drawn per episode; the demos keep the
            task's start).

    Returns:
        ``{"steps": env steps collected now, "seconds": ..., "steps_per_s": ..., "tasks": names of
        the tasks collected now}``.

    Raises:
        ValueError: unknown suite or task, bad counts, or ``out`` holding other settings.
        BlockingIOError: if another process is collecting into ``out``.
        OSError: ``ENOSPC`` when the disk is full (checked before each task part), saying how
            much space the missing parts need; the completed ones are kept.
    """
    if episodes < 1 or demos < 1:
        raise ValueError(f"episodes and demos must be >= 1, got {episodes} and {demos}")
    if not 0 <= noise < float("inf") or workers < 1 or seed < 0:
        raise ValueError(f"noise must be a finite std >= 0, workers >= 1 and seed >= 0, got noise={noise}, "
                         f"workers={workers}, seed={seed}")
    suite_kwargs = dict(suite_kwargs or {})
    if isinstance(suite, str):
        suite = get_suite(suite, **suite_kwargs)
    if collector_workers < 1 or (collector_workers > 1 and (workers > 1 or not suite.vectorized)):
        raise ValueError(f"collector_workers must be >= 1, and 1 unless workers is 1 and the suite is vectorized, "
                         f"got collector_workers={collector_workers}, workers={workers}, suite "
                         f"{suite.name!r} vectorized={suite.vectorized}")
    if episode_starts not in suite.starts:
        raise ValueError(f"episode_starts must be one of {suite.starts} on suite {suite.name!r}, got {episode_starts!r}")
    chosen = sorted({suite.task(t) for t in tasks} if tasks else suite.tasks, key=lambda t: t.task_id)
    task_names = [t.name for t in chosen] if tasks else None
    root = Path(out)
    meta = _settings(suite, suite_kwargs, chosen, task_names, episodes, demos, noise, seed, episode_starts)
    with lock_directory(root, "dataset directory"):
        return _collect(suite, root, meta, chosen, overwrite, workers, report, progress, collector_workers)


def _missing(root: Path, jobs: list[dict]) -> list[tuple[dict, str]]:
    """The ``(job, part)`` of ``jobs`` not written (yet)."""
    return [(job, part) for job in jobs for part in job["parts"] if not (root / part / job["task"].name).is_dir()]


def _collect(suite: Suite, root: Path, meta: dict, chosen: list[Task], overwrite: bool, workers: int,
             report: bool, progress: bool, collector_workers: int = 1) -> dict:
    """The collection of :func:`collect` in the locked directory ``root``."""
    _prepare(root, meta, overwrite)
    dataset = ExpertDataset(root)
    length = suite.max_episode_steps
    jobs = []
    for task in chosen:
        wanted = {"demos": meta["demos"]} if task.split != "train" else {"episodes": meta["episodes"],
                                                                         "demos": meta["demos"]}
        parts = {p: n for p, n in wanted.items() if not (root / p / task.name).is_dir()}
        if parts:
            jobs.append({"suite": suite, "task": task, "parts": parts, "noise": meta["noise"], "seed": meta["seed"],
                         "episode_starts": meta.get("episode_starts", "task"),
                         "length": length, "root": str(root), "collector_workers": collector_workers,
                         "bytes": {p: part_bytes(n, length, suite.obs_dim, suite.act_dim) for p, n in parts.items()}})
    total = sum(sum(job["parts"].values()) for job in jobs)
    start = time.perf_counter()
    try:
        with tqdm(total=total, unit="episode", desc=f"collect {suite.name}", disable=not (progress and jobs)) as bar:
            steps = _run_jobs(jobs, workers, bar)
    except OSError as e:
        if e.errno != errno.ENOSPC:
            raise
        missing = _missing(root, jobs)
        need = sum(job["bytes"][part] for job, part in missing)
        raise OSError(errno.ENOSPC, f"disk full while collecting into {root} ({e.strerror}); the completed "
                      f"task parts are kept, the {len(missing)} still missing need {need / 2**20:.1f} MB: free "
                      "space (or choose another --out) and run the same command again") from None
    except KeyboardInterrupt:
        n_parts = sum(map(len, (job["parts"] for job in jobs)))
        raise KeyboardInterrupt(f"collection into {root} stopped with {n_parts - len(_missing(root, jobs))} of "
                                f"{n_parts} task parts written (those are kept)") from None
    seconds = time.perf_counter() - start
    if jobs or not (root / "stats.json").is_file():
        write_json(root / "stats.json", compute_stats(dataset))
    if report:
        write_report(dataset, suite)
    return {"steps": steps, "seconds": seconds, "steps_per_s": steps / max(seconds, 1e-9),
            "tasks": [job["task"].name for job in jobs]}


def write_report(dataset: ExpertDataset, suite: Suite) -> dict:
    """Writes ``report.json`` and ``report.md`` into the dataset directory and returns the report.

    Per task: the success rate under the suite's paper criterion and the mean return, of the
    noise-free demos and (training tasks) of the noisy episodes. Tasks with a demo that fails the
    criterion are listed (``failing_demos``) and logged as a warning: adaptation there conditions
    on a failure (meta-IL imitates it), so a low success on them says little about the method.
    """
    rows = []
    for task in dataset.tasks():
        row = {"task_id": task.task_id, "task": task.name, "split": task.split}
        for part in ("demos", "episodes") if task.split == "train" else ("demos",):
            td = getattr(dataset, part)(task)
            success = suite.episode_success(td["next", "reward"], td["next", "success"])
            row[f"{part}_success"] = success.float().mean().item()
            row[f"{part}_return"] = td["return_to_go"][:, 0, 0].mean().item()
        rows.append(row)
    summary = {}
    for split in ("train", "test"):
        for key in ("demos_success", "demos_return", "episodes_success", "episodes_return"):
            values = [r[key] for r in rows if r["split"] == split and key in r]
            if values:
                summary[f"{split}/{key}"] = sum(values) / len(values)
    failing = [r["task"] for r in rows if r["demos_success"] < 1.0]
    if failing:
        log.warning("%s: %d task(s) with a demonstration that fails the success criterion: %s (report.md)",
                    dataset.root, len(failing), ", ".join(failing))
    out = {"settings": {k: v for k, v in dataset.meta.items() if k != "tasks"}, "summary": summary,
           "failing_demos": failing, "tasks": rows}
    write_json(dataset.root / "report.json", out)

    def fmt(row, key):
        return "-" if key not in row else f"{row[key]:.2f}" if key.endswith("success") else f"{row[key]:.1f}"

    m = dataset.meta
    lines = [f"# Expert dataset report: {m['suite']}", "",
             f"{m['episodes']} noisy episodes (noise std {m['noise']}) per training task"
             + (" from any free cell to its goal, " if m.get("episode_starts") == "any" else ", ") +
             f"{m['demos']} demo(s) per task, episode length {m['episode_length']}, seed {m['seed']}, "
             f"suite kwargs {m['suite_kwargs']}. Success: the suite's paper criterion.", "",
             "| summary | value |", "| --- | --- |",
             *(f"| {k} | {v:.2f} |" for k, v in summary.items()), "",
             "Tasks with a demonstration that fails the success criterion: "
             + (", ".join(failing) if failing else "none") + ".", "",
             "| task_id | task | split | demo success | demo return | episode success | episode return |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {r['task_id']} | {r['task']} | {r['split']} | {fmt(r, 'demos_success')} | "
              f"{fmt(r, 'demos_return')} | {fmt(r, 'episodes_success')} | {fmt(r, 'episodes_return')} |"
              for r in rows]
    write_text(dataset.root / "report.md", "\n".join(lines) + "\n")
    return out


def main(argv: Sequence[str] | None = None) -> dict:
    """The command line; returns :func:`collect`'s summary."""
    parser = argparse.ArgumentParser(prog="python -m torchrl_hdt.data.collect", description=__doc__.split("\n")[0])
    parser.add_argument("--suite", required=True, help="registered suite, e.g. metaworld-ml45 or pointmaze")
    parser.add_argument("--episodes", type=int, required=True, help="noisy expert episodes per training task")
    parser.add_argument("--demos", type=int, default=1, help="noise-free demonstrations per task (train and test)")
    parser.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian action noise")
    parser.add_argument("--out", required=True, help="dataset directory")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (tasks in parallel)")
    parser.add_argument("--collector-workers", type=int, default=1,
                        help="processes stepping the episodes of a task part together (TorchRL's MultiSyncCollector)")
    parser.add_argument("--tasks", nargs="+", default=[],
                        help="task names, space- or comma-separated (a b or a,b; default: all)")
    parser.add_argument("--seed", type=int, default=0, help="base seed of every episode's seeds")
    parser.add_argument("--max-episode-steps", type=int, default=None,
                        help="episode length (passed to the suite as max_episode_steps)")
    parser.add_argument("--suite-kwargs", type=json.loads, default={},
                        help='suite constructor kwargs as JSON, e.g. \'{"goal_observable": false}\'')
    parser.add_argument("--overwrite", action="store_true", help="discard an existing dataset in --out")
    parser.add_argument("--report", action="store_true", help="write report.md and report.json")
    parser.add_argument("--episode-starts", default="task",
                        help="where the noisy episodes start: task (the task's start) or, on PointMaze, any "
                             "(a free cell per episode)")
    args = parser.parse_args(argv)
    suite_kwargs = dict(args.suite_kwargs)
    if args.max_episode_steps is not None:
        suite_kwargs["max_episode_steps"] = args.max_episode_steps
    summary = collect(args.suite, args.out, args.episodes, args.demos, args.noise, args.workers,
                      tasks=task_names(args.tasks) or None, seed=args.seed,
                      suite_kwargs=suite_kwargs, overwrite=args.overwrite, report=args.report,
                      collector_workers=args.collector_workers, episode_starts=args.episode_starts)
    print(f"collected {summary['steps']} steps of {len(summary['tasks'])} task(s) in "
          f"{summary['seconds']:.1f} s ({summary['steps_per_s']:.0f} steps/s); "
          f"dataset: {ExpertDataset(args.out)}")
    return summary


if __name__ == "__main__":
    try:
        main()
    except (ValueError, OSError) as err:  # a bad setting, a full disk: the message, not a traceback
        raise SystemExit(f"error: {err}")
    except KeyboardInterrupt as err:
        raise SystemExit(f"interrupted: {err or 'collection stopped'}; the same command resumes")
