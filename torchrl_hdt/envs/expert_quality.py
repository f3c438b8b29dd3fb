"""How good are a suite's scripted experts? Per-task success rate, return and success steps.

Works for any :class:`~torchrl_hdt.envs.suite.Suite`: it only uses ``make_env``, ``make_expert``,
``env.rollout`` and ``episode_success``.

Run as a script to print a markdown table (``--processes`` spreads the tasks over CPU cores)::

    python -m torchrl_hdt.envs.expert_quality --suite metaworld-ml45 --episodes 5 --noise 0.0 --processes 2

Examples:
    >>> from torchrl_hdt.envs.suite import get_suite
    >>> from torchrl_hdt.envs.expert_quality import expert_quality
    >>> suite = get_suite("metaworld-ml1", task_name="reach-v3")
    >>> quality = expert_quality(suite, episodes=2, tasks=["reach-v3"])
    >>> quality["reach-v3"]["success_rate"]
    1.0
"""
from __future__ import annotations

import argparse
import ast
import functools
import multiprocessing
from typing import Sequence

import torch

from torchrl_hdt.envs.noisy import NoisyPolicy
from torchrl_hdt.envs.suite import Suite, Task, get_suite, task_names

__all__ = ["expert_quality", "quality_markdown"]


def _task_quality(suite: Suite, task: Task, episodes: int, noise: float, seed: int) -> dict:
    env = suite.make_env(task, seed=seed)
    policy = suite.make_expert(task)
    if noise > 0:
        policy = NoisyPolicy(policy, noise, seed)
    rewards, successes = [], []
    for _ in range(episodes):
        td = env.rollout(suite.max_episode_steps, policy)
        rewards.append(td["next", "reward"].reshape(-1))
        successes.append(td["next", "success"].reshape(-1))
    env.close()
    reward, success = torch.stack(rewards), torch.stack(successes)
    return {
        "split": task.split,
        "success_rate": suite.episode_success(reward, success).float().mean().item(),
        "mean_return": reward.sum(-1).mean().item(),
        "mean_success_steps": success.sum(-1).float().mean().item(),
    }


def expert_quality(suite: Suite, episodes: int = 5, noise: float = 0.0, seed: int = 0,
                  tasks: Sequence[int | str | Task] | None = None, processes: int = 1) -> dict:
    """Rolls out the expert of every task and scores it with the suite's criterion.

    Each task gets ``suite.make_env(task, seed=seed)`` (so a new goal variation per episode where the
    suite draws them) and ``episodes`` full episodes of ``suite.max_episode_steps`` steps.

    Args:
        suite: any suite.
        episodes: episodes per task.
        noise: std of the Gaussian noise added to the expert's action (then clipped to [-1, 1]).
        seed: seed of the envs and of the noise.
        tasks: tasks to evaluate (ids, names or :class:`Task`), default all.
        processes: worker processes (tasks are spread over them).

    Returns:
        ``{task_name: {"split", "success_rate", "mean_return", "mean_success_steps"}}`` in task order.
    """
    tasks = [suite.task(t) for t in (suite.tasks if tasks is None else tasks)]
    work = functools.partial(_task_quality, suite, episodes=episodes, noise=noise, seed=seed)
    if processes > 1:
        with multiprocessing.get_context("spawn").Pool(processes) as pool:
            results = pool.map(work, tasks, chunksize=1)
    else:
        results = [work(t) for t in tasks]
    return {t.name: r for t, r in zip(tasks, results)}


def quality_markdown(qualities: dict[str, dict]) -> str:
    """A markdown table of one or more :func:`expert_quality` results, keyed by a column label.

    Examples:
        >>> r = {"reach-v3": {"split": "train", "success_rate": 1.0, "mean_return": 1500.0,
        ...                   "mean_success_steps": 180.0}}
        >>> print(quality_markdown({"σ=0": r}))
        | task | split | σ=0 success | σ=0 return | σ=0 success steps |
        |---|---|---|---|---|
        | reach-v3 | train | 1.00 | 1500 | 180.0 |
        | **mean** | | **1.00** | | |
    """
    labels = list(qualities)
    head = "| task | split | " + " | ".join(f"{c} success | {c} return | {c} success steps" for c in labels)
    lines = [head + " |", "|---|---|" + "---|" * (3 * len(labels))]
    first = qualities[labels[0]]
    for name in first:
        cells = [f"{qualities[c][name]['success_rate']:.2f} | {qualities[c][name]['mean_return']:.0f} | "
                 f"{qualities[c][name]['mean_success_steps']:.1f}" for c in labels]
        lines.append(f"| {name} | {first[name]['split']} | " + " | ".join(cells) + " |")
    means = [sum(r["success_rate"] for r in qualities[c].values()) / len(qualities[c]) for c in labels]
    lines.append("| **mean** | | " + " | ".join(f"**{m:.2f}** | |" for m in means) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="metaworld-ml45", help="registered suite name")
    parser.add_argument("--episodes", type=int, default=5, help="episodes per task")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0], help="action-noise stds, one column each")
    parser.add_argument("--seed", type=int, default=0, help="env and noise seed")
    parser.add_argument("--processes", type=int, default=1, help="worker processes")
    parser.add_argument("--tasks", nargs="+", default=[],
                        help="task names, space- or comma-separated (a b or a,b; default: all)")
    parser.add_argument("--option", nargs="*", default=[], metavar="KEY=VALUE",
                        help="suite constructor arguments, e.g. patched_experts=False")
    args = parser.parse_args(argv)
    options = {k: ast.literal_eval(v) for k, v in (o.split("=", 1) for o in args.option)}
    suite, tasks = get_suite(args.suite, **options), task_names(args.tasks) or None
    qualities = {f"σ={s:g}": expert_quality(suite, args.episodes, s, args.seed, tasks, args.processes)
               for s in args.noise}
    print(quality_markdown(qualities))


if __name__ == "__main__":
    main()
