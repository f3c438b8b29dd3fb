"""The on-disk dataset layout: round trip, returns-to-go, atomicity, statistics, errors."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.data.dataset import (EPISODE_KEYS, OBS_SCALE_MIN, ExpertDataset, compute_stats,
                                      episode_layout, return_to_go, write_task)
from torchrl_hdt.io import write_json

T, OBS, ACT = 7, 3, 2


def rollouts(n, obs_offset=0.0, reward=None):
    """Stacked fake ``env.rollout`` outputs [n, T] (with extra keys the layout must drop)."""
    done = torch.zeros(n, T, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict({
        "observation": torch.randn(n, T, OBS) + obs_offset,
        "expert_observation": torch.randn(n, T, OBS + 3),
        "action": torch.rand(n, T, ACT) * 2 - 1,
        "next": {"reward": torch.randn(n, T, 1) if reward is None else reward,
                 "done": done, "success": torch.rand(n, T, 1) > 0.5,
                 "observation": torch.randn(n, T, OBS)},
    }, [n, T])


def make_dataset(root, tasks=(("a", "train"), ("b", "train"), ("c", "test")), episodes=4, demos=2):
    meta = {"format_version": 1, "suite": "toy", "suite_kwargs": {}, "episodes": episodes,
            "demos": demos, "noise": 0.1, "seed": 0, "obs_dim": OBS, "act_dim": ACT,
            "episode_length": T, "task_names": None,
            "tasks": [{"task_id": i, "name": n, "split": s} for i, (n, s) in enumerate(tasks)]}
    write_json(root / "meta.json", meta)
    return meta


def test_round_trip_is_exact(tmp_path):
    meta = make_dataset(tmp_path)
    raw = rollouts(4)
    layout = episode_layout(raw)
    write_task(tmp_path, "episodes", "a", layout)
    data = ExpertDataset(tmp_path)
    loaded = data.episodes("a")
    assert loaded.batch_size == torch.Size([4, T])
    assert set(loaded.keys(True, True)) == set(EPISODE_KEYS)
    for key in EPISODE_KEYS:
        assert loaded[key].dtype == layout[key].dtype, key
        assert torch.equal(loaded[key], layout[key]), key
    assert torch.equal(loaded["observation"], raw["observation"])  # the agent's view, untouched
    assert torch.equal(loaded["action"], raw["action"])
    assert loaded["observation"].dtype == torch.float32 and loaded["timestep"].dtype == torch.int64
    assert torch.equal(loaded["timestep"], torch.arange(T).expand(4, T))
    assert data.meta == meta
    assert [t.name for t in data.tasks("train")] == ["a", "b"] and data.tasks("test")[0].task_id == 2
    assert "suite='toy'" in repr(data) and "complete=0/3" in repr(data)
    assert not list((tmp_path / "episodes").glob(".*"))  # no temporary left behind


def test_return_to_go_is_reverse_cumsum(tmp_path):
    reward = torch.randn(3, T, 1) * 100
    layout = episode_layout(rollouts(3, reward=reward))
    expected = torch.tensor([[[sum(reward[e, i:, 0].double().tolist())] for i in range(T)]
                             for e in range(3)], dtype=torch.float64)
    torch.testing.assert_close(layout["return_to_go"].double(), expected, rtol=1e-6, atol=1e-4)
    assert torch.equal(layout["return_to_go"], return_to_go(reward))
    torch.testing.assert_close(layout["return_to_go"][:, 0], reward.sum(1))
    torch.testing.assert_close(layout["return_to_go"][:, -1], reward[:, -1])


def test_return_to_go_equals_the_former_float64_reverse_cumsum():
    reward = torch.rand(4, 500, 1) * 10  # long dense episodes, as Meta-World's
    former = reward.double().flip(-2).cumsum(-2).flip(-2).to(reward.dtype)  # the hand-written version
    assert torch.equal(return_to_go(reward), former)
    assert torch.equal(return_to_go(reward[0]), former[0])  # one episode [T, 1]


def test_layout_rejects_episodes_that_end_early():
    raw = rollouts(2)
    raw["next", "done"][1, 3] = True
    with pytest.raises(ValueError, match="truncation"):
        episode_layout(raw)
    raw = rollouts(2)
    raw["next", "done"][0, -1] = False
    with pytest.raises(ValueError, match="last step"):
        episode_layout(raw)


def test_stats_come_from_training_episodes_only(tmp_path):
    make_dataset(tmp_path)
    train = {n: episode_layout(rollouts(4, obs_offset=o, reward=torch.full((4, T, 1), r)))
             for n, o, r in (("a", 0.0, 1.0), ("b", 2.0, -3.0))}
    for name, td in train.items():
        write_task(tmp_path, "episodes", name, td)
        # demos, of training tasks too, are far off and have larger returns: they must not count
        write_task(tmp_path, "demos", name,
                   episode_layout(rollouts(2, obs_offset=50.0, reward=torch.full((2, T, 1), 99.0))))
    write_task(tmp_path, "demos", "c",
               episode_layout(rollouts(2, obs_offset=-100.0, reward=torch.full((2, T, 1), 500.0))))
    data = ExpertDataset(tmp_path)
    stats = compute_stats(data)
    obs = torch.cat([td["observation"].reshape(-1, OBS) for td in train.values()]).double()
    torch.testing.assert_close(torch.tensor(stats["obs_loc"], dtype=torch.float64), obs.mean(0))
    torch.testing.assert_close(torch.tensor(stats["obs_scale"], dtype=torch.float64),
                               obs.std(0, unbiased=False).clamp_min(OBS_SCALE_MIN))
    everything = torch.cat([obs, data.demos("c")["observation"].reshape(-1, OBS).double()])
    assert (everything.mean(0) - obs.mean(0)).abs().min() > 10  # the case where it would differ
    assert stats["return_scale"] == pytest.approx(3.0 * T)  # |b|'s return, not a demo's
    assert stats["tasks"] == ["a", "b"] and stats["transitions"] == 2 * 4 * T
    write_json(tmp_path / "stats.json", stats)
    loaded = ExpertDataset(tmp_path).stats
    assert loaded["obs_loc"].dtype == torch.float32 and loaded["obs_loc"].shape == (OBS,)
    torch.testing.assert_close(loaded["obs_loc"], obs.mean(0).float())


def test_constant_dimension_gets_clamped_scale(tmp_path):
    make_dataset(tmp_path, tasks=(("a", "train"),))
    raw = rollouts(3)
    raw["observation"][..., 1] = 7.0
    write_task(tmp_path, "episodes", "a", episode_layout(raw))
    stats = compute_stats(ExpertDataset(tmp_path))
    assert stats["obs_scale"][1] == OBS_SCALE_MIN and stats["obs_loc"][1] == pytest.approx(7.0)


def test_completeness_and_half_written_tasks(tmp_path):
    make_dataset(tmp_path)
    data = ExpertDataset(tmp_path)
    # what a crash in the middle of writing leaves: a temporary sibling, never the final name
    (tmp_path / "episodes" / ".a.tmp-123").mkdir(parents=True)
    (tmp_path / "episodes" / ".a.tmp-123" / "observation.memmap").write_bytes(b"\0" * 8)
    assert not data.is_complete("a")
    with pytest.raises(FileNotFoundError, match="torchrl_hdt.data.collect"):
        data.episodes("a")
    write_task(tmp_path, "episodes", "a", episode_layout(rollouts(4)))
    assert not data.is_complete("a")  # demos missing
    write_task(tmp_path, "demos", "a", episode_layout(rollouts(2)))
    assert data.is_complete("a") and not data.is_complete("c")
    write_task(tmp_path, "demos", "c", episode_layout(rollouts(2)))
    assert data.is_complete("c")  # test tasks have demos only
    assert not data.is_complete()  # b and stats.json missing
    with pytest.raises(FileNotFoundError, match="stats.json"):
        data.stats
    with pytest.raises(FileExistsError):
        write_task(tmp_path, "demos", "a", episode_layout(rollouts(2)))


def test_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="python -m torchrl_hdt.data.collect"):
        ExpertDataset(tmp_path / "nowhere")
    make_dataset(tmp_path)
    data = ExpertDataset(tmp_path)
    with pytest.raises(ValueError, match="available: a, b, c"):
        data.episodes("zzz")
    with pytest.raises(ValueError, match="demos only"):
        data.episodes("c")
    with pytest.raises(ValueError, match="split"):
        data.tasks("val")
    with pytest.raises(ValueError, match="layout"):
        write_task(tmp_path, "episodes", "a", TensorDict({"observation": torch.zeros(2, T, OBS)}, [2, T]))
    with pytest.raises(ValueError, match="part"):
        write_task(tmp_path, "train", "a", episode_layout(rollouts(1)))

