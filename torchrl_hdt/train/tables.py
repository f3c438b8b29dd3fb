"""The reproduction's tables: per-(task, seed) results reduced to the paper's rows, as JSON rows and
Markdown.

A row is one (suite, observation, scale, method, meta-LfO rule): ``train`` (the pre-trained model
on training tasks, no fine-tuning), ``no_ft`` / ``meta_il`` / ``meta_lfo`` on the reported split
(means over tasks and seeds; ``*_std``: standard deviation over seeds of the task means, or,
where the results come from several offline models (``offline_seeds``: the seeds of their expert
data and offline training), over the models of each model's mean: the spread a comparison of
methods must exceed),
``data_efficiency`` (per task the paper's mean of the two smallest episodes-until-first-success
over seeds, then the mean over the tasks where some seed succeeded; ``data_efficiency_paper``:
the same with episodes counted per 20-episode iteration, the paper's convention), fine-tuned
parameters and their percentage of the DT.

Examples:
    >>> from torchrl_hdt.train.runner import TaskResult
    >>> lfo = [TaskResult("a", s, "meta-lfo", 0.0, a, first_success=f)
    ...        for s, a, f in ((0, 1.0, 3), (1, 0.5, 30))]
    >>> row = summarize_row({"meta-lfo": lfo})
    >>> row["meta_lfo"], row["meta_lfo_std"], row["data_efficiency"], row["data_efficiency_paper"]
    (0.75, 0.25, 16.5, 30.0)
    >>> two_models = [TaskResult("a", s, "meta-il", 0.0, a, offline_seed=m)
    ...               for m, s, a in ((0, 0, 1.0), (0, 1, 0.8), (1, 0, 0.4), (1, 1, 0.2))]
    >>> row = summarize_row({"meta-il": two_models})
    >>> row["meta_il"], row["meta_il_std"], row["seeds"], row["offline_seeds"]
    (0.6, 0.3, [0, 1], [0, 1])
"""
from __future__ import annotations

import math
from collections import defaultdict
from typing import Sequence

import numpy as np

from torchrl_hdt.train.evaluate import data_efficiency
from torchrl_hdt.train.runner import TaskResult

__all__ = ["ROW_KEYS", "summarize_row", "per_task", "markdown_table", "markdown_per_task"]

#: the keys of every row (``--summary --json``)
ROW_KEYS = ("suite", "observation", "scale", "method", "rule", "split", "train", "no_ft", "no_ft_std",
            "meta_il", "meta_il_std", "meta_lfo", "meta_lfo_std", "data_efficiency",
            "data_efficiency_paper", "tasks_without_success", "seeds", "offline_seeds", "finetuned",
            "finetuned_percent")
PAPER_ITERATION = 20  # episodes per meta-LfO iteration in the paper


def _mean_std(results: Sequence[TaskResult], attr: str) -> tuple[float | None, float | None]:
    """Mean over tasks and seeds, and the std over seeds of the per-seed task means, or over
    offline models of the per-model means where the results come from several (``None`` over a
    single seed: there is no spread to report)."""
    if not results:
        return None, None
    across_models = len({r.offline_seed for r in results}) > 1
    groups = defaultdict(list)
    for r in results:
        groups[r.offline_seed if across_models else r.seed].append(getattr(r, attr))
    means = [float(np.mean(v)) for v in groups.values()]
    std = round(float(np.std(means)), 4) if len(means) > 1 else None
    return round(float(np.mean([getattr(r, attr) for r in results])), 4), std


def _efficiency(results: Sequence[TaskResult], per: int | None = None) -> tuple[float | None, int]:
    by_task = defaultdict(list)
    for r in results:
        first = r.first_success
        if first is not None and per:
            first = math.ceil(first / per) * per
        by_task[r.task].append(first)
    values = [data_efficiency(v) for v in by_task.values()]
    found = [v for v in values if v != "x"]
    return (round(float(np.mean(found)), 2) if found else None), len(values) - len(found)


def summarize_row(results: dict[str, Sequence[TaskResult]], **labels) -> dict:
    """One table row from ``{"no-ft-train": [...], "meta-il": [...], "meta-lfo": [...]}`` (any of
    them may be missing); ``labels`` (suite, method, ...) are copied into the row."""
    row = {k: None for k in ROW_KEYS}
    row.update(labels)
    row["train"] = _mean_std(results.get("no-ft-train", []), "after")[0]
    # no-FT: the "before" of the setting with the most (task, seed) results (meta-LfO on a tie)
    test = max((results.get(k) or [] for k in ("meta-lfo", "meta-il", "no-ft")), key=len)
    row["no_ft"], row["no_ft_std"] = _mean_std(test, "before")
    row["meta_il"], row["meta_il_std"] = _mean_std(results.get("meta-il", []), "after")
    lfo = results.get("meta-lfo", [])
    row["meta_lfo"], row["meta_lfo_std"] = _mean_std(lfo, "after")
    if lfo:
        row["data_efficiency"], row["tasks_without_success"] = _efficiency(lfo)
        row["data_efficiency_paper"] = _efficiency(lfo, PAPER_ITERATION)[0]
    row["seeds"] = sorted({r.seed for key in ("meta-il", "meta-lfo", "no-ft") for r in results.get(key, [])}) or None
    row["offline_seeds"] = sorted({r.offline_seed for rs in results.values() for r in rs}) or None
    return row


def per_task(results: Sequence[TaskResult]) -> list[dict]:
    """Per task: mean success before and after over seeds, and data efficiency (paper Table 2)."""
    by_task = defaultdict(list)
    for r in results:
        by_task[r.task].append(r)
    rows = []
    for task, rs in by_task.items():
        rows.append({"task": task, "before": round(float(np.mean([r.before for r in rs])), 4),
                     "after": round(float(np.mean([r.after for r in rs])), 4),
                     "after_std": round(float(np.std([r.after for r in rs])), 4),
                     "data_efficiency": data_efficiency([r.first_success for r in rs]),
                     "seeds": len(rs)})
    return rows


def _cell(mean, std=None) -> str:
    if mean is None:
        return "-"
    return f"{mean:.2f} ± {std:.2f}" if std is not None else f"{mean:.2f}"


def markdown_table(rows: Sequence[dict]) -> str:
    """The paper's Table 1 layout, one line per row (the columns name the rows' split: "Test" or
    "Validation"), with the adaptation seeds of each row's results (a column over one seed has
    no ± ) and, where a row pools several offline models, their seeds (its ± is then over the
    models)."""
    split = (rows[0]["split"] or "test").capitalize() if rows else "Test"
    lines = [f"| method | meta-LfO rule | adaptation seeds | Train | {split} no-FT | {split} meta-IL (1 shot) | "
             f"{split} meta-LfO | data efficiency (episodes / paper) | fine-tuned params (% of DT) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        eff = "-" if r["data_efficiency"] is None else f"{r['data_efficiency']:.1f} / {r['data_efficiency_paper']:.0f}"
        if r.get("tasks_without_success"):
            eff += f" ({r['tasks_without_success']} tasks x)"
        params = "-" if r["finetuned"] is None else f"{r['finetuned']:,} ({r['finetuned_percent']:.2f}%)"
        seeds = ", ".join(str(x) for x in r.get("seeds") or []) or "-"
        if len(r.get("offline_seeds") or []) > 1:
            seeds += f" x offline {', '.join(str(x) for x in r['offline_seeds'])} (± over models)"
        lines.append(f"| {r['method']} | {r['rule'] or '-'} | {seeds} | {_cell(r['train'])} | "
                     f"{_cell(r['no_ft'], r['no_ft_std'])} | {_cell(r['meta_il'], r['meta_il_std'])} | "
                     f"{_cell(r['meta_lfo'], r['meta_lfo_std'])} | {eff} | {params} |")
    return "\n".join(lines)


def markdown_per_task(tables: dict[str, list[dict]]) -> str:
    """Per-task meta-LfO success after adaptation (and data efficiency), one column per method."""
    methods = list(tables)
    tasks = list(dict.fromkeys(r["task"] for rows in tables.values() for r in rows))
    lines = ["| task | " + " | ".join(methods) + " |", "| --- |" + " --- |" * len(methods)]
    for task in tasks:
        cells = []
        for m in methods:
            r = next((r for r in tables[m] if r["task"] == task), None)
            cells.append("-" if r is None else f"{r['before']:.2f} → {r['after']:.2f} ({r['data_efficiency']})")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
