"""meta-LfO's rules: which episodes train, which actions are targets."""
import pytest
import torch

from torchrl_hdt.train.selection import LFO_RULES, imitation_mask, rule_settings, select_episodes
from torchrl_hdt.train import get_training_preset


def test_all_and_top_read_returns_only():
    returns = torch.tensor([1.0, 5.0, 2.0, 9.0, 4.0, 0.0, 8.0, 7.0, 3.0, 6.0])
    assert select_episodes("all", returns).all()
    top = select_episodes("top", returns, top_fraction=0.3)
    assert top.nonzero().squeeze(-1).tolist() == [3, 6, 7]
    assert select_episodes("top", returns, greedy_return=8.5, top_fraction=0.3).nonzero().squeeze(-1).tolist() == [3]
    assert not select_episodes("top", returns, greedy_return=10.0).any()
    # dense rewards, no success yet: the best episodes still train
    assert select_episodes("top", torch.tensor([120.0, 80.0, 95.0]), top_fraction=0.34).tolist() == [True, False, False]


def test_success_rules_need_success():
    returns, success = torch.tensor([3.0, 9.0, 6.0]), torch.tensor([True, True, False])
    assert select_episodes("successful", returns, success=success).tolist() == [True, True, False]
    assert select_episodes("improving", returns, 5.0, success).tolist() == [False, True, False]
    with pytest.raises(ValueError, match="success"):
        select_episodes("improving", returns, 5.0)
    with pytest.raises(ValueError, match="train_on"):
        select_episodes("best", returns)
    with pytest.raises(ValueError, match="differ"):
        select_episodes("successful", returns, success=torch.ones(2, dtype=torch.bool))


def test_imitation_mask():
    explored = torch.tensor([[True, False, True], [False, True, False]]).unsqueeze(-1)
    assert imitation_mask(explored, True).all()
    assert imitation_mask(explored, False).tolist() == [[False, True, False], [True, False, True]]
    assert imitation_mask(explored, "successful", success=torch.tensor([True, False])).tolist() == [
        [True, True, True], [True, False, True]]
    assert imitation_mask(explored, "selected", selected=torch.tensor([False, True])).tolist() == [
        [False, True, False], [True, True, True]]
    with pytest.raises(ValueError, match="selection"):
        imitation_mask(explored, "selected")
    with pytest.raises(ValueError, match="imitate"):
        imitation_mask(explored, "sometimes")


def test_named_rules_are_valid_settings():
    cfg = get_training_preset("small")
    for rule in LFO_RULES:
        changed = cfg.replace(lfo=rule_settings(rule, cfg.lfo.episodes_per_iteration))
        assert changed.lfo.greedy_episodes < changed.lfo.episodes_per_iteration
    assert rule_settings("reward", 1)["greedy_episodes"] == 0
    with pytest.raises(ValueError, match="unknown meta-LfO rule"):
        rule_settings("nope", 10)
