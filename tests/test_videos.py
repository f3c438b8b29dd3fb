"""Rollout videos: a PointMaze episode recorded through VideoRecorder into the run's logger."""
import gc

import pytest
import torch

from torchrl_hdt.envs.pointmaze import PointMazeSuite
from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
from torchrl_hdt.record.loggers import make_logger
from torchrl_hdt.record.videos import key_frames, record_episodes

STEPS, SIZE = 8, 32


@pytest.fixture(scope="module")
def actor():
    return make_dt_actor(DecisionTransformer(6, 2, embed_dim=16, n_layers=1, n_heads=1)).eval()


def test_a_pointmaze_episode_is_written_as_a_video(actor, tmp_path):
    logger = make_logger("csv", tmp_path, "logs")
    frames = record_episodes(PointMazeSuite(), "s3_2-g1_1", actor, 1.0, logger, "before", seeds=(0, 1),
                             context=4, render_size=SIZE, max_steps=STEPS)
    assert frames.shape == (2, STEPS + 1, SIZE, SIZE, 3) and frames.dtype == torch.uint8
    assert frames.float().std() > 0  # a rendered maze, not a blank frame
    written = sorted(p.name for p in (tmp_path / "logs" / "videos").iterdir())
    ext = "mp4" if logger.video_format == "mp4" else "pt"
    assert written == [f"before_0.{ext}", f"before_1.{ext}"]
    if ext == "pt":  # without torchcodec, CSVLogger keeps the video as its frames [1, T, C, H, W]
        video = torch.load(tmp_path / "logs" / "videos" / "before_1.pt")
        assert torch.equal(video[0].permute(0, 2, 3, 1), frames[1])


def test_the_same_seed_records_the_same_episode(actor):
    suite = PointMazeSuite()
    a, b = (record_episodes(suite, "s3_2-g1_1", actor, 1.0, None, "x", seeds=(3,), context=4, render_size=SIZE,
                            max_steps=4) for _ in range(2))
    c = record_episodes(suite, "s3_2-g1_1", actor, 1.0, None, "x", seeds=(4,), context=4, render_size=SIZE,
                        max_steps=4)
    assert torch.equal(a, b) and not torch.equal(a, c)


class _CollectsGarbage(torch.nn.Module):
    """A window actor that runs the garbage collector before every step, where a long run's
    collections may fall."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor

    def forward(self, td):
        gc.collect()
        return self.actor(td)


def test_a_closed_env_collected_mid_episode_leaves_the_next_video_intact(actor):
    """gymnasium leaves a closed env's MuJoCo render context to the garbage collector, which then
    freed the framebuffers of the renderer current at that moment: black frames from the second
    step on (seen only after hundreds of tests, when a collection fell inside an episode)."""
    suite = PointMazeSuite()
    gc.disable()  # the first env's garbage is collected inside the second episode, nowhere else
    try:
        record_episodes(suite, "s3_2-g1_1", actor, 1.0, None, "x", seeds=(3,), context=4, render_size=SIZE,
                        max_steps=2)
        frames = record_episodes(suite, "s3_2-g1_1", _CollectsGarbage(actor), 1.0, None, "x", seeds=(3,),
                                 context=4, render_size=SIZE, max_steps=4)
    finally:
        gc.enable()
    assert (frames.flatten(2).sum(-1) > 0).all(), "a black frame"


def test_key_frames_and_bad_inputs(actor):
    frames = torch.arange(7, dtype=torch.uint8).view(1, 7, 1, 1, 1).expand(2, 7, 2, 2, 3)
    assert key_frames(frames, 3)[1, :, 0, 0, 0].tolist() == [0, 3, 6]
    with pytest.raises(ValueError, match="frames must be"):
        key_frames(frames[0], 3)
    with pytest.raises(ValueError, match="seeds must name"):
        record_episodes(PointMazeSuite(), 0, actor, 1.0, None, "x", seeds=())
