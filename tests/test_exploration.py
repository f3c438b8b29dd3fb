import pytest
import torch

from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
from torchrl_hdt.train.exploration import exploration_spread, parse_exploration, spread_table


def test_parse_exploration_names_and_refuses_the_rest():
    assert parse_exploration("uniform:0.5") == {"exploration": "uniform", "eps": 0.5}
    assert parse_exploration("gaussian:0.3") == {"exploration": "gaussian", "noise_std": 0.3}
    assert parse_exploration("gaussian:0.3:0.5") == {"exploration": "gaussian", "noise_std": 0.3, "noise_correlation": 0.5}
    for bad, match in (("uniform:1.5", "lfo.eps"), ("gaussian:-1", "lfo.noise_std"), ("ou:0.2", "unknown"),
                       ("gaussian:0.2:1", "lfo.noise_correlation"), ("uniform:0.2:0.5", "unknown"),
                       ("gaussian:0.2:0.5:1", "unknown"),
                       ("uniform", "unknown"), ("greedy:0.1", "unknown"), ("uniform:x", "uniform:x")):
        with pytest.raises(ValueError, match=match):
            parse_exploration(bad)


def test_every_exploration_runs_on_the_same_episodes():
    suite = get_suite("metaworld-ml45", max_episode_steps=15)  # dense rewards: every action changes the return
    torch.manual_seed(0)
    actor = make_dt_actor(DecisionTransformer(suite.obs_dim, suite.act_dim, embed_dim=32, n_layers=1, n_heads=1))
    names = ["greedy", "gaussian:0.0", "uniform:1.0", "gaussian:0.5", "gaussian:0.5:0.9"]
    out = exploration_spread(suite, "reach-v3", actor, 1.0, names, seeds=[11, 12, 13], context=5)
    assert list(out) == names and all(len(r["return"]) == len(r["success"]) == 3 for r in out.values())
    assert out["gaussian:0.0"] == out["greedy"]  # no noise: the greedy episodes, seed for seed
    again = exploration_spread(suite, "reach-v3", actor, 1.0, ["greedy", "uniform:1.0"], seeds=[11, 12, 13], context=5)
    assert again["greedy"] == out["greedy"] and again["uniform:1.0"] == out["uniform:1.0"]
    assert out["uniform:1.0"]["return"] != out["greedy"]["return"]
    assert out["gaussian:0.5:0.9"]["return"] != out["gaussian:0.5"]["return"]  # the same first draws, then a drift
    table = spread_table({"reach-v3": out})
    assert table.count("\n") == 1 + len(names) and "| greedy | 1.00 |" in table
    zero = {n: {"return": [0.0] * 3, "success": [False] * 3} for n in names}  # e.g. shelf-place's greedy return
    table = spread_table({"reach-v3": out, "zero": zero})
    greedy = next(line for line in table.splitlines() if line.startswith("| greedy |"))
    assert greedy.startswith("| greedy | 1.00 |") and "| 0 of 2 |" in greedy  # 'zero' is in no ratio
    assert table.endswith("return 0 on average: zero.")
    with pytest.raises(ValueError, match="reference"):
        spread_table({"t": {"uniform:0.2": out["uniform:1.0"]}})
