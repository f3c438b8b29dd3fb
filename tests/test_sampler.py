"""The multi-task window sampler and the meta-IL demo batch."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.data.dataset import ExpertDataset, episode_layout, write_task
from torchrl_hdt.io import write_json
from torchrl_hdt.data.sampler import MultiTaskSampler, demo_batch, gather_windows

T, OBS, ACT, E, D = 9, 4, 2, 5, 3
TASK_IDS = {"a": 0, "b": 1, "c": 4, "z": 7}  # non-contiguous ids: the batch must carry the suite's ids
DEMO_MARK = 1000


def encoded(task_id, n, demo):
    """Episodes whose values say where they come from: obs = (task id [+1000 for demos], episode,
    step + 1, noise); action = (episode, step + 1); reward 1 per step."""
    step = torch.arange(T).expand(n, T)
    episode = torch.arange(n)[:, None].expand(n, T)
    obs = torch.stack([torch.full((n, T), float(task_id + DEMO_MARK * demo)), episode.float(),
                       step.float() + 1, torch.randn(n, T)], -1)
    done = torch.zeros(n, T, 1, dtype=torch.bool)
    done[:, -1] = True
    return episode_layout(TensorDict({
        "observation": obs, "action": torch.stack([episode.float(), step.float() + 1], -1),
        "next": {"reward": torch.ones(n, T, 1), "done": done, "success": done.clone()}}, [n, T]))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_json(root / "meta.json", {
        "format_version": 1, "suite": "toy", "suite_kwargs": {}, "episodes": E, "demos": D,
        "noise": 0.1, "seed": 0, "obs_dim": OBS, "act_dim": ACT, "episode_length": T, "task_names": None,
        "tasks": [{"task_id": i, "name": n, "split": "test" if n == "z" else "train"}
                  for n, i in TASK_IDS.items()]})
    for name, task_id in TASK_IDS.items():
        if name != "z":
            write_task(root, "episodes", name, encoded(task_id, E, demo=False))
        write_task(root, "demos", name, encoded(task_id, D, demo=True))
    return ExpertDataset(root)


@pytest.mark.parametrize("m,k", [(1, 1), (3, 4), (8, 12)])
def test_shapes_and_dtypes(dataset, m, k):
    batch = MultiTaskSampler(dataset, batch_per_task=m, context=k, seed=0).sample()
    b = 3 * m
    assert batch.batch_size == (b,)
    expected = {"observation": ((b, k, OBS), torch.float32), "action": ((b, k, ACT), torch.float32),
                "return_to_go": ((b, k, 1), torch.float32), "timestep": ((b, k), torch.int64),
                "mask": ((b, k), torch.bool), "task_id": ((b,), torch.int64),
                ("demo", "observation"): ((b, T, OBS), torch.float32),
                ("demo", "return_to_go"): ((b, T, 1), torch.float32),
                ("demo", "timestep"): ((b, T), torch.int64), ("demo", "mask"): ((b, T), torch.bool),
                ("demo", "id"): ((b,), torch.int64)}
    assert set(batch.keys(True, True)) == set(expected)
    for key, (shape, dtype) in expected.items():
        assert batch[key].shape == shape and batch[key].dtype == dtype, key


def test_demo_actions_only_when_asked(dataset):
    assert ("demo", "action") not in MultiTaskSampler(dataset, seed=0).sample().keys(True)
    batch = MultiTaskSampler(dataset, batch_per_task=2, context=3, demo_actions=True, seed=0).sample()
    assert batch["demo", "action"].shape == (6, T, ACT)
    # the demo's actions are those of the demo (episode index, step + 1)
    assert torch.equal(batch["demo", "action"][..., 0], batch["demo", "observation"][..., 1])


def test_exactly_m_windows_per_task_in_task_order(dataset):
    m = 5
    batch = MultiTaskSampler(dataset, batch_per_task=m, context=4, seed=1).sample()
    assert batch["task_id"].tolist() == [0] * m + [1] * m + [4] * m
    valid = batch["mask"]
    # each window comes from its own task's episodes
    assert torch.equal(batch["observation"][..., 0][valid],
                       batch["task_id"][:, None].expand_as(valid)[valid].float())


def test_windows_are_consecutive_and_left_padded(dataset):
    k = 6
    sampler = MultiTaskSampler(dataset, batch_per_task=400, context=k, seed=2)
    batch = sampler.sample()
    mask, obs = batch["mask"], batch["observation"]
    end = obs[:, -1, 2].long() - 1  # the last entry is always real: it is step t
    assert mask[:, -1].all()
    n_pad = (~mask).sum(1)
    assert torch.equal(n_pad, (k - 1 - end).clamp_min(0))
    assert (n_pad > 0).any() and (n_pad == k - 1).any() and (n_pad == 0).any()
    # padding on the left only, values zero
    assert torch.equal(mask, torch.arange(k).expand_as(mask) >= n_pad[:, None])
    for key in ("observation", "action", "return_to_go"):
        assert (batch[key][~mask] == 0).all(), key
    assert (batch["timestep"][~mask] == 0).all()
    # real entries: steps t-K+1 .. t of one episode, timestep = step, rtg = T - step (reward 1)
    expected_step = end[:, None] - (k - 1) + torch.arange(k)
    assert torch.equal(batch["timestep"][mask], expected_step[mask])
    assert torch.equal(obs[..., 2][mask], expected_step[mask].float() + 1)
    assert torch.equal(batch["action"][..., 1][mask], expected_step[mask].float() + 1)
    assert torch.equal(batch["return_to_go"][..., 0][mask], (T - expected_step[mask]).float())
    episode = obs[:, -1:, 1].expand_as(mask)
    assert torch.equal(obs[..., 1][mask], episode[mask])
    assert torch.equal(batch["action"][..., 0][mask], episode[mask])
    # all episodes and all end steps get drawn
    assert set(end.tolist()) == set(range(T)) and set(obs[:, -1, 1].long().tolist()) == set(range(E))


def test_demos_belong_to_the_samples_task(dataset):
    batch = MultiTaskSampler(dataset, batch_per_task=64, context=3, seed=3).sample()
    demo_obs = batch["demo", "observation"]
    assert torch.equal(demo_obs[..., 0], (batch["task_id"][:, None] + DEMO_MARK).float().expand(-1, T))
    assert batch["demo", "mask"].all()
    assert torch.equal(batch["demo", "timestep"], torch.arange(T).expand(len(batch), T))
    assert torch.equal(demo_obs[..., 2], torch.arange(1.0, T + 1).expand(len(batch), T))
    # one demo per task and batch, shared by its M windows (Algorithm 1); every demo gets drawn
    per_task = demo_obs[:, 0, 1].reshape(3, 64)
    assert (per_task == per_task[:, :1]).all()
    sampler = MultiTaskSampler(dataset, batch_per_task=2, context=3, seed=3)
    assert {int(sampler.sample()["demo", "observation"][0, 0, 1]) for _ in range(40)} == set(range(D))


def test_tasks_argument_seed_and_errors(dataset):
    sampler = MultiTaskSampler(dataset, tasks=["c", 0], batch_per_task=2, context=3, seed=5)
    assert sampler.sample()["task_id"].tolist() == [4, 4, 0, 0] and sampler.batch_size == 4
    a = MultiTaskSampler(dataset, batch_per_task=4, context=3, seed=7).sample()
    b = MultiTaskSampler(dataset, batch_per_task=4, context=3, seed=7).sample()
    assert (a == b).all()
    assert "tasks=3" in repr(MultiTaskSampler(dataset, seed=0))
    with pytest.raises(ValueError, match="available"):
        MultiTaskSampler(dataset, tasks=["nope"])
    with pytest.raises(ValueError, match="demos only"):
        MultiTaskSampler(dataset, tasks=["z"])


def test_demo_batch_meta_il(dataset):
    demo = dataset.demos("z")[1]  # one demonstration [T]
    batch = demo_batch(demo, batch_size=32, context=4, task_id=7, generator=torch.Generator().manual_seed(0))
    assert batch.batch_size == (32,) and batch["task_id"].tolist() == [7] * 32
    assert ("demo", "action") not in batch.keys(True)
    assert batch["action"].shape == (32, 4, ACT) and batch["demo", "observation"].shape == (32, T, OBS)
    mask = batch["mask"]
    # windows and the paired demo are that one demonstration
    assert (batch["observation"][..., 1][mask] == 1).all() and (batch["demo", "observation"][..., 1] == 1).all()
    assert (batch["observation"][..., 0][mask] == 7 + DEMO_MARK).all()
    assert (batch["observation"][~mask] == 0).all()
    with_actions = demo_batch(dataset.demos("z"), 8, 4, demo_actions=True)
    src = with_actions["demo", "observation"][:, 0, 1]  # which of the D demos each window pairs with
    assert torch.equal(with_actions["demo", "action"][:, 0, 0], src)
    win = with_actions["observation"][..., 1][with_actions["mask"]]
    assert torch.equal(win, src[:, None].expand_as(with_actions["mask"])[with_actions["mask"]])


def test_gather_windows_longer_context_than_episode():
    eps = TensorDict({"x": torch.arange(1.0, 4.0).reshape(1, 3, 1)}, [1, 3])
    w = gather_windows(eps, torch.tensor([0]), torch.tensor([2]), context=5)
    assert w["x"][0, :, 0].tolist() == [0, 0, 1, 2, 3] and w["mask"][0].tolist() == [False] * 2 + [True] * 3


def test_demo_ids_identify_demos(dataset):
    batch = MultiTaskSampler(dataset, batch_per_task=4, context=3, seed=0).sample()
    ids, obs = batch["demo", "id"], batch["demo", "observation"]
    for i in range(len(ids)):
        for j in range(len(ids)):
            assert bool(ids[i] == ids[j]) == torch.equal(obs[i], obs[j])


def test_demos_from_episodes_too(dataset):
    """``demos_from="demos+episodes"``: a window's demo is any of its task's D demos or E episodes
    (every one drawn), never another task's; the default draws demos only."""
    sampler = MultiTaskSampler(dataset, batch_per_task=2, context=3, demos_from="demos+episodes", seed=1)
    batches = [sampler.sample() for _ in range(100)]
    obs = torch.cat([b["demo", "observation"] for b in batches])
    source = obs[:, 0, 0] - torch.cat([b["task_id"] for b in batches]).float()  # DEMO_MARK: a demo; 0: an episode
    assert set(source.tolist()) == {0.0, DEMO_MARK}
    drawn = {(int(s), int(i)) for s, i in zip(source, obs[:, 0, 1])}
    assert drawn == {(DEMO_MARK, i) for i in range(D)} | {(0, i) for i in range(E)}
    ids = torch.cat([b["demo", "id"] for b in batches])  # equal ids are the same sequence
    assert all(bool(ids[i] == ids[j]) == torch.equal(obs[i], obs[j]) for i in range(60) for j in range(60))
    assert ("demo", "action") not in batches[0].keys(True)
    default = MultiTaskSampler(dataset, batch_per_task=64, context=3, seed=1).sample()
    assert (default["demo", "observation"][:, 0, 0] - default["task_id"] == DEMO_MARK).all()
    with pytest.raises(ValueError, match="demos_from"):
        MultiTaskSampler(dataset, demos_from="episodes")


def test_demo_crop_gives_suffixes_timed_from_zero_shared_by_a_tasks_windows(dataset):
    """``demo_crop=0.5``: each task's demo of a batch starts at a step in [0, T // 2] (its obs
    step mark), is timed from 0, masked after its last step, the same for the task's M windows;
    every start gets drawn; the windows are as without it; 0 gives the whole demos."""
    crop = MultiTaskSampler(dataset, batch_per_task=4, context=3, seed=2, demo_crop=0.5)
    starts = set()
    for _ in range(60):
        batch = crop.sample()
        obs, mask = batch["demo", "observation"], batch["demo", "mask"]
        start = obs[:, 0, 2].long() - 1  # the step mark is step + 1
        starts |= set(start.tolist())
        assert (start.reshape(3, 4) == start.reshape(3, 4)[:, :1]).all()  # one suffix per task
        assert torch.equal(mask.sum(-1), T - start) and torch.equal(batch["demo", "timestep"][0], torch.arange(T))
        valid = torch.arange(T)[None] < (T - start)[:, None]
        assert torch.equal(mask, valid)
        assert torch.equal(obs[..., 2][mask], (torch.arange(T)[None] + start[:, None] + 1).float()[mask])
        assert torch.equal(obs[..., 0], (batch["task_id"][:, None] + DEMO_MARK).float().expand(-1, T))
    assert starts == set(range(T // 2 + 1))
    whole = MultiTaskSampler(dataset, batch_per_task=4, context=3, seed=2).sample()
    assert whole["demo", "mask"].all() and (whole["demo", "observation"][:, 0, 2] == 1).all()
    assert "demo_crop=0.5" in repr(crop)
    with pytest.raises(ValueError, match="demo_crop"):
        MultiTaskSampler(dataset, demo_crop=1.0)
