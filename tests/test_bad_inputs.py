"""Bad input is refused at once with a message naming it (a start on the hardening issue)."""
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.data.collect import collect
from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.train import demo_without_actions, get_pipeline_preset
from torchrl_hdt.train.pipeline import adaptation_tasks, suite_kwargs

TINY = get_pipeline_preset("tiny")


@pytest.mark.parametrize("changes, name", [
    (dict(lfo_train_on="best"), "lfo_train_on"), (dict(imitate_exploration="sometimes"), "imitate_exploration"),
    (dict(eps=1.5), "eps"), (dict(eps=-0.1), "eps"), (dict(context=0), "context"),
    (dict(autocast="maybe"), "autocast"), (dict(lfo_greedy_episodes=2), "lfo_greedy_episodes"),
    (dict(lfo_train_on="improving", lfo_greedy_episodes=0), "lfo_greedy_episodes"),
    (dict(lfo_top_fraction=0.0), "lfo_top_fraction"), (dict(validation_tasks=-3), "validation_tasks"),
    (dict(eval_episodes=0), "eval_episodes"), (dict(lfo_iterations=-1), "lfo_iterations"),
    (dict(batch_per_task=0), "batch_per_task")])
def test_config_refuses_bad_settings(changes, name):
    with pytest.raises(ValueError, match=name):
        TINY.replace(**changes)


@pytest.mark.parametrize("kwargs, match", [
    (dict(goal_observable="no"), "goal_observable"), (dict(max_episode_steps=-5), "max_episode_steps"),
    (dict(colour="red"), "does not take")])
def test_suite_refuses_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        get_suite("pointmaze", **kwargs)


@pytest.mark.parametrize("kwargs, match", [(dict(noise=-0.1), "noise"), (dict(noise=float("nan")), "noise"),
                                           (dict(workers=0), "workers"), (dict(seed=-1), "seed"),
                                           (dict(episodes=0), "episodes")])
def test_collect_refuses_bad_options(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        collect("pointmaze", tmp_path / "d", **({"episodes": 1} | kwargs), progress=False)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("text, match", [("{bad json", "not valid JSON"), ("[1, 2]", "JSON object")])
def test_suite_kwargs_option(text, match):
    with pytest.raises(ValueError, match=match):
        suite_kwargs(SimpleNamespace(suite_kwargs=text, episode_steps=0))
    with pytest.raises(ValueError, match="--episode-steps"):
        suite_kwargs(SimpleNamespace(suite_kwargs="", episode_steps=-1))


def _demo(**changes):
    td = TensorDict(observation=torch.randn(10, 6), return_to_go=torch.ones(10, 1), batch_size=[10])
    for k, v in changes.items():
        if v is None:
            del td[k]
        else:
            td[k] = v
    return td


@pytest.mark.parametrize("changes, match", [
    (dict(return_to_go=torch.full((10, 1), float("nan"))), "'return_to_go' holds NaN"),
    (dict(observation=torch.full((10, 6), float("inf"))), "'observation' holds NaN or inf"),
    (dict(observation=None), "no 'observation'"), (dict(return_to_go=None), "no 'return_to_go'")])
def test_demo_refused_before_it_reaches_a_policy(changes, match):
    with pytest.raises(ValueError, match=match):
        demo_without_actions(_demo(**changes))


def test_float64_demo_is_cast():
    demo = demo_without_actions(_demo(observation=torch.randn(10, 6, dtype=torch.float64)))
    assert demo["observation"].dtype == torch.float32 and "action" not in demo.keys()


@pytest.mark.parametrize("names, match", [("s3_3-g1_1", "is a training task"), ("s9_9-g1_1", "unknown task"),
                                          ("s3_2-g1_1,s3_2-g1_1", "repeats")])
def test_adaptation_tasks(names, match):
    with pytest.raises(ValueError, match=match):
        adaptation_tasks(get_suite("pointmaze"), TINY, names)
    assert adaptation_tasks(get_suite("pointmaze"), TINY, "s3_3-g4_4") == ["s3_3-g4_4"]  # a validation task
    assert len(adaptation_tasks(get_suite("pointmaze"), TINY)) == 10
