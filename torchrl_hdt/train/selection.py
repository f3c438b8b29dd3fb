"""meta-LfO's two decisions, as pure functions of the collected episodes: which episodes the
adapters learn from (:func:`select_episodes`) and which of their actions are imitation targets
(:func:`imitation_mask`).

The rules, by what they may read:

========================  ===========================================================  ===========
``train_on``              the adapters learn from                                      reads
========================  ===========================================================  ===========
``"all"``                 every collected episode (Algorithm 2 as written)             rewards
``"top"``                 the best ``top_fraction`` of the stored episodes by return,  rewards
                          at least as good as the current greedy policy's mean return
                          and better than the worst (so it trains before any success)
``"successful"``          episodes that met the suite's success criterion              success
``"improving"``           successful ones at least as good as the greedy policy        success
========================  ===========================================================  ===========

"rewards" rules read returns only: the default of the reproduction. "success" rules read the
episode success criterion, which on Meta-World is the env's ``info["success"]`` that Algorithm 2
never sees (a privileged, named variant there; on PointMaze the criterion is reward-only).
"""
from __future__ import annotations

import torch

__all__ = ["TRAIN_ON", "IMITATE", "PRIVILEGED_RULES", "LFO_RULES", "rule_settings", "select_episodes",
           "imitation_mask"]

TRAIN_ON = ("all", "top", "successful", "improving")
#: how ε-greedy's random actions are treated: True (targets everywhere: the paper's literal
#: reading), False (context only), "selected" (targets in the episodes the rule selected),
#: "successful" (targets in successful episodes)
IMITATE = (True, False, "selected", "successful")
#: settings that read the episode success criterion
PRIVILEGED_RULES = ("successful", "improving")
#: the named meta-LfO rules the reproduction reports side by side (fields of the ``lfo`` group,
#: :class:`~torchrl_hdt.train.config.LfOConfig`):
#: ``"reward"`` reads rewards only (the reproduction's default); ``"success"`` reads the success
#: criterion (privileged on Meta-World); ``"paper"`` is Algorithm 2 as written
LFO_RULES = {
    "reward": dict(train_on="top", imitate_exploration="selected", greedy_episodes=2),
    "success": dict(train_on="improving", imitate_exploration="successful", greedy_episodes=2),
    "paper": dict(train_on="all", imitate_exploration=True, greedy_episodes=0),
}


def rule_settings(rule: str, episodes_per_iteration: int) -> dict:
    """The ``lfo`` group changes of a named rule (``cfg.replace(lfo=rule_settings(...))``), its
    greedy episodes capped below the iteration's episodes (at least one ε-greedy episode stays).

    Examples:
        >>> rule_settings("reward", 10)["greedy_episodes"], rule_settings("reward", 2)["greedy_episodes"]
        (2, 1)
    """
    if rule not in LFO_RULES:
        raise ValueError(f"unknown meta-LfO rule {rule!r}; available: {', '.join(LFO_RULES)}")
    settings = dict(LFO_RULES[rule])
    settings["greedy_episodes"] = min(settings["greedy_episodes"], episodes_per_iteration - 1)
    return settings


def _check(name: str, value, options) -> None:
    if not any(value is o or (isinstance(o, str) and value == o) for o in options):
        raise ValueError(f"{name} must be one of {options}, got {value!r}")


def select_episodes(train_on: str, returns: torch.Tensor, greedy_return: float | None = None,
                    success: torch.Tensor | None = None, top_fraction: float = 0.2) -> torch.Tensor:
    """Which stored episodes the adapters learn from (see the module docstring).

    Args:
        train_on: the rule, one of :data:`TRAIN_ON`.
        returns: ``[E]`` the stored episodes' returns.
        greedy_return: the current greedy policy's mean return (``"top"`` and ``"improving"``
            keep only episodes at least this good; ``None``: no such bound).
        success: ``[E]`` bool, the success criterion (needed by ``"successful"`` / ``"improving"``
            only; the reward-only rules never read it).
        top_fraction: ``"top"`` keeps at most this fraction of the stored episodes (at least one).

    Returns:
        bool ``[E]``.

    Examples:
        >>> returns = torch.tensor([0.0, 3.0, 10.0, 7.0, 0.0])
        >>> select_episodes("top", returns, top_fraction=0.4).tolist()
        [False, False, True, True, False]
        >>> select_episodes("top", returns, greedy_return=8.0, top_fraction=0.4).tolist()
        [False, False, True, False, False]
        >>> select_episodes("top", torch.zeros(3)).tolist()  # nothing beats the worst: no update
        [False, False, False]
        >>> select_episodes("improving", returns, 5.0, returns > 5).tolist()
        [False, False, True, True, False]
    """
    _check("train_on", train_on, TRAIN_ON)
    returns = torch.as_tensor(returns, dtype=torch.float32).reshape(-1)
    if train_on == "all":
        return torch.ones_like(returns, dtype=torch.bool)
    at_least_greedy = (torch.ones_like(returns, dtype=torch.bool) if greedy_return is None
                       else returns >= greedy_return)
    if train_on == "top":
        if not 0 < top_fraction <= 1:
            raise ValueError(f"top_fraction must be in (0, 1], got {top_fraction}")
        k = max(1, int(round(top_fraction * returns.numel())))
        kth_best = returns.topk(k).values[-1]
        return (returns >= kth_best) & (returns > returns.min()) & at_least_greedy
    if success is None:
        raise ValueError(f"train_on={train_on!r} reads the episodes' success; pass success")
    success = torch.as_tensor(success, dtype=torch.bool).reshape(-1)
    if success.shape != returns.shape:
        raise ValueError(f"success {tuple(success.shape)} and returns {tuple(returns.shape)} differ")
    return success & at_least_greedy if train_on == "improving" else success


def imitation_mask(explored: torch.Tensor, imitate: bool | str, selected: torch.Tensor | None = None,
                   success: torch.Tensor | None = None) -> torch.Tensor:
    """Which executed actions are imitation targets: bool ``[E, T]``.

    The policy's own actions always are; ε-greedy's random actions (``explored``) are targets
    everywhere (``imitate=True``), nowhere (``False``: imitating them everywhere pulls the policy
    towards the mean of the uniform distribution, ε of the way every update), only in the
    ``selected`` episodes (``"selected"``) or only in the ``success`` ful ones (``"successful"``).

    Args:
        explored: ``[E, T]`` or ``[E, T, 1]`` bool, which steps explored.
        imitate: one of :data:`IMITATE`.
        selected: ``[E]`` bool, from :func:`select_episodes` (for ``"selected"``).
        success: ``[E]`` bool (for ``"successful"``).

    Examples:
        >>> explored = torch.tensor([[True, False], [True, True]])
        >>> imitation_mask(explored, False).tolist()
        [[False, True], [False, False]]
        >>> imitation_mask(explored, "selected", selected=torch.tensor([False, True])).tolist()
        [[False, True], [True, True]]
    """
    _check("imitate", imitate, IMITATE)
    explored = torch.as_tensor(explored, dtype=torch.bool)
    if explored.dim() == 3:
        explored = explored.squeeze(-1)
    if imitate is True:
        return torch.ones_like(explored)
    if imitate is False:
        return ~explored
    flags = selected if imitate == "selected" else success
    if flags is None:
        raise ValueError(f"imitate={imitate!r} needs the episodes' {'selection' if imitate == 'selected' else 'success'}")
    flags = torch.as_tensor(flags, dtype=torch.bool).reshape(-1)
    if flags.shape[0] != explored.shape[0]:
        raise ValueError(f"{flags.shape[0]} episode flags for {explored.shape[0]} episodes")
    return ~explored | flags.unsqueeze(-1)
