"""The result table of the examples: printed, as ``results.json``, and as a plot."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from torchrl_hdt.io import write_json

__all__ = ["print_table", "save_results", "save_plot", "task_rows"]


def task_rows(results) -> list[dict]:
    """The examples' rows from :func:`~torchrl_hdt.train.runner.run_adaptation`'s results: per
    task the mean success before / after over seeds, data efficiency, and every seed's result."""
    from torchrl_hdt.train.evaluate import data_efficiency

    by_task: dict[str, list] = {}
    for r in results:
        by_task.setdefault(r.task, []).append(r)
    return [{"task": task, "before": sum(r.before for r in rs) / len(rs), "after": sum(r.after for r in rs) / len(rs),
             "episodes_to_first_success": data_efficiency([r.first_success for r in rs]),
             "seeds": [r.to_dict() for r in rs]} for task, rs in by_task.items()]


def _fmt(v) -> str:
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def print_table(rows: Sequence[dict], title: str, columns: Sequence[tuple[str, str]] = (
        ("task", "task"), ("before", "success before"), ("after", "success after"),
        ("episodes_to_first_success", "episodes to 1st success"))) -> str:
    """Prints (and returns) one line per task plus the mean of the numeric columns."""
    widths = [max(len(h), 18 if k == "task" else 8) for k, h in columns]
    lines = [title, "  ".join(h.rjust(w) if i else h.ljust(w) for i, ((_, h), w) in enumerate(zip(columns, widths)))]
    lines.append("-" * len(lines[-1]))
    for r in rows:
        lines.append("  ".join(_fmt(r[k]).rjust(w) if i else _fmt(r[k]).ljust(w)
                               for i, ((k, _), w) in enumerate(zip(columns, widths))))
    means = []
    for i, ((k, _), w) in enumerate(zip(columns, widths)):
        values = [r[k] for r in rows if isinstance(r[k], (int, float)) and not isinstance(r[k], bool)]
        cell = "mean" if i == 0 else (_fmt(sum(values) / len(values)) if values and k != "task" else "")
        means.append(cell.rjust(w) if i else cell.ljust(w))
    lines.append("-" * len(lines[1]))
    lines.append("  ".join(means))
    text = "\n".join(lines)
    print(text)
    return text


def save_results(path: str | Path, rows: Sequence[dict], meta: dict) -> None:
    """``{"meta": ..., "tasks": rows, "mean": {...}}`` written atomically."""
    mean = {}
    for k in ("before", "after"):
        values = [r[k] for r in rows if isinstance(r.get(k), (int, float))]
        if values:
            mean[k] = sum(values) / len(values)
    write_json(path, json.loads(json.dumps({"meta": meta, "tasks": list(rows), "mean": mean}, default=str)))


def save_plot(path: str | Path, rows: Sequence[dict], title: str) -> None:
    """Success rate of the online (ε-greedy) episodes against online episodes, per task and mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    curves = []
    for r in rows:
        for s in r["seeds"]:
            xs, ys = zip(*s["curve"]) if s.get("curve") else ((), ())
            if xs:
                ax.plot(xs, ys, alpha=0.35, lw=1)
                curves.append((xs, ys))
    if curves:
        n = min(len(c[0]) for c in curves)
        mean = [sum(c[1][i] for c in curves) / len(curves) for i in range(n)]
        ax.plot(curves[0][0][:n], mean, color="k", lw=2.5, label="mean over tasks")
        before = [r["before"] for r in rows]
        after = [r["after"] for r in rows]
        ax.axhline(sum(before) / len(before), color="tab:red", ls="--", label="greedy, before fine-tuning")
        ax.axhline(sum(after) / len(after), color="tab:green", ls="--", label="greedy, after meta-LfO")
        ax.legend(loc="best")
    ax.set_xlabel("online episodes")
    ax.set_ylabel("success rate of the collected episodes")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
