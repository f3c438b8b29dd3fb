"""The evaluation protocol: which tasks train, tune and report, which seed every episode gets, and
which settings name a trained model.

* :func:`task_splits`: three kinds of tasks. **train** (pre-training and hypernetwork training),
  **validation** (carved from the suite's training tasks, held out of both offline stages: the
  only place adaptation settings are chosen) and **test** (the paper's unseen tasks, run once with
  the chosen settings); and, where a suite has them, **new-starts** (PointMaze's held-out tasks
  from start cells in neither of the paper's splits: a second validation split, for the shift in
  start cells the carved one cannot show).
* :func:`episode_seeds`: every episode's env seed is a pure function of (run seed, task, stage,
  iteration, env index), so no two episodes of a run share a seed and evaluation episodes never
  start where an online (training) episode did.
* :func:`settings_key`: eight hex digits naming what made a checkpoint (model spec, offline
  settings, the dataset's settings, the training tasks): a changed setting trains anew in its own
  directory instead of silently reusing models made with other settings.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, is_dataclass
from typing import Any

import numpy as np

from torchrl_hdt.envs.suite import Suite, Task

__all__ = ["SPLITS", "task_splits", "validation_size", "evenly_spaced", "episode_seeds", "settings_key", "STAGES"]

SPLITS = ("train", "validation", "test", "new-starts")
#: the stages whose episodes get seeds (their index enters every seed: new ones go at the end)
STAGES = ("eval-before", "online", "eval-after", "eval-train", "eval-curve", "explore")


def validation_size(n_train: int) -> int:
    """The default validation split: a fifth of the training tasks (PointMaze 10 of 50, ML45 9 of
    45), at least one where there are two or more.

    Examples:
        >>> validation_size(50), validation_size(45), validation_size(2), validation_size(1)
        (10, 9, 1, 0)
    """
    return min(max(1, n_train // 5), n_train - 1) if n_train > 1 else 0


def evenly_spaced(items: list, n: int) -> list:
    """``n`` of ``items`` spread evenly over them, in order (all of them where ``n`` is 0 or more
    than there are).

    Examples:
        >>> evenly_spaced(list(range(10)), 3), evenly_spaced([1, 2], 0)
        ([0, 3, 6], [1, 2])
    """
    if n <= 0 or n >= len(items):
        return list(items)
    return [items[i * len(items) // n] for i in range(n)]


def task_splits(suite: Suite, n_validation: int | None = None, seed: int = 0,
                n_train: int = 0, validation_set: str = "") -> dict[str, list[Task]]:
    """``{"train": [...], "validation": [...], "test": [...], "new-starts": [...]}``: the
    validation tasks are drawn (seeded, without replacement) from the suite's training tasks and
    removed from "train"; "new-starts" are the suite's own (none but PointMaze's).

    Args:
        suite: the task suite.
        n_validation: how many training tasks to hold out (``None`` or negative, e.g.
            ``PipelineConfig.data.validation_tasks``' -1: :func:`validation_size`).
        seed: the draw's seed (the split is a pure function of the suite's task table and it).
        n_train: keep only this many training tasks, spread evenly over the rest (0: all of them;
            ``PipelineConfig.data.offline_tasks``, the paper's "HDT-small-train" ablation); the ones
            left out are in no split.
        validation_set: instead of the draw, these training tasks: a name of
            ``suite.validation_sets`` or comma-separated task names ("": the draw). ``n_validation``
            must then be negative or their number.

    Examples:
        >>> from torchrl_hdt.envs.suite import get_suite
        >>> splits = task_splits(get_suite("pointmaze"))
        >>> {k: len(v) for k, v in splits.items()}
        {'train': 40, 'validation': 10, 'test': 10, 'new-starts': 10}
        >>> set(splits["train"]).isdisjoint(splits["validation"])
        True
        >>> [t.name for t in task_splits(get_suite("pointmaze"), validation_set="s3_3-g1_1")["validation"]]
        ['s3_3-g1_1']
    """
    train, test = suite.tasks_in("train"), suite.tasks_in("test")
    if validation_set:
        held = _named_validation(suite, train, validation_set)
        if n_validation is not None and n_validation >= 0 and n_validation != len(held):
            raise ValueError(f"n_validation={n_validation} but validation_set {validation_set!r} names {len(held)} "
                             f"tasks: leave n_validation at -1")
    else:
        n = validation_size(len(train)) if n_validation is None or n_validation < 0 else int(n_validation)
        if not 0 <= n < len(train):
            raise ValueError(f"n_validation must be in [0, {len(train)}) (the suite's training tasks), got {n}")
        held = set(np.random.default_rng([seed, 0x5A11D]).choice(len(train), size=n, replace=False).tolist())
    if n_train < 0:
        raise ValueError(f"n_train must be >= 0 (0: every training task), got {n_train}")
    return {"train": evenly_spaced([t for i, t in enumerate(train) if i not in held], n_train),
            "validation": [t for i, t in enumerate(train) if i in held], "test": test,
            "new-starts": suite.tasks_in("new-starts")}


def _named_validation(suite: Suite, train: list[Task], validation_set: str) -> set[int]:
    """The indices into ``train`` of a named (or listed) validation split, every name checked."""
    names = suite.validation_sets.get(validation_set) or tuple(n for n in validation_set.split(",") if n)
    index = {t.name: i for i, t in enumerate(train)}
    unknown = [n for n in names if n not in index]
    if unknown or len(set(names)) != len(names) or len(names) >= len(train):
        named = f"; named sets: {', '.join(suite.validation_sets)}" if suite.validation_sets else ""
        raise ValueError(f"validation_set {validation_set!r} must name distinct training tasks of {suite.name!r}, "
                         f"fewer than all {len(train)} (not training tasks: {unknown}){named}")
    return {index[n] for n in names}


def episode_seeds(seed: int, task_id: int, stage: str, iteration: int, n_envs: int) -> list[int]:
    """The env seeds of the ``n_envs`` episodes of one batch: distinct for every (run seed, task,
    stage, iteration, env index), so no two episodes of a run start alike.

    Examples:
        >>> a = episode_seeds(0, 55, "online", 0, 10)
        >>> b = episode_seeds(1, 55, "online", 0, 10)  # the next adaptation seed
        >>> len(set(a) | set(b)) == 20 and a == episode_seeds(0, 55, "online", 0, 10)
        True
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; one of {STAGES}")
    if seed < 0 or iteration < 0:
        raise ValueError(f"seed and iteration must be >= 0, got {seed}, {iteration}")
    state = np.random.SeedSequence([seed, task_id, STAGES.index(stage), iteration]).generate_state(
        n_envs, dtype=np.uint64)
    return [int(s >> np.uint64(2)) for s in state]  # < 2**62: fits every env's seed argument


def _plain(value: Any) -> Any:
    if isinstance(value, Task):
        return value.name
    if is_dataclass(value) and not isinstance(value, type):
        return {"_class": type(value).__name__, **{k: _plain(v) for k, v in asdict(value).items()}}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def settings_key(*parts: Any) -> str:
    """Eight hex digits naming ``parts`` (dataclasses, dicts, lists, tasks, plain values).

    Examples:
        >>> settings_key({"lr": 1e-3}) == settings_key({"lr": 1e-3}) != settings_key({"lr": 1e-4})
        True
    """
    text = json.dumps(_plain(list(parts)), sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:8]
