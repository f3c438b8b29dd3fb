"""The stages' optimiser: warm-up, the optional cosine decay (``offline.lr_schedule``), resuming."""
import math

import pytest
import torch

from torchrl_hdt.data.collect import collect
from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
from torchrl_hdt.objectives import make_dt_loss
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.learner import FINAL_LR_FRACTION, Learner, lr_factor
from torchrl_hdt.train.offline import fit_offline
from torchrl_hdt.train.stage import Stage
from conftest import make_window


@pytest.mark.parametrize("warmup", [0, 1, 5])
def test_the_constant_schedule_is_the_linear_warm_up_it_always_was(warmup):
    assert [lr_factor(s, warmup) for s in range(20)] == [min(1.0, (s + 1) / max(1, warmup)) for s in range(20)]


def test_the_cosine_decays_from_the_peak_to_a_tenth_at_the_last_update():
    factors = [lr_factor(s, warmup_steps=10, cosine_steps=100) for s in range(120)]
    assert factors[9] == 1.0 and factors[:10] == [(s + 1) / 10 for s in range(10)]
    after = factors[10:100]
    assert all(a >= b for a, b in zip(after, after[1:])) and after[0] < 1.0
    assert factors[99] == pytest.approx(FINAL_LR_FRACTION) and set(factors[100:]) == {FINAL_LR_FRACTION}
    assert factors[54] == pytest.approx(FINAL_LR_FRACTION + (1 - FINAL_LR_FRACTION) / 2)  # the midpoint
    assert lr_factor(50, warmup_steps=10, cosine_steps=5) == 1.0  # no room after the warm-up: constant


def _learner(cosine_steps):
    torch.manual_seed(0)
    dt = DecisionTransformer(6, 2, embed_dim=16, n_layers=1, dropout=0.0)
    return Learner(make_dt_loss(make_dt_actor(dt)), dt.parameters(), lr=1e-2, warmup_steps=2,
                   cosine_steps=cosine_steps)


def test_a_resumed_learner_goes_on_down_the_same_cosine():
    whole, batch = _learner(8), make_window(n=3, k=4)
    rates = []
    for _ in range(8):
        rates.append(whole.optimizer.param_groups[0]["lr"])
        whole.update(batch)
    assert rates == pytest.approx([1e-2 * lr_factor(s, 2, 8) for s in range(8)])
    assert rates[-1] == pytest.approx(1e-3)
    first = _learner(8)
    for _ in range(3):
        first.update(batch)
    resumed = _learner(8)
    resumed.load_state_dict(first.state_dict())
    assert resumed.optimizer.param_groups[0]["lr"] == pytest.approx(rates[3])


def test_an_offline_stage_with_the_cosine_schedule_ends_at_a_tenth(tmp_path):
    data = tmp_path / "data"
    collect("pointmaze", data, episodes=2, demos=1, tasks=["s3_3-g1_1"], suite_kwargs={"max_episode_steps": 25},
            progress=False)
    runs = {}
    for schedule in ("constant", "cosine"):
        cfg = get_training_preset("tiny").replace(offline=dict(lr_schedule=schedule, warmup_steps=1,
                                                               updates_per_iteration=3))
        dt = DecisionTransformer(6, 2, embed_dim=16, n_layers=1, dropout=0.0)
        fit_offline("pretrain", make_dt_actor(dt), [dt], ExpertDataset(data), cfg, 4, tmp_path / schedule,
                    progress=False)
        runs[schedule] = [h["lr"] for h in Stage("pretrain", tmp_path / schedule, 4).record()["history"]]
    assert runs["constant"] == [1e-3] * 4
    # each iteration logs the rate its last update used: updates 2, 5, 8 and 11 (the last) of 0..11
    assert runs["cosine"] == pytest.approx([1e-3 * lr_factor(3 * i + 2, 1, 12) for i in range(4)])
    assert runs["cosine"][-1] == pytest.approx(1e-4) and not math.isclose(runs["cosine"][1], 1e-3)
    with pytest.raises(ValueError, match="offline.lr_schedule must be one of"):
        get_training_preset("tiny").replace(offline=dict(lr_schedule="linear"))
