"""The environment-visualisation figure: key frames of two methods on test tasks, from tiny frames."""
import pytest
import torch

from torchrl_hdt.record.videos import key_frames
from torchrl_hdt.train.figures import plot_key_frames, stored_key_frames


def _frames(value: int, n: int = 4) -> torch.Tensor:
    return key_frames(torch.full((1, 9, 6, 6, 3), value, dtype=torch.uint8), n)[0]


def test_key_frame_figure_has_a_row_per_task_and_method(tmp_path):
    import matplotlib.image

    tasks = ("s1_1-g3_3", "s3_2-g1_1", "s5_6-g1_6")
    frames = {"HDT": {t: _frames(250) for t in tasks}, "HDT-Rand": {t: _frames(5) for t in tasks}}
    path = plot_key_frames(frames, tmp_path / "env.png", "PointMaze test tasks")
    image = matplotlib.image.imread(path)
    assert image.shape[0] > image.shape[1]  # 6 rows of 4 frames: taller than wide
    assert image[..., :3].min() < 0.1  # the dark HDT-Rand frames are drawn


def test_key_frame_figure_refuses_mismatched_inputs(tmp_path):
    with pytest.raises(ValueError, match="every method must show the tasks"):
        plot_key_frames({"HDT": {"a": _frames(1)}, "HDT-Rand": {"b": _frames(1)}}, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"frames\['B'\]\['a'\] must be \[n, H, W, 3\]"):
        plot_key_frames({"A": {"a": _frames(1)}, "B": {"a": _frames(1, 3)}}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="frames must map"):
        plot_key_frames({}, tmp_path / "x.png")


def test_stored_key_frames_read_what_the_runner_keeps(tmp_path):
    frames = torch.randint(0, 255, (2, 6, 4, 4, 3), dtype=torch.uint8)  # 2 recorded episodes
    (tmp_path / "a" / "seed1").mkdir(parents=True)
    torch.save(frames, tmp_path / "a" / "seed1" / "frames-after.pt")
    assert torch.equal(stored_key_frames(tmp_path, ["a"], seed=1, episode=1)["a"], frames[1])
    with pytest.raises(FileNotFoundError, match="no key frames at .*frames-before.pt"):
        stored_key_frames(tmp_path, ["a"], seed=1, when="before")
