"""How far meta-LfO's explorations take the episodes from the greedy policy's, before any update.

The reward-only rule (:func:`~torchrl_hdt.train.selection.select_episodes`, ``"top"``) can only
learn from episodes better than the greedy policy's, so an exploration is worth what it adds to
the best returns without losing the policy's path. :func:`exploration_spread` rolls out one batch
of episodes per exploration (``"greedy"``, ``"uniform:<eps>"``, ``"gaussian:<std>"``,
``"gaussian:<std>:<correlation>"``:
:func:`parse_exploration`), all on the same env seeds (paired), with a model as it is before
adaptation; :func:`spread_table` sums them up over tasks. ``python -m torchrl_hdt.reproduce
--explore greedy uniform:0.2 gaussian:0.2 ...`` runs it on a split's tasks.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Mapping, Sequence

import torch

from torchrl_hdt.collectors.online import make_rollout_env
from torchrl_hdt.envs.suite import Suite, seed_episodes
from torchrl_hdt.modules import RolloutContext
from torchrl_hdt.train.adapt import make_exploration
from torchrl_hdt.train.config import LfOConfig
from torchrl_hdt.train.evaluate import greedy_episodes

__all__ = ["parse_exploration", "exploration_spread", "spread_table"]


def parse_exploration(name: str) -> dict:
    """The ``lfo`` settings of an exploration named ``greedy``, ``uniform:<eps>``, ``gaussian:<std>``
    or ``gaussian:<std>:<correlation>`` (``lfo.noise_correlation``: noise that drifts over steps).

    Examples:
        >>> parse_exploration("gaussian:0.3"), parse_exploration("greedy")
        ({'exploration': 'gaussian', 'noise_std': 0.3}, {'exploration': 'uniform', 'eps': 0.0})
        >>> parse_exploration("gaussian:0.3:0.9")
        {'exploration': 'gaussian', 'noise_std': 0.3, 'noise_correlation': 0.9}
    """
    kind, *values = name.split(":")
    try:
        if kind == "greedy" and not values:
            return {"exploration": "uniform", "eps": 0.0}
        if (kind, len(values)) in (("uniform", 1), ("gaussian", 1), ("gaussian", 2)):
            keys = ("eps",) if kind == "uniform" else ("noise_std", "noise_correlation")
            settings = {"exploration": kind, **{k: float(v) for k, v in zip(keys, values)}}
            LfOConfig(**settings)  # checks the ranges
            return settings
    except ValueError as e:
        raise ValueError(f"exploration {name!r}: {e}") from None
    raise ValueError(f"unknown exploration {name!r}: use greedy, uniform:<eps>, gaussian:<std> or "
                     "gaussian:<std>:<correlation>")


def exploration_spread(suite: Suite, task, actor, target_return: float, explorations: Sequence[str],
                       seeds: Sequence[int], context: int = 20, autocast: bool | str = False) -> dict[str, dict]:
    """One batch of ``len(seeds)`` episodes of ``task`` per exploration, every batch on the same
    env seeds, the policy ``actor`` (a window actor, e.g. an adaptation's before any update)
    conditioned on ``target_return``.

    Returns:
        per exploration name, ``{"return": [per episode], "success": [per episode]}`` (the
        success criterion is read for this report only: nothing trains on it).
    """
    env = make_rollout_env(suite, task, len(seeds), target_return)
    was_training = actor.training
    actor.eval()
    out = {}
    try:
        for name in explorations:
            lfo = replace(LfOConfig(), episodes_per_iteration=len(seeds), greedy_episodes=0, **parse_exploration(name))
            explore = make_exploration(lfo, env.action_spec)
            explore.set_seed(seeds[0])
            seed_episodes(env, list(seeds))
            policy = RolloutContext(actor, context, suite.obs_dim, suite.act_dim, exploration=explore,
                                    autocast=autocast)
            episodes = greedy_episodes(suite, env, policy)
            out[name] = {"return": episodes["return"], "success": episodes["success"]}
    finally:
        env.close()
        actor.train(was_training)
    return out


def spread_table(per_task: Mapping[str, Mapping[str, dict]], reference: str = "greedy", top_fraction: float = 0.2
                 ) -> str:
    """A markdown table of :func:`exploration_spread`'s results over tasks (``{task: {exploration:
    result}}``): per exploration, the mean return and the mean of its best ``top_fraction`` of
    episodes, both as a fraction of the ``reference`` exploration's mean return (averaged over
    tasks), the tasks whose best episode beats the reference's best, the episodes' success rate
    and the tasks where at least one episode succeeded. A task whose reference episodes return 0
    on average has no ratio: it is left out of the two ratio columns and named under the table.

    Examples:
        >>> r = {"t": {"greedy": {"return": [10.0, 10.0], "success": [False, True]},
        ...            "uniform:0.2": {"return": [5.0, 20.0], "success": [False, False]}},
        ...      "u": {"greedy": {"return": [0.0, 0.0], "success": [False, False]},
        ...            "uniform:0.2": {"return": [1.0, 0.0], "success": [True, False]}}}
        >>> print(spread_table(r, top_fraction=0.5))  # doctest: +NORMALIZE_WHITESPACE
        | exploration | mean return / greedy's | best 50% of episodes / greedy's | tasks whose best episode beats greedy's best | success rate of the episodes | tasks with a successful episode |
        | --- | --- | --- | --- | --- | --- |
        | greedy | 1.00 | 1.00 | 0 of 2 | 0.25 | 1 of 2 |
        | uniform:0.2 | 1.25 | 2.00 | 2 of 2 | 0.25 | 1 of 2 |
        <BLANKLINE>
        The ratio columns leave out 1 task whose greedy episodes return 0 on average: u.
    """
    names = list(next(iter(per_task.values())))
    if reference not in names:
        raise ValueError(f"the reference exploration {reference!r} is not among {names}")
    scales = {t: torch.tensor(r[reference]["return"]).mean().abs() for t, r in per_task.items()}
    no_ratio = [t for t, scale in scales.items() if scale < 1e-8]
    average = (lambda xs: f"{sum(xs) / len(xs):.2f}" if xs else "-")
    lines = [f"| exploration | mean return / {reference}'s | best {top_fraction:.0%} of episodes / {reference}'s "
             f"| tasks whose best episode beats {reference}'s best | success rate of the episodes "
             "| tasks with a successful episode |", "| --- | --- | --- | --- | --- | --- |"]
    for name in names:
        mean, top, beats, success, solved = [], [], 0, [], 0
        for task, results in per_task.items():
            returns, base = torch.tensor(results[name]["return"]), torch.tensor(results[reference]["return"])
            if task not in no_ratio:
                k = max(1, round(top_fraction * returns.numel()))
                mean.append((returns.mean() / scales[task]).item())
                top.append((returns.topk(k).values.mean() / scales[task]).item())
            beats += bool(returns.max() > base.max())
            success += results[name]["success"]
            solved += any(results[name]["success"])
        lines.append(f"| {name} | {average(mean)} | {average(top)} | {beats} of {len(per_task)} "
                     f"| {sum(success) / len(success):.2f} | {solved} of {len(per_task)} |")
    if no_ratio:
        lines += ["", f"The ratio columns leave out {len(no_ratio)} task{'s' * (len(no_ratio) > 1)} whose {reference} "
                      f"episodes return 0 on average: {', '.join(no_ratio)}."]
    return "\n".join(lines)
