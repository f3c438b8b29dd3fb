"""Evaluation: success rate under the suite's criterion, and data efficiency.

Written here (TorchRL has no notion of a task-success criterion): :func:`evaluate` rolls a window
actor out greedily in a batch of envs of one task; :func:`first_success` and
:func:`data_efficiency` turn meta-LfO's per-episode successes into the paper's "episodes until the
first success" (mean of the smallest and second smallest over seeds, ``"x"`` when none succeeded).
"""
from __future__ import annotations

from typing import Sequence

import torch

from torchrl_hdt.collectors.online import episode_returns, make_rollout_env
from torchrl_hdt.envs.suite import Suite, seed_episodes
from torchrl_hdt.modules import RolloutContext

__all__ = ["evaluate", "greedy_episodes", "first_success", "data_efficiency"]


@torch.no_grad()
def evaluate(suite: Suite, task, actor, target_return: float, episodes: int = 10, seed: int = 0,
             context: int = 20, env=None, autocast: bool | str = False,
             seeds: Sequence[int] | None = None) -> dict:
    """Greedy rollouts of ``actor`` (a window actor) on ``task``, all episodes as one env batch.

    Args:
        suite, task: what to run.
        actor: e.g. ``make_dt_actor(dt_with_adapters)``.
        target_return: the return-to-go the DT is conditioned on at the first step.
        episodes: number of episodes (one env each); ignored when ``env`` is given (its batch
            size is the number of episodes).
        seed: env seed.
        context: K.
        env: an existing batch of ``episodes`` envs of ``task`` (from
            :func:`~torchrl_hdt.collectors.make_rollout_env`) to reuse.
        autocast: bf16 autocast for the policy (``True``, ``False`` or ``"auto"``).
        seeds: one env seed per episode (e.g. from
            :func:`~torchrl_hdt.train.protocol.episode_seeds`), used instead of ``seed``.

    Returns:
        ``{"success_rate", "mean_return", "success": [bool per episode], "return": [...]}``.
    """
    own_env = env is None
    if own_env:
        env = make_rollout_env(suite, task, episodes if seeds is None else len(seeds), target_return, seed=seed)
    elif seeds is None:
        env.set_seed(seed)
    if seeds is not None:
        seed_episodes(env, list(seeds))
    policy = RolloutContext(actor, context, suite.obs_dim, suite.act_dim, autocast=autocast)
    was_training = actor.training
    actor.eval()
    try:
        return greedy_episodes(suite, env, policy)
    finally:
        actor.train(was_training)
        if own_env:
            env.close()


@torch.no_grad()
def greedy_episodes(suite: Suite, env, policy) -> dict:
    """One whole episode of every env of ``env`` (from :func:`make_rollout_env`: its ``RewardSum``
    gives the returns) under ``policy`` (any env policy), scored by the suite's success criterion:
    what :func:`evaluate` returns."""
    td = env.rollout(suite.max_episode_steps, policy, break_when_any_done=False)
    reward, success = td["next", "reward"], td.get(("next", "success"), None)
    ok = suite.episode_success(reward, success)
    returns = episode_returns(td)
    return {"success_rate": ok.float().mean().item(), "mean_return": returns.mean().item(),
            "success": ok.tolist(), "return": returns.tolist()}


def first_success(successes: Sequence[Sequence[bool]]) -> int | None:
    """1-based index of the first successful online episode, from per-iteration success lists
    (episodes of one iteration counted in env order); ``None`` when none succeeded.

    Examples:
        >>> first_success([[False, False], [False, True], [True, True]])
        4
        >>> first_success([[False]]) is None
        True
    """
    count = 0
    for batch in successes:
        for ok in batch:
            count += 1
            if ok:
                return count
    return None


def data_efficiency(first_successes: Sequence[int | None]) -> float | str:
    """The paper's figure: mean of the smallest and second smallest episodes-until-first-success
    over seeds (a single seed: its value); ``"x"`` when no seed succeeded.

    Examples:
        >>> data_efficiency([30, None, 10, 20])
        15.0
        >>> data_efficiency([None, None])
        'x'
    """
    found = sorted(v for v in first_successes if v is not None)
    if not found:
        return "x"
    return float(sum(found[:2]) / len(found[:2]))
