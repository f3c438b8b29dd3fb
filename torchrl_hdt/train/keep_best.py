"""Keep the parameters that scored best: meta-LfO's guard against updates that lose a task.

Updates on a handful of online episodes can turn a greedy policy that solves its task into one
that does not (Meta-World door-lock: the generated adapters succeed, 400 meta-LfO updates later
the policy fails on every seed). ``lfo.keep_best`` offers the trained parameters to a
:class:`BestParameters` every iteration, scored by that iteration's greedy episodes' mean return
(rewards only: the agent's own online return, never a success flag), and restores the best ones
when the stage ends; the last iteration's updates, which no greedy episode would measure, are not
run. It is a checkpoint component like a module, so a resumed stage keeps what it had kept.

On a sparse reward (PointMaze) the greedy episodes often all return 0, iteration after iteration:
ties keep the earliest parameters (the generated adapters) unless ``lfo.keep_best_ties="later"``,
which keeps the latest measured ones, so updates that no greedy episode scored are kept, not
thrown away.
"""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["BestParameters", "TIES"]

#: which copy a tie keeps: the one offered first, or the one offered last
TIES = ("earlier", "later")


class BestParameters:
    """A copy of ``module``'s parameters (its ``state_dict``) at the highest score offered so far.

    Ties keep the earlier copy by default: a policy is replaced only by a strictly better one.

    Args:
        module: the module whose parameters are kept (copies, never a reference).
        ties: ``"earlier"`` (the default) or ``"later"``: a score equal to the best so far keeps
            the copy it has, or replaces it with the parameters offered now.

    Examples:
        >>> lin = nn.Linear(2, 1)
        >>> best = BestParameters(lin)
        >>> best.offer(1.0), best.score
        (True, 1.0)
        >>> kept = lin.weight.detach().clone()
        >>> _ = lin.weight.data.add_(1.0)
        >>> best.offer(0.5), best.offer(1.0)  # neither beats 1.0
        (False, False)
        >>> best.restore(), torch.equal(lin.weight, kept)
        (True, True)
        >>> later = BestParameters(lin, ties="later")
        >>> later.offer(0.0), later.offer(0.0), later.offer(-1.0)
        (True, True, False)
    """

    def __init__(self, module: nn.Module, ties: str = "earlier"):
        if ties not in TIES:
            raise ValueError(f"ties must be one of {TIES}, got {ties!r}")
        self.module = module
        self.ties = ties
        self.score: float | None = None
        self.state: dict[str, torch.Tensor] | None = None

    def offer(self, score: float) -> bool:
        """Keep a copy of the module's parameters if ``score`` beats every earlier one (or, with
        ``ties="later"``, equals the best); whether it did."""
        score = float(score)
        if not math.isfinite(score):
            raise ValueError(f"the score of the parameters offered must be finite, got {score}")
        if self.score is not None and (score < self.score or (score == self.score and self.ties == "earlier")):
            return False
        self.score = score
        self.state = {k: v.detach().clone() for k, v in self.module.state_dict().items()}
        return True

    def restore(self) -> bool:
        """Load the kept parameters into the module; ``False`` (and nothing changed) if none were offered."""
        if self.state is None:
            return False
        self.module.load_state_dict(self.state)
        return True

    def state_dict(self) -> dict:
        return {"score": self.score, "state": self.state}

    def load_state_dict(self, state: dict) -> None:
        self.score, self.state = state["score"], state["state"]
