"""Does a task's representation carry its goal? A ridge-regression probe, fit on some tasks and
scored on others.

HDT's hypernetwork must write, from a demonstration without actions, adapters that take the DT to
the demonstrated task's goal. Where the goal is in no observation (goal-hidden PointMaze) the
adapters are the only place it can be. :func:`goal_probe` measures how much of it they carry: a
linear map from each task's features (its generated adapter weights, flattened; or, as the
reference for what the hypernetwork was given, its demonstration's last observation) to its goal,
fit on the training tasks and scored, in the goal's own units (PointMaze: maze cells), on

* the training tasks themselves, each predicted by the probe fit on the others (leave-one-out:
  new goals, the training tasks' start cells), and
* every held-out group (validation, test: tasks no offline stage saw),

beside ``chance``, the error of predicting every task the training tasks' mean goal. A
representation that carries the goal for tasks like the training ones but not for held-out ones
has learnt the training tasks, not the map from a demonstration to its goal.
"""
from __future__ import annotations

import torch

__all__ = ["goal_probe", "ridge_fit"]

#: ridge penalties tried (features centred, scaled to unit mean squared norm); the one with the least leave-one-out error wins
ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)


def ridge_fit(x: torch.Tensor, y: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Ridge regression with an unpenalised intercept, ``x [n, d]`` to ``y [n, k]``, in its dual form:
    ``(dual weights [n, k], leave-one-out predictions [n, k])``, exact, for any ``d``.

    Examples:
        >>> x = torch.randn(30, 5, dtype=torch.float64)
        >>> y = x @ torch.randn(5, 2, dtype=torch.float64)
        >>> _, loo = ridge_fit(x, y, 1e-6)
        >>> bool(torch.allclose(loo, y, atol=1e-4))  # a linear target is predicted from the others
        True
    """
    n = x.shape[0]
    mean = y.mean(0, keepdim=True)  # the intercept: centred targets, a centred kernel
    centre = torch.eye(n, dtype=x.dtype) - 1.0 / n
    kernel = centre @ (x @ x.T) @ centre
    hat_inv = torch.linalg.inv(kernel + alpha * torch.eye(n, dtype=x.dtype))
    dual = hat_inv @ (y - mean)
    hat = kernel @ hat_inv + 1.0 / n  # predictions = hat @ y (the mean included)
    fitted = hat @ y
    loo = y - (y - fitted) / (1.0 - hat.diagonal()).clamp_min(1e-9).unsqueeze(-1)
    return dual, loo


def goal_probe(features: dict[str, torch.Tensor], goals: dict[str, torch.Tensor], fit: list[str],
               held_out: dict[str, list[str]]) -> dict:
    """How well a linear probe reads each task's goal from its features.

    Args:
        features: ``{task: [d]}``, e.g. :func:`~torchrl_hdt.train.figures.generated_adapters`.
        goals: ``{task: [k]}`` (PointMaze: the goal cell).
        fit: the tasks the probe is fit on (the training tasks, at least 3).
        held_out: ``{group: tasks}`` scored with the probe fit on ``fit`` (e.g. ``validation``,
            ``test``); no task of ``fit`` may be among them.

    Returns:
        ``{"alpha", "train_loo", <group>..., "chance": {"train_loo", <group>...}}``: the mean
        Euclidean error of the predicted goals per group (``train_loo``: each training task
        predicted by the probe fit on the others), and that of the training tasks' mean goal.

    Examples:
        >>> g = {f"t{i}": torch.tensor([i % 5, i // 5], dtype=torch.float64) for i in range(25)}
        >>> f = {t: torch.cat([v, torch.randn(50, dtype=torch.float64) * 0.01]) for t, v in g.items()}
        >>> out = goal_probe(f, g, [f"t{i}" for i in range(20)], {"test": [f"t{i}" for i in range(20, 25)]})
        >>> out["test"] < 0.1 < out["chance"]["test"]  # the features hold the goal: read, not guessed
        True
    """
    fit = list(fit)
    if len(fit) < 3:
        raise ValueError(f"a goal probe needs at least 3 tasks to fit on, got {len(fit)}")
    held = {t for ts in held_out.values() for t in ts}
    missing = sorted({*fit, *held} - (features.keys() & goals.keys()))
    if missing:
        raise ValueError(f"no features or goal for tasks {missing}")
    overlap = sorted(set(fit) & held)
    if overlap:
        raise ValueError(f"tasks {overlap} are both fit on and held out")
    x = torch.stack([features[t].double() for t in fit])
    if not torch.isfinite(x).all():
        raise ValueError("the features hold NaN or inf")
    # centred, one scale for every feature (a per-feature one would blow near-constant weights up
    # to the size of the informative ones)
    loc = x.mean(0)
    scale = (x - loc).pow(2).sum(-1).mean().sqrt().clamp_min(1e-12)
    x = (x - loc) / scale
    y = torch.stack([goals[t].double() for t in fit])

    def error(pred: torch.Tensor, target: torch.Tensor) -> float:
        return round(float((pred - target).norm(dim=-1).mean()), 3)

    fits = {a: ridge_fit(x, y, a) for a in ALPHAS}
    alpha = min(ALPHAS, key=lambda a: error(fits[a][1], y))  # chosen on the training tasks only
    dual, loo = fits[alpha]
    out, chance = {"alpha": alpha, "train_loo": error(loo, y)}, {"train_loo": error(_loo_mean(y), y)}
    for group, tasks in held_out.items():
        if not tasks:
            continue
        xs = (torch.stack([features[t].double() for t in tasks]) - loc) / scale
        target = torch.stack([goals[t].double() for t in tasks])
        out[group] = error(xs @ x.T @ dual + y.mean(0), target)  # x is centred: its kernel is ridge_fit's
        chance[group] = error(y.mean(0).expand_as(target), target)
    out["chance"] = chance
    return out


def _loo_mean(y: torch.Tensor) -> torch.Tensor:
    """Each row predicted by the mean of the others."""
    n = y.shape[0]
    return (y.sum(0, keepdim=True) - y) / (n - 1)
