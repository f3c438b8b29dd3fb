"""Minari export / import: a tiny PointMaze collection round trip, and a foreign Minari dataset."""
import gymnasium as gym
import numpy as np
import pytest
import torch

minari = pytest.importorskip("minari")
pytest.importorskip("h5py")  # Minari's default storage

from torchrl_hdt.data.collect import collect  # noqa: E402
from torchrl_hdt.data.dataset import EPISODE_KEYS, ExpertDataset  # noqa: E402
from torchrl_hdt.data.minari_io import from_minari, to_minari  # noqa: E402

# Minari asks for an author, a code link, a description and an env spec a generated dataset lacks
pytestmark = pytest.mark.filterwarnings(r"ignore:`\w+` is set to None:UserWarning", "ignore:env_spec is None:UserWarning")
TASKS = ["s3_3-g1_1", "s3_3-g1_2", "s3_2-g1_1"]  # two training tasks, one test task


@pytest.fixture(autouse=True)
def minari_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


@pytest.fixture(scope="module")
def expert(tmp_path_factory):
    root = tmp_path_factory.mktemp("expert")
    collect("pointmaze", root, episodes=2, demos=1, tasks=TASKS, suite_kwargs={"max_episode_steps": 10},
            progress=False)
    return ExpertDataset(root)


def test_round_trip_restores_the_dataset(expert, tmp_path):
    exported = to_minari(expert, "hdt/pointmaze-tiny-v0")
    assert exported.total_episodes == 2 * 2 + 3  # episodes of the training tasks, then every task's demo
    assert exported.total_steps == 7 * 10
    assert str(tmp_path / "minari") in str(exported.storage.data_path)  # nothing outside tmp_path
    back = from_minari("hdt/pointmaze-tiny-v0", tmp_path / "back")
    assert back.meta == expert.meta and back.is_complete()
    assert (tmp_path / "back" / "stats.json").read_text() == (expert.root / "stats.json").read_text()
    for task in expert.tasks():
        parts = ("episodes", "demos") if task.split == "train" else ("demos",)
        for part in parts:
            want, got = (getattr(d, part)(task) for d in (expert, back))
            for key in EPISODE_KEYS:
                assert torch.equal(want[key], got[key]), (task.name, part, key)
    back.verify()  # manifests and hashes written as collect writes them
    with pytest.raises(ValueError, match="exists already"):
        to_minari(expert, "hdt/pointmaze-tiny-v0")
    with pytest.raises(FileExistsError, match="holds a dataset already"):
        from_minari("hdt/pointmaze-tiny-v0", tmp_path / "back")


def _foreign(dataset_id, lengths, rng):
    from minari.data_collector import EpisodeBuffer

    buffers = [EpisodeBuffer(observations=rng.normal(size=(n + 1, 3)).astype(np.float32),
                             actions=rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
                             rewards=np.ones(n), terminations=np.eye(n, dtype=bool)[-1],
                             truncations=np.zeros(n, dtype=bool), infos={}) for n in lengths]
    return minari.create_dataset_from_buffers(
        dataset_id, buffers, observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
        action_space=gym.spaces.Box(-1, 1, (2,), np.float32))


def test_a_foreign_dataset_becomes_one_task(tmp_path):
    rng = np.random.default_rng(0)
    data = _foreign("other/toy-v0", [5, 5, 5], rng)
    got = from_minari(data, tmp_path / "toy", task="toy", demos=1)
    assert [t.name for t in got.tasks("train")] == ["toy"] and got.episode_length == 5
    assert got.episodes("toy").shape == (2, 5) and got.demos("toy").shape == (1, 5)
    first = next(data.iterate_episodes())
    assert torch.equal(got.demos("toy")["observation"][0], torch.as_tensor(first.observations[:-1]))
    assert got.demos("toy")["return_to_go"][0, :, 0].tolist() == [5.0, 4.0, 3.0, 2.0, 1.0]
    assert got.meta["suite"] == "minari:other/toy-v0" and "obs_loc" in got.stats
    with pytest.raises(ValueError, match=r"episodes of lengths \[4, 5\]"):
        from_minari(_foreign("other/ragged-v0", [5, 4], rng), tmp_path / "ragged")
    with pytest.raises(ValueError, match=r"demos must be in \[1, 3\)"):
        from_minari(data, tmp_path / "toy2", demos=3)
