"""BestParameters: copies at the best score, ties keep the earlier (or the later), a checkpoint component."""

import pytest
import torch
from torch import nn

from torchrl_hdt.train.keep_best import BestParameters
from torchrl_hdt.train.stage import Stage


def test_keeps_a_copy_at_the_best_score_and_ties_keep_the_earlier():
    lin = nn.Linear(3, 2)
    best = BestParameters(lin)
    assert not best.restore() and best.score is None  # nothing offered: nothing changes
    states = []
    for score in (1.0, 3.0, 3.0, 2.0):
        with torch.no_grad():
            lin.weight.add_(1.0)
        states.append(lin.weight.detach().clone())
        best.offer(score)
    assert best.score == 3.0
    assert best.restore() and torch.equal(lin.weight, states[1])  # the first 3.0, not the tie after it
    with torch.no_grad():
        lin.weight.zero_()
    assert torch.equal(best.state["weight"], states[1])  # a copy, not the live tensor


def test_ties_later_keeps_the_latest_of_equal_scores_but_never_a_worse_one():
    lin = nn.Linear(3, 2)
    best = BestParameters(lin, ties="later")
    states = []
    for score in (0.0, 0.0, 0.0, -1.0):
        with torch.no_grad():
            lin.weight.add_(1.0)
        states.append(lin.weight.detach().clone())
        best.offer(score)
    assert best.score == 0.0
    assert best.restore() and torch.equal(lin.weight, states[2])  # the last 0.0, not the worse one after it
    with pytest.raises(ValueError, match="ties must be one of"):
        BestParameters(lin, ties="latest")


@pytest.mark.parametrize("score", [float("nan"), float("inf")])
def test_refuses_a_score_that_is_not_finite(score):
    best = BestParameters(nn.Linear(1, 1))
    with pytest.raises(ValueError, match="finite"):
        best.offer(score)


def test_round_trips_through_a_stage_checkpoint(tmp_path):
    lin = nn.Linear(2, 2)
    best = BestParameters(lin)

    def step(it):
        with torch.no_grad():
            lin.weight.add_(1.0)
        best.offer([0.0, 5.0, 1.0][it])
        return {}

    Stage("s", tmp_path, 3, interval=1, progress=False).run({"lin": lin, "best": best}, step)
    kept = best.state["weight"].clone()
    fresh_lin = nn.Linear(2, 2)
    fresh = BestParameters(fresh_lin)
    Stage("s", tmp_path, 3, interval=1, progress=False).run({"lin": fresh_lin, "best": fresh}, step)
    assert fresh.score == 5.0 and torch.equal(fresh.state["weight"], kept)
    assert fresh.restore() and torch.equal(fresh_lin.weight, kept)
