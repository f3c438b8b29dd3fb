"""The multi-process collection pieces: batch slices, per-slice seeding and exploration."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.collectors import (EnvSlice, EpsilonGreedy, ExplorationSlice, GaussianNoise, make_multi_collector,
                                    split_batch)


def test_split_batch_covers_the_batch_in_order():
    for n in range(1, 8):
        for workers in range(1, 5):
            slices = split_batch(n, workers)
            assert [i for s in slices for i in s] == list(range(n)) and all(len(s) for s in slices)
            assert len(slices) == min(n, workers) and max(map(len, slices)) - min(map(len, slices)) <= 1
    with pytest.raises(ValueError, match="workers"):
        split_batch(3, 0)


@pytest.mark.parametrize("kind", [EpsilonGreedy, GaussianNoise])
def test_exploration_slices_make_the_whole_batch_draws(kind):
    rates = [0.0, 0.5, 0.5, 1.0, 0.5]
    whole = kind(rates, seed=3)
    slices = [ExplorationSlice(kind(rates, seed=3), total=5) for _ in range(2)]
    for _ in range(4):
        action = torch.rand(5, 2) * 0.1
        expected = whole(TensorDict(action=action.clone(), batch_size=[5]))
        for part, rows in zip(slices, split_batch(5, 2)):
            td = part(TensorDict(action=action[rows.start:rows.stop].clone(),
                                 env_index=torch.tensor(list(rows))[:, None], batch_size=[len(rows)]))
            assert torch.equal(td["action"], expected["action"][rows.start:rows.stop])
            assert torch.equal(td["explored"], expected["explored"][rows.start:rows.stop])


def test_exploration_slice_reseeds_at_the_first_step_of_an_iteration():
    part = ExplorationSlice(EpsilonGreedy(0.5), total=3, seeds=lambda it: 100 + it)

    def call(step, iteration):
        return part(TensorDict(action=torch.zeros(2, 2), env_index=torch.tensor([[0], [1]]),
                               step_count=torch.full((2, 1), step), iteration=torch.full((2, 1), iteration),
                               batch_size=[2]))["action"]

    first = call(0, 7)
    call(1, 7)  # a later step moves the generator on
    assert torch.equal(call(0, 7), first)  # a first step of iteration 7 draws alike again
    expected = EpsilonGreedy(0.5, seed=107)(TensorDict(action=torch.zeros(3, 2), batch_size=[3]))["action"][:2]
    assert torch.equal(first, expected)


def test_env_slices_seed_their_rows_at_every_reset_and_count_iterations():
    suite = pytest.importorskip("torchrl_hdt.envs.pointmaze").PointMazeSuite(max_episode_steps=3)
    seeds = lambda it: [10 * it + i for i in range(3)]  # noqa: E731
    whole = suite.make_env(0, num_envs=3).append_transform(EnvSlice(0, seeds))
    part = suite.make_env(0, num_envs=1).append_transform(EnvSlice(2, seeds))
    for iteration in range(2):
        a, b = whole.rollout(3), part.rollout(3)
        assert b["env_index"].flatten().tolist() == [2, 2, 2]
        assert (a["iteration"] == iteration).all() and (b["iteration"] == iteration).all()
        assert torch.equal(a["observation"][2, 0], b["observation"][0, 0])
        first, extra = part.reset(), part.reset()  # the next iteration; a reset with no step between: alike
        assert (first["iteration"] == iteration + 1).all()
        assert torch.equal(first["observation"], extra["observation"])
        assert not torch.equal(first["observation"][0], b["observation"][0, 0])


def test_multi_collector_concatenates_the_workers_slices():
    suite = pytest.importorskip("torchrl_hdt.envs.pointmaze").PointMazeSuite(max_episode_steps=4)
    seeds = [5, 6, 7]
    factories = [lambda rows=rows: suite.make_env(0, num_envs=len(rows)).append_transform(EnvSlice(rows.start, seeds))
                 for rows in split_batch(3, 2)]
    collector = make_multi_collector(factories, lambda td: td.set("action", torch.zeros(*td.batch_size, 2)),
                                     frames_per_batch=[8, 4], total_frames=12)
    try:
        data = next(iter(collector))
    finally:
        collector.shutdown()
    single = suite.make_env(0, num_envs=3).append_transform(EnvSlice(0, seeds))
    expected = single.rollout(4, lambda td: td.set("action", torch.zeros(3, 2)))
    assert data.shape == (3, 4) and data["env_index"][:, 0, 0].tolist() == [0, 1, 2]
    assert torch.equal(data["observation"], expected["observation"])
