"""Transitions ``(s, a, r, s')`` from whole episodes, in a TorchRL replay buffer.

The offline baselines learn from transitions where the DT learns from windows: every step of an
expert episode ``[E, T]`` but the last becomes one transition, its ``("next", "observation")`` the
next step's observation (the last step has none stored: episodes end by truncation, so it is
dropped). ``("next", "terminated")`` is read where the episodes carry it (online episodes) and is
``False`` otherwise (the stored expert episodes are truncated, never terminated).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> episodes = TensorDict({"observation": torch.arange(6.0).reshape(1, 3, 2),
    ...                        "action": torch.zeros(1, 3, 1), ("next", "reward"): torch.ones(1, 3, 1)},
    ...                       batch_size=[1, 3])
    >>> t = episode_transitions(episodes)
    >>> t["observation"].tolist(), t["next", "observation"].tolist()
    ([[0.0, 1.0], [2.0, 3.0]], [[2.0, 3.0], [4.0, 5.0]])
    >>> buffer = transition_buffer(t, batch_size=4)
    >>> buffer.sample()["next", "terminated"].shape
    torch.Size([4, 1])
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

__all__ = ["episode_transitions", "transition_buffer"]


def episode_transitions(episodes: TensorDictBase) -> TensorDict:
    """The ``E * (T - 1)`` transitions of whole episodes ``[E, T]`` (see the module docstring)."""
    if episodes.batch_dims != 2 or episodes.shape[1] < 2:
        raise ValueError(f"expected whole episodes [E, T] with T >= 2, got {tuple(episodes.shape)}")
    obs, reward = episodes["observation"].float(), episodes["next", "reward"].float()
    terminated = episodes.get(("next", "terminated"), None)
    if terminated is None:
        terminated = torch.zeros(reward.shape, dtype=torch.bool)
    terminated = terminated[:, :-1].reshape(reward[:, :-1].shape).bool()
    out = TensorDict({"observation": obs[:, :-1], "action": episodes["action"][:, :-1].float(),
                      ("next", "observation"): obs[:, 1:], ("next", "reward"): reward[:, :-1],
                      ("next", "terminated"): terminated, ("next", "done"): terminated.clone()},
                     batch_size=[episodes.shape[0], episodes.shape[1] - 1])
    return out.reshape(-1)


def transition_buffer(transitions: TensorDictBase | None = None, batch_size: int = 256,
                      capacity: int | None = None) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` (uniform sampling with replacement) holding ``transitions``.

    Args:
        transitions: what to store now (``None``: an empty buffer to extend, e.g. online).
        batch_size: transitions per ``sample()``.
        capacity: most transitions kept (default: those given).
    """
    if capacity is None:
        if transitions is None:
            raise ValueError("an empty transition buffer needs a capacity")
        capacity = transitions.shape[0]
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=batch_size)
    if transitions is not None:
        buffer.extend(transitions)
    return buffer
