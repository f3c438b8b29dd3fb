"""The reproduction's figures: what a person would rather look at than read.

* :func:`plot_curves`: success of the collected episodes against online episodes, one line per
  method (paper Fig. 3 c), or meta-IL greedy success against adapter updates (Fig. 3 b);
* :func:`plot_per_task`: per-task success after meta-LfO, one bar per method;
* :func:`plot_online_returns`: per task, meta-LfO's returns against online episodes (the greedy
  episodes' and the collected ones'), one colour per method: whether the updates help or hurt;
* :func:`generated_adapters` and :func:`plot_tsne`: the hypernetwork's generated adapter weights of
  every task embedded with t-SNE (the appendix figure), coloured by split;
* :func:`plot_key_frames`: the environment visualisation, key frames of each method's episode on a
  few test tasks (e.g. HDT vs HDT-Rand after meta-LfO), from the frames
  :func:`~torchrl_hdt.record.videos.record_episodes` returns (the runner keeps them as
  ``frames-after.pt`` beside each ``result.json`` when asked for videos; :func:`stored_key_frames`
  reads them back), e.g. ``plot_key_frames({"HDT": stored_key_frames(hdt_dir, tasks), "HDT-Rand":
  stored_key_frames(rand_dir, tasks)}, "env.png")``.

Every function writes a PNG and returns its path; matplotlib runs headless (Agg).
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_hdt.device import module_device
from torchrl_hdt.train.runner import TaskResult

__all__ = ["plot_curves", "plot_per_task", "plot_online_returns", "generated_adapters", "plot_tsne", "stored_key_frames", "plot_key_frames"]


def _figure(size=(7, 4.5), *grid, **kwargs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, *plt.subplots(*grid, figsize=size, **kwargs)


def _save(plt, fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _mean_points(points: Iterable[tuple]) -> tuple[list, list]:
    """``(xs, mean y at each x)`` of ``(x, y)`` points, ``None`` ys left out."""
    by_x = defaultdict(list)
    for x, y in points:
        if y is not None:
            by_x[x].append(y)
    xs = sorted(by_x)
    return xs, [float(np.mean(by_x[x])) for x in xs]


def plot_curves(curves: dict[str, Sequence[TaskResult]], path: str | Path, title: str,
                xlabel: str = "online episodes per task",
                ylabel: str = "success rate of the collected episodes") -> Path:
    """One line per method: the mean (over tasks and seeds) of the results' ``curve`` s — meta-LfO's
    success of the collected episodes against online episodes (the defaults), or meta-IL's greedy
    success against updates."""
    plt, fig, ax = _figure()
    for label, results in curves.items():
        xs, ys = _mean_points(p for r in results for p in r.curve)
        if xs:
            ax.plot(xs, ys, marker="o", ms=3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(plt, fig, path)


def plot_per_task(tables: dict[str, list[dict]], path: str | Path, title: str, key: str = "after") -> Path:
    """Grouped bars: per task, one bar per method (``key`` of :func:`~torchrl_hdt.train.tables.per_task`)."""
    tasks = list(dict.fromkeys(r["task"] for rows in tables.values() for r in rows))
    plt, fig, ax = _figure((max(7, 0.9 * len(tasks) + 2), 4.5))
    width = 0.8 / max(1, len(tables))
    for i, (label, rows) in enumerate(tables.items()):
        values = {r["task"]: r[key] for r in rows}
        ax.bar(np.arange(len(tasks)) + i * width, [values.get(t, 0.0) for t in tasks], width, label=label)
    ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, tasks, rotation=40, ha="right", fontsize=8)
    ax.set_ylabel("greedy success after meta-LfO")
    ax.set_ylim(0, 1.05)
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    return _save(plt, fig, path)


def plot_online_returns(results: dict[str, Sequence[TaskResult]], path: str | Path, title: str) -> Path:
    """One panel per task, one colour per method (means over seeds): the greedy episodes' mean
    return (solid) and the collected episodes' (dashed) against online episodes, from the results'
    ``online`` histories, and the greedy evaluation's mean return before (x = 0) and after
    adaptation (squares).

    Examples:
        >>> import tempfile
        >>> r = TaskResult("reach", 0, "meta-lfo", 0.1, 0.3, 100.0, 180.0,
        ...                online=[{"episodes": 10, "return": 90.0, "greedy_return": 120.0},
        ...                        {"episodes": 20, "return": 95.0, "greedy_return": 150.0}])
        >>> plot_online_returns({"HDT": [r]}, tempfile.mkdtemp() + "/returns.png", "meta-LfO").name
        'returns.png'
    """
    tasks = list(dict.fromkeys(r.task for rs in results.values() for r in rs if r.online))
    if not tasks:
        raise ValueError("no result has an online history (meta-LfO results written before it was kept)")
    cols = min(5, len(tasks))
    rows = -(-len(tasks) // cols)
    plt, fig, axes = _figure((3.2 * cols, 2.6 * rows + 0.6), rows, cols, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, task in zip(axes.flat, tasks):
        for i, (label, rs) in enumerate(results.items()):
            rs = [r for r in rs if r.task == task and r.online]
            if not rs:
                continue
            colour = colours[i % len(colours)]
            xs, ys = _mean_points((p["episodes"], p.get("greedy_return")) for r in rs for p in r.online)
            if xs:
                ax.plot(xs, ys, color=colour, marker="o", ms=2, label=f"{label} greedy")
            xs, ys = _mean_points((p["episodes"], p.get("return")) for r in rs for p in r.online)
            ax.plot(xs, ys, color=colour, ls="--", lw=1, label=f"{label} collected")
            end = max(p["episodes"] for r in rs for p in r.online)
            ax.plot([0, end], [np.mean([r.before_return for r in rs]), np.mean([r.after_return for r in rs])],
                    color=colour, marker="s", ls="none", ms=5)
        ax.set_title(task, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    axes.flat[0].legend(loc="best", fontsize=6)
    fig.supxlabel("online episodes per task (squares: greedy evaluation before / after)", fontsize=8)
    fig.supylabel("mean episode return", fontsize=8)
    fig.suptitle(title, fontsize=9)
    return _save(plt, fig, path)


@torch.no_grad()
def generated_adapters(hypernet: torch.nn.Module, demos: dict[str, TensorDictBase]) -> dict[str, torch.Tensor]:
    """Every task's generated adapter weights, flattened: ``{task: [n_weights]}``.

    Args:
        hypernet: a trained hypernetwork.
        demos: ``{task name: one demonstration [H]}`` (only observations, returns-to-go and
            timesteps are read).
    """
    out, device = {}, module_device(hypernet)
    for name, demo in demos.items():
        demo = demo.to(device)
        obs = demo["observation"].float()[None]
        timestep = demo["timestep"][None] if "timestep" in demo.keys() else torch.arange(obs.shape[1], device=device)[None]
        weights = hypernet(obs, demo["return_to_go"].float()[None], timestep)
        out[name] = torch.cat([w.reshape(-1) for w in weights]).float().cpu()
    return out


def plot_tsne(weights: dict[str, torch.Tensor], splits: dict[str, str], path: str | Path, title: str,
              seed: int = 0) -> tuple[Path, dict]:
    """t-SNE of the generated adapter weights, one point per task coloured by split.

    Returns the path and a summary: the mean pairwise distance between tasks' weights relative to
    their mean norm (``spread``: 0 means the hypernetwork writes the same adapters for every task).
    """
    from sklearn.manifold import TSNE

    names = list(weights)
    x = torch.stack([weights[n] for n in names]).numpy()
    distances = np.linalg.norm(x[:, None] - x[None], axis=-1)
    norm = float(np.linalg.norm(x, axis=-1).mean())
    spread = float(distances[np.triu_indices(len(names), 1)].mean() / max(norm, 1e-12)) if len(names) > 1 else 0.0
    perplexity = float(min(30, max(2, len(names) - 1) / 3))
    embedded = TSNE(2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(x)
    plt, fig, ax = _figure((6.5, 5.5))
    for split, colour in (("train", "tab:blue"), ("validation", "tab:orange"), ("test", "tab:red"),
                          ("new-starts", "tab:green")):
        idx = [i for i, n in enumerate(names) if splits.get(n) == split]
        if idx:
            ax.scatter(embedded[idx, 0], embedded[idx, 1], c=colour, label=f"{split} ({len(idx)})", s=28)
            if split != "train":
                for i in idx:
                    ax.annotate(names[i], embedded[i], fontsize=6)
    ax.set_title(f"{title}\nrelative spread of the weights: {spread:.3f}")
    ax.legend(loc="best", fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    return _save(plt, fig, path), {"spread": round(spread, 4), "tasks": len(names)}


def stored_key_frames(out_dir: str | Path, tasks: Sequence[str], seed: int = 0, when: str = "after",
                      episode: int = 0) -> dict[str, torch.Tensor]:
    """``{task: [n, H, W, 3]}``: the key frames :func:`~torchrl_hdt.train.runner.run_adaptation`
    (``videos >= 1``) kept for one recorded episode of each task in ``out_dir``."""
    if when not in ("before", "after"):
        raise ValueError(f"when must be 'before' or 'after', got {when!r}")
    out = {}
    for task in tasks:
        path = Path(out_dir) / task / f"seed{seed}" / f"frames-{when}.pt"
        if not path.is_file():
            raise FileNotFoundError(f"no key frames at {path}: run run_adaptation(..., videos=1) for {task} seed {seed}")
        out[task] = torch.load(path, weights_only=True)[episode]
    return out


def plot_key_frames(frames: dict[str, dict[str, torch.Tensor]], path: str | Path, title: str = "") -> Path:
    """One row per (task, method), one column per key frame: ``frames[method][task]`` is a uint8
    ``[n, H, W, 3]`` tensor (e.g. :func:`~torchrl_hdt.record.videos.key_frames` of one episode);
    every method must show the same tasks with the same number of frames.

    Examples:
        >>> import tempfile
        >>> tiny = {m: {t: torch.randint(0, 255, (3, 8, 8, 3), dtype=torch.uint8) for t in ("a", "b")}
        ...         for m in ("HDT", "HDT-Rand")}
        >>> plot_key_frames(tiny, Path(tempfile.mkdtemp()) / "frames.png").stat().st_size > 0
        True
    """
    if not frames or not all(frames.values()):
        raise ValueError("frames must map at least one method to {task: frames}")
    methods = list(frames)
    tasks = list(frames[methods[0]])
    n = None
    for m in methods:
        if list(frames[m]) != tasks:
            raise ValueError(f"every method must show the tasks {tasks}; {m!r} shows {list(frames[m])}")
        for t, f in frames[m].items():
            if f.dim() != 4 or f.shape[-1] not in (1, 3) or (n is not None and f.shape[0] != n):
                raise ValueError(f"frames[{m!r}][{t!r}] must be [n, H, W, 3] with the same n everywhere, "
                                 f"got shape {list(f.shape)}")
            n = f.shape[0]
    rows = [(t, m) for t in tasks for m in methods]
    plt, fig, axes = _figure((1.6 * n + 1.2, 1.6 * len(rows) + 0.4), len(rows), n, squeeze=False)
    for r, (t, m) in enumerate(rows):
        for c in range(n):
            ax = axes[r][c]
            ax.imshow(frames[m][t][c].cpu().numpy())
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(f"{t}\n{m}", fontsize=8)
            if r == 0:
                ax.set_title(f"frame {c + 1}/{n}", fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(plt, fig, path)
