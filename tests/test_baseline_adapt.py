"""The baselines' adaptation: a copy of the offline agent, all of it fine-tuned, HDT's episode seeds."""
import dataclasses

import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.baselines import adapt as baseline_adapt
from torchrl_hdt.baselines.adapt import BaselineAdaptation
from torchrl_hdt.baselines.agent import Agent
from torchrl_hdt.baselines.offline import BaselineOffline
from torchrl_hdt.baselines.specs import get_baseline_preset
from torchrl_hdt.collectors.online import make_rollout_env
from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.protocol import episode_seeds

T, TASK = 20, "s3_2-g1_1"
CFG = get_training_preset("tiny").replace(lfo=dict(episodes_per_iteration=2, greedy_episodes=1), eval=dict(episodes=2))
SUITE = get_suite("pointmaze", max_episode_steps=T)


def offline(algorithm):
    spec = dataclasses.replace(get_baseline_preset(algorithm), hidden=(32,), batch_size=16)
    stats = {"obs_loc": [0.0] * SUITE.obs_dim, "obs_scale": [1.0] * SUITE.obs_dim}
    return BaselineOffline(SUITE, None, spec, Agent(spec, SUITE.obs_dim, SUITE.act_dim, stats), stats)


def demo():
    g = torch.Generator().manual_seed(1)
    return TensorDict({"observation": torch.randn(T, SUITE.obs_dim, generator=g),
                       "action": torch.rand(T, SUITE.act_dim, generator=g) * 2 - 1,
                       ("next", "reward"): torch.ones(T, 1), "return_to_go": torch.arange(T, 0, -1.0)[:, None]}, [T])


def record_seeds(monkeypatch) -> list:
    seen, real = [], baseline_adapt.seed_episodes
    monkeypatch.setattr(baseline_adapt, "seed_episodes", lambda env, seeds: (seen.append(list(seeds)), real(env, seeds)))
    return seen


def state(agent):
    return {k: v.clone() for k, v in agent.state_dict()["loss"].items()}


@pytest.mark.parametrize("algorithm", ["bc", "td3bc", "cql", "iql"])
def test_meta_il_fine_tunes_every_network_of_a_copy_only(algorithm, tmp_path):
    off = offline(algorithm)
    source = state(off.agent)
    adaptation = BaselineAdaptation(off.new_agent(), SUITE)
    assert all(torch.equal(v, source[k]) for k, v in state(adaptation.agent).items())  # a faithful copy
    adaptation.meta_il(demo(), CFG.replace(il=dict(iterations=3)), tmp_path, progress=False)
    assert all(torch.equal(v, source[k]) for k, v in state(off.agent).items())  # the offline agent is untouched
    trained = {id(p) for p in adaptation.agent.parameters()}
    assert trained == {id(p) for p in adaptation.agent.loss.parameters()}  # everything the loss holds is trained
    assert all(not torch.equal(p, q) for p, q in zip(adaptation.agent.parameters(), off.agent.parameters()))


def test_meta_il_needs_the_demo_actions(tmp_path):
    with pytest.raises(ValueError, match="expert actions"):
        BaselineAdaptation(offline("bc").new_agent(), SUITE).meta_il(demo().exclude("action"), CFG, tmp_path)


def test_evaluation_is_greedy_and_seeded_per_episode(monkeypatch):
    seen = record_seeds(monkeypatch)
    adaptation, task = BaselineAdaptation(offline("iql").new_agent(), SUITE), SUITE.task(TASK)
    env = make_rollout_env(SUITE, task, CFG.eval.episodes, 10.0)
    seeds = episode_seeds(0, task.task_id, "eval-before", 0, CFG.eval.episodes)
    first, again = (adaptation.evaluate(task, 10.0, env, seeds) for _ in range(2))
    env.close()
    assert seen == [seeds, seeds] and first == again
    assert set(first) == {"success_rate", "mean_return", "success", "return"} and len(first["success"]) == 2


def test_meta_lfo_collects_hdts_budget_with_hdts_seeds_and_resumes(monkeypatch, tmp_path):
    seen = record_seeds(monkeypatch)
    adaptation, task = BaselineAdaptation(offline("cql").new_agent(), SUITE), SUITE.task(TASK)
    env = make_rollout_env(SUITE, task, CFG.lfo.episodes_per_iteration, 10.0)
    before = [p.clone() for p in adaptation.agent.parameters()]
    out = adaptation.meta_lfo(SUITE, task, demo().exclude("action"), CFG, tmp_path, seed=3, progress=False, env=env)
    history = out["history"]
    assert [h["episodes"] for h in history] == [2, 4] and all(len(h["success"]) == 2 for h in history)
    assert seen == [episode_seeds(3, task.task_id, "online", it, 2) for it in range(CFG.lfo.iterations)]
    assert all(not torch.equal(p, q) for p, q in zip(before, adaptation.agent.parameters()))
    again = adaptation.meta_lfo(SUITE, task, demo().exclude("action"), CFG, tmp_path, seed=3, progress=False, env=env)
    env.close()
    assert again["resumed_from"] == CFG.lfo.iterations and again["history"] == history


def test_bc_and_td3bc_have_no_meta_lfo(tmp_path):
    for algorithm in ("bc", "td3bc"):
        with pytest.raises(ValueError, match="offline only"):
            BaselineAdaptation(offline(algorithm).new_agent(), SUITE).meta_lfo(SUITE, TASK, demo(), CFG, tmp_path)


def test_meta_lfo_batches_mix_the_offline_transitions_in(tmp_path):
    from torchrl_hdt.baselines.transitions import episode_transitions, transition_buffer

    off = offline("iql")
    episodes = TensorDict({"observation": torch.full((4, T, SUITE.obs_dim), 7.0),
                           "action": torch.zeros(4, T, SUITE.act_dim),
                           ("next", "reward"): torch.zeros(4, T, 1)}, [4, T])
    stored = transition_buffer(episode_transitions(episodes), 16)  # 76 offline transitions, marked by 7.0
    adaptation = BaselineAdaptation(off.new_agent(), SUITE, stored)
    seen, update = [], adaptation.agent.update
    adaptation.agent.update = lambda batch: (seen.append(batch), update(batch))[1]
    env = make_rollout_env(SUITE, TASK, CFG.lfo.episodes_per_iteration, 10.0)
    adaptation.meta_lfo(SUITE, TASK, demo().exclude("action"), CFG, tmp_path, progress=False, env=env)
    env.close()
    marked = [(b["observation"] == 7.0).all(-1) for b in seen]
    assert all(b.shape == (16,) for b in seen) and len(seen) == CFG.lfo.iterations * CFG.lfo.updates_per_iteration
    share = torch.cat(marked).float().mean()
    assert 0.3 < share < 0.9  # 76 offline beside 38 then 76 online transitions: about 2/3 then 1/2


def test_sample_union_is_uniform_over_both_buffers():
    from torchrl_hdt.baselines.adapt import sample_union
    from torchrl_hdt.baselines.transitions import transition_buffer

    a = transition_buffer(TensorDict(x=torch.zeros(30), batch_size=[30]))
    b = transition_buffer(TensorDict(x=torch.ones(10), batch_size=[10]))
    share = sample_union(a, b, 4000)["x"].mean()
    assert abs(share - 0.25) < 0.03
    assert sample_union(a, transition_buffer(batch_size=4, capacity=5), 8)["x"].eq(0).all()  # an empty one: the other
    with pytest.raises(RuntimeError, match="both transition buffers are empty"):
        sample_union(transition_buffer(batch_size=4, capacity=5), transition_buffer(batch_size=4, capacity=5), 8)
