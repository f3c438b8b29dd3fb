import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.collectors import EpsilonGreedy, OnlineEpisodeBuffer


def test_epsilon_greedy_rate_and_bounds():
    explore = EpsilonGreedy(0.2, low=torch.tensor([-1.0, 0.0]), high=torch.tensor([1.0, 0.5]), seed=0)
    td = TensorDict(action=torch.full((20000, 2), 0.25), batch_size=[20000])
    out = explore(td)["action"]
    changed = (out != 0.25).any(-1).float().mean().item()
    assert abs(changed - 0.2) < 0.02
    assert (out[:, 0].abs() <= 1).all() and (out[:, 1] >= 0).all() and (out[:, 1] <= 0.5).all()
    assert torch.equal(EpsilonGreedy(0.0)(td.clone())["action"], td["action"])
    with pytest.raises(ValueError):
        EpsilonGreedy(1.5)


def test_epsilon_greedy_is_seeded():
    a = EpsilonGreedy(0.5, seed=3)(TensorDict(action=torch.zeros(50, 2), batch_size=[50]))["action"]
    b = EpsilonGreedy(0.5, seed=3)(TensorDict(action=torch.zeros(50, 2), batch_size=[50]))["action"]
    assert torch.equal(a, b)


def test_epsilon_greedy_per_env_rates():
    explore = EpsilonGreedy([0.0, 0.0, 0.5, 1.0], seed=0)
    changed = torch.stack([
        explore(TensorDict(action=torch.zeros(4, 2), batch_size=[4]))["explored"].squeeze(-1)
        for _ in range(2000)]).float().mean(0)
    assert changed[:2].tolist() == [0.0, 0.0] and abs(changed[2].item() - 0.5) < 0.05
    assert changed[3].item() == 1.0
    with pytest.raises(ValueError, match="per-env"):
        explore(TensorDict(action=torch.zeros(3, 2), batch_size=[3]))
    with pytest.raises(ValueError):
        EpsilonGreedy([0.1, -0.1])


def episodes(e=3, t=6):
    done = torch.zeros(e, t, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict({"observation": torch.randn(e, t, 4), "action": torch.rand(e, t, 2),
                       "return_to_go": torch.full((e, t, 1), 123.0),
                       ("next", "reward"): torch.randn(e, t, 1), ("next", "done"): done,
                       "junk": torch.zeros(e, t)}, batch_size=[e, t])


def test_relabeled_returns_are_reversed_cumsums():
    buffer = OnlineEpisodeBuffer(capacity=10, episode_length=6)
    eps = episodes()
    buffer.extend(eps)
    r = eps["next", "reward"]
    expected = r.flip(1).cumsum(1).flip(1)
    torch.testing.assert_close(buffer.episodes["return_to_go"], expected)
    assert "junk" not in buffer.episodes.keys()
    kept = OnlineEpisodeBuffer(capacity=10, episode_length=6, relabel=False)  # lfo.returns_to_go="collected"
    kept.extend(eps)
    assert torch.equal(kept.episodes["return_to_go"], eps["return_to_go"])
    w = kept.sample_windows(8, 3)
    assert (w["return_to_go"][w["mask"]] == 123.0).all() and w["mask"].any()  # the windows condition on them too


def test_buffer_windows_and_capacity():
    buffer = OnlineEpisodeBuffer(capacity=4, episode_length=6)
    with pytest.raises(RuntimeError, match="empty"):
        buffer.sample_windows(2, 3)
    for _ in range(3):
        buffer.extend(episodes(2))
    assert len(buffer) == 4
    w = buffer.sample_windows(64, 4, torch.Generator().manual_seed(0))
    assert w.batch_size == (64,) and w["observation"].shape == (64, 4, 4)
    pad = ~w["mask"]
    assert (w["observation"][pad] == 0).all() and (w["timestep"][w["mask"]] >= 0).all()
    with pytest.raises(ValueError, match="whole episodes"):
        buffer.extend(episodes(2, t=5))


def test_windows_come_only_from_the_flagged_episodes():
    buffer = OnlineEpisodeBuffer(capacity=4, episode_length=6)
    eps = episodes(3)
    eps["observation"] = torch.arange(3.0)[:, None, None].expand(3, 6, 4).clone()  # episode id
    buffer.extend(eps)
    w = buffer.sample_windows(200, 3, torch.Generator().manual_seed(0),
                              where=torch.tensor([False, True, True]))
    seen = set(w["observation"][w["mask"]][:, 0].tolist())
    assert seen == {1.0, 2.0}
    with pytest.raises(RuntimeError, match="no stored episode"):
        buffer.sample_windows(2, 3, where=torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="bool \\[3\\]"):
        buffer.sample_windows(2, 3, where=torch.ones(4, dtype=torch.bool))


def test_explored_steps_are_context_but_not_targets():
    buffer = OnlineEpisodeBuffer(capacity=4, episode_length=6)
    eps = episodes(2)
    eps["explored"] = torch.zeros(2, 6, 1, dtype=torch.bool)
    eps["explored"][:, 2] = True
    buffer.extend(eps)
    w = buffer.sample_windows(200, 6, torch.Generator().manual_seed(0))
    assert "explored" not in w.keys()
    explored_step = w["mask"] & (w["timestep"] == 2)
    assert explored_step.any() and not (w["target_mask"] & explored_step).any()
    assert torch.equal(w["target_mask"] | explored_step, w["mask"])


def test_epsilon_greedy_marks_explored_steps():
    td = EpsilonGreedy(0.5, seed=1)(TensorDict(action=torch.full((100, 2), 0.25), batch_size=[100]))
    changed = (td["action"] != 0.25).any(-1)
    assert torch.equal(td["explored"].squeeze(-1), changed)


def test_epsilon_greedy_is_torchrls_egreedy_and_honours_the_exploration_type():
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import EGreedyModule

    explore = EpsilonGreedy([1.0, 1.0, 0.0], seed=0)
    assert isinstance(explore, EGreedyModule)
    td = TensorDict(action=torch.full((3, 2), 0.25), batch_size=[3])
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        with set_exploration_type(kind):
            out = explore(td.clone())
        assert torch.equal(out["action"], td["action"]) and not out["explored"].any(), kind
    with set_exploration_type(ExplorationType.RANDOM):
        out = explore(td.clone())
    assert out["explored"].squeeze(-1).tolist() == [True, True, False]
    assert (out["action"][:2] != 0.25).all() and torch.equal(out["action"][2], td["action"][2])


def test_epsilon_greedy_reads_the_bounds_of_a_batched_spec():
    from torchrl.data import Bounded

    low = torch.tensor([[-1.0, 0.0], [2.0, 3.0]])
    spec = Bounded(low, low + 0.5, shape=(2, 2))
    out = EpsilonGreedy(1.0, spec=spec, seed=0)(TensorDict(action=torch.zeros(2, 2), batch_size=[2]))["action"]
    assert ((out >= low) & (out <= low + 0.5)).all()
    with pytest.raises(ValueError, match="spec must be a bounded"):
        EpsilonGreedy(0.1, spec=object())


def test_epsilon_greedy_follows_the_actions_device_and_dtype():
    explore = EpsilonGreedy([0.0, 1.0], seed=0)
    td = TensorDict(action=torch.zeros(2, 2, dtype=torch.float64), batch_size=[2])
    out = explore(td)
    assert out["action"].dtype == torch.float64 and out["explored"].dtype == torch.bool
    assert out["explored"].device == out["action"].device and out["explored"].shape == (2, 1)
    assert explore.eps.tolist() == [0.0, 1.0] and "eps" in dict(explore.named_buffers())


def test_rollout_env_sums_the_returns_with_rewardsum():
    from torchrl_hdt.collectors import RETURN_KEY, episode_returns, make_collector, make_rollout_env
    from torchrl_hdt.envs.suite import get_suite

    suite = get_suite("pointmaze", max_episode_steps=15)
    env = make_rollout_env(suite, "s3_2-g1_1", 3, 10.0, seed=0)
    policy = EpsilonGreedy(1.0, spec=env.action_spec, seed=0)  # random actions: rewards vary
    data = make_collector(env, lambda td: policy(td.set("action", env.action_spec.zero())), 15).rollout()
    former = data["next", "reward"].sum((-2, -1))  # the sum the code used to take by hand
    torch.testing.assert_close(episode_returns(data), former, rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(data["next", RETURN_KEY], data["next", "reward"].cumsum(-2), rtol=1e-6, atol=1e-5)
    env.close()
    with pytest.raises(ValueError, match="RewardSum"):
        episode_returns(data.exclude(("next", RETURN_KEY)))
