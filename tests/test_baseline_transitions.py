"""Transitions from whole episodes: next observations, the dropped last step, termination flags."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.baselines.transitions import episode_transitions, transition_buffer


def episodes(e=2, t=5, terminated=None):
    td = TensorDict({"observation": torch.arange(e * t * 3.0).reshape(e, t, 3), "action": torch.rand(e, t, 2),
                     ("next", "reward"): torch.arange(e * t * 1.0).reshape(e, t, 1)}, batch_size=[e, t])
    if terminated is not None:
        td["next", "terminated"] = terminated
    return td


def test_every_step_but_the_last_becomes_a_transition():
    eps = episodes()
    t = episode_transitions(eps)
    assert t.shape == (2 * 4,)
    assert torch.equal(t["observation"].reshape(2, 4, 3), eps["observation"][:, :-1])
    assert torch.equal(t["next", "observation"].reshape(2, 4, 3), eps["observation"][:, 1:])  # never across episodes
    assert torch.equal(t["next", "reward"].reshape(2, 4, 1), eps["next", "reward"][:, :-1])
    assert not t["next", "terminated"].any() and not t["next", "done"].any()


def test_termination_is_read_where_episodes_carry_it():
    terminated = torch.zeros(2, 5, 1, dtype=torch.bool)
    terminated[1, 2] = True
    t = episode_transitions(episodes(terminated=terminated))
    assert t["next", "terminated"].reshape(2, 4).nonzero().tolist() == [[1, 2]]
    assert torch.equal(t["next", "done"], t["next", "terminated"])


def test_bad_input_fails():
    with pytest.raises(ValueError, match=r"expected whole episodes \[E, T\]"):
        episode_transitions(episodes()[0])
    with pytest.raises(ValueError, match="needs a capacity"):
        transition_buffer()


def test_buffer_samples_stored_transitions():
    t = episode_transitions(episodes())
    buffer = transition_buffer(t, batch_size=32)
    sample = buffer.sample()
    assert sample.shape == (32,)
    stored = {tuple(o.tolist()) for o in t["observation"]}
    assert {tuple(o.tolist()) for o in sample["observation"]} <= stored
    online = transition_buffer(batch_size=4, capacity=100)
    online.extend(t)
    assert len(online) == 8
