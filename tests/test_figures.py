"""The environment-visualisation figure: key frames of two methods on test tasks, from tiny frames."""
import pytest
import torch

from torchrl_hdt.record.videos import key_frames
from torchrl_hdt.train.figures import plot_key_frames, plot_online_returns, stored_key_frames
from torchrl_hdt.train.runner import TaskResult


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


def _lfo(task: str, seed: int, greedy: list) -> TaskResult:
    online = [{"episodes": 10 * (i + 1), "return": g - 1.0, "greedy_return": g} for i, g in enumerate(greedy)]
    return TaskResult(task, seed, "meta-lfo", 0.0, 0.5, greedy[0], greedy[-1], online=online)


def test_online_returns_have_a_panel_per_task(tmp_path):
    import matplotlib.image

    results = {"HDT": [_lfo(t, s, [1.0, 3.0, 2.0]) for t in "abcdefg" for s in (0, 1)],
               "HDT-Rand": [_lfo(t, 0, [1.0, 0.5]) for t in "ab"]}
    image = matplotlib.image.imread(plot_online_returns(results, tmp_path / "r.png", "meta-LfO"))
    wide = matplotlib.image.imread(plot_online_returns({"HDT": results["HDT"][:2]}, tmp_path / "one.png", "x"))
    assert image.shape[0] > wide.shape[0]  # 7 tasks: two rows of panels, one task: one


def test_online_returns_refuse_results_without_a_history(tmp_path):
    with pytest.raises(ValueError, match="no result has an online history"):
        plot_online_returns({"HDT": [TaskResult("a", 0, "meta-lfo", 0.0, 0.0)]}, tmp_path / "r.png", "x")
