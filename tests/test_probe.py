"""The goal probe: reads a goal that features carry, not one they do not."""
import pytest
import torch

from torchrl_hdt.train.probe import goal_probe, ridge_fit

GOALS = {f"t{i}": torch.tensor([i % 6, (i // 6) % 7], dtype=torch.float64) for i in range(50)}
FIT, TEST = [f"t{i}" for i in range(40)], [f"t{i}" for i in range(40, 50)]


def features(carry: float, seed: int = 0, dim: int = 200) -> dict:
    """``carry`` of every feature a linear function of the goal, the rest noise."""
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(2, dim, generator=g, dtype=torch.float64)
    return {t: carry * goal @ mix + torch.randn(dim, generator=g, dtype=torch.float64) for t, goal in GOALS.items()}


def test_features_that_carry_the_goal_are_read_and_noise_is_not():
    read = goal_probe(features(carry=3.0), GOALS, FIT, {"test": TEST})
    noise = goal_probe(features(carry=0.0), GOALS, FIT, {"test": TEST})
    assert read["test"] < 0.25 * read["chance"]["test"] and read["train_loo"] < 0.25 * read["chance"]["train_loo"]
    assert noise["test"] > 0.8 * noise["chance"]["test"] and noise["train_loo"] > 0.8 * noise["chance"]["train_loo"]
    assert noise["chance"] == read["chance"]  # chance depends on the goals only


def test_leave_one_out_equals_refitting_without_each_task():
    x = torch.randn(12, 30, dtype=torch.float64)
    y = torch.randn(12, 2, dtype=torch.float64)
    _, loo = ridge_fit(x, y, 0.5)
    for i in range(12):
        keep = [j for j in range(12) if j != i]
        xs = x[keep]
        dual, _ = ridge_fit(xs, y[keep], 0.5)
        pred = (x[i] - xs.mean(0)) @ (xs - xs.mean(0)).T @ dual + y[keep].mean(0)
        assert torch.allclose(loo[i], pred, atol=1e-8)


@pytest.mark.parametrize("fit, held_out, message", [
    (FIT[:2], {"test": TEST}, "at least 3 tasks"),
    (FIT, {"test": TEST + FIT[:1]}, "both fit on and held out"),
    (FIT, {"test": ["nowhere"]}, r"no features or goal for tasks \['nowhere'\]"),
])
def test_bad_inputs_are_refused(fit, held_out, message):
    with pytest.raises(ValueError, match=message):
        goal_probe(features(1.0), GOALS, fit, held_out)


def test_nan_features_are_refused():
    f = features(1.0)
    f["t0"][3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        goal_probe(f, GOALS, FIT, {"test": TEST})
