"""Videos of greedy rollouts, recorded with TorchRL's ``VideoRecorder``.

:func:`record_episodes` runs a window actor (as :func:`~torchrl_hdt.train.evaluate.evaluate`
does, through :class:`~torchrl_hdt.modules.RolloutContext`) for a few episodes in ONE rendered
env of a task: ``suite.make_env(task, render_mode="rgb_array")`` + ``TargetReturn`` +
``PixelRenderTransform`` (the frame of every step under ``"pixels"``) + ``VideoRecorder``, which
writes each episode to the logger as ``<tag>_<episode>`` (see
:func:`~torchrl_hdt.record.loggers.make_logger` for the file each logger writes). It returns the
frames, from which :func:`key_frames` picks a few evenly spaced ones (what the environment
figure, :func:`~torchrl_hdt.train.figures.plot_key_frames`, shows).

MuJoCo needs an OpenGL back-end to render without a display: ``MUJOCO_GL=egl`` (a GPU, or Mesa's
EGL on a CPU) or ``MUJOCO_GL=osmesa``, set before ``mujoco`` is first imported.

Examples:
    >>> frames = torch.arange(10, dtype=torch.uint8).view(1, 10, 1, 1, 1).expand(1, 10, 2, 2, 3)
    >>> key_frames(frames, 4)[0, :, 0, 0, 0].tolist()
    [0, 3, 6, 9]
"""
from __future__ import annotations

from typing import Sequence

import torch
from torchrl.envs import TargetReturn
from torchrl.record import PixelRenderTransform, VideoRecorder

from torchrl_hdt.envs.suite import Suite, seed_episodes
from torchrl_hdt.modules import RolloutContext

__all__ = ["record_episodes", "key_frames"]


@torch.no_grad()
def record_episodes(suite: Suite, task, actor, target_return: float, logger, tag: str,
                    seeds: Sequence[int] = (0,), context: int = 20, render_size: int = 240,
                    max_steps: int | None = None, autocast: bool | str = False) -> torch.Tensor:
    """One greedy episode of ``actor`` per seed in a rendered env of ``task``, each written to
    ``logger`` (any TorchRL logger, or ``None`` to keep the frames only) as video
    ``<tag>_<i>``.

    Args:
        suite, task: what to run.
        actor: a window actor (e.g. ``Adaptation.actor``).
        target_return: the return-to-go to condition on.
        logger: where the videos go.
        tag: the video name.
        seeds: one env seed per episode.
        context: K.
        render_size: frame width and height.
        max_steps: episode length (default: the suite's).
        autocast: as in :func:`~torchrl_hdt.train.evaluate.evaluate`.

    Returns:
        uint8 frames ``[len(seeds), T + 1, H, W, 3]`` (the reset frame first).
    """
    if not seeds:
        raise ValueError("seeds must name at least one episode")
    if not isinstance(tag, str) or not tag:
        raise ValueError(f"tag must be a non-empty string, got {tag!r}")
    steps = max_steps or suite.max_episode_steps
    env = suite.make_env(task, render_mode="rgb_array", render_size=render_size, max_episode_steps=steps)
    recorder = VideoRecorder(logger, tag, skip=1)
    env.append_transform(TargetReturn(float(target_return), mode="reduce", out_keys=["return_to_go"]))
    env.append_transform(PixelRenderTransform(preproc=_frame))
    env.append_transform(recorder)
    policy = RolloutContext(actor, context, suite.obs_dim, suite.act_dim, autocast=autocast)
    was_training = getattr(actor, "training", False)
    if was_training:
        actor.eval()
    episodes = []
    try:
        for i, seed in enumerate(seeds):
            recorder.obs = []  # the frames of the spec check or of the last episode's reset
            seed_episodes(env, [int(seed)])
            policy.reset()
            env.rollout(steps, policy, break_when_any_done=False)
            episodes.append(torch.stack(recorder.obs).permute(0, 2, 3, 1))  # VideoRecorder keeps [C, H, W]
            recorder.dump(step=i)
    finally:
        if was_training:
            actor.train()
        env.close()
    return torch.stack(episodes)


def _frame(array) -> torch.Tensor:
    """A rendered frame as a tensor (MuJoCo's flipped arrays have negative strides torch refuses)."""
    return torch.from_numpy(array.copy())


def key_frames(frames: torch.Tensor, n: int = 5) -> torch.Tensor:
    """``n`` evenly spaced frames (first and last included) of every episode of ``frames``
    ``[E, T, H, W, C]``: ``[E, n, H, W, C]``."""
    if frames.dim() != 5:
        raise ValueError(f"frames must be [episodes, T, H, W, C], got shape {list(frames.shape)}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    index = torch.linspace(0, frames.shape[1] - 1, n).round().long()
    return frames[:, index]
