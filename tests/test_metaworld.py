"""Tests of the Meta-World suite (torchrl_hdt/envs/metaworld.py) and the expert report.

The first run builds ``metaworld.ML45(seed=0)`` (about 40 s) and caches it on disk; later runs take
about 20 s.
"""
import pickle
import re
from pathlib import Path

import metaworld
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from torchrl_hdt.envs.metaworld import MetaWorldSuite, _load_benchmark
from torchrl_hdt.envs.expert_quality import expert_quality
from torchrl_hdt.envs.suite import get_suite, seed_episodes
from torchrl_hdt.train.protocol import task_splits

ML45_TEST = ["bin-picking-v3", "box-close-v3", "hand-insert-v3", "door-lock-v3", "door-unlock-v3"]


@pytest.fixture(scope="module")
def suite():
    return get_suite("metaworld-ml45", max_episode_steps=50)


def test_ml45_task_table(suite):
    bench = _load_benchmark("ML45", None, 0)
    assert isinstance(bench, metaworld.ML45)
    tasks = suite.tasks
    assert [t.task_id for t in tasks] == list(range(50))
    assert [t.name for t in tasks] == list(bench.train_classes) + list(bench.test_classes)
    assert [t.name for t in suite.tasks_in("test")] == ML45_TEST
    assert len(suite.tasks_in("train")) == 45 and all(t.split == "train" for t in tasks[:45])
    assert all(t.params["env_name"] == t.name for t in tasks)
    variations = suite.variations("door-lock-v3")
    assert len(variations) == 50 and all(v.env_name == "door-lock-v3" for v in variations)
    assert variations == [t for t in bench.test_tasks if t.env_name == "door-lock-v3"]


def test_ml1_registry():
    suite = get_suite("metaworld-ml1", task_name="reach-v3")
    assert [(t.name, t.split) for t in suite.tasks] == [("reach-v3", "train"), ("reach-v3:test", "test")]
    assert suite.variations("reach-v3") != suite.variations("reach-v3:test")
    with pytest.raises(ValueError, match="unknown metaworld task"):
        get_suite("metaworld-ml1", task_name="no-such-task-v3")


def test_unknown_task_raises(suite):
    with pytest.raises(ValueError, match="unknown task"):
        suite.make_env("no-such-task-v3")
    with pytest.raises(ValueError, match="unknown task"):
        suite.make_expert(50)
    with pytest.raises(ValueError, match="variation"):
        suite.make_env("reach-v3", variation=50)


def test_observations_specs_and_episode_length(suite):
    env = suite.make_env("reach-v3", seed=0)
    td = env.rollout(1000)  # random actions; stops at the episode's end
    assert td.shape == (50,)
    for key in ("observation", "expert_observation"):
        assert td[key].shape == (50, 39) and td[key].dtype == torch.float32
    assert (td["observation"][..., 36:39] == 0).all()
    assert (td["expert_observation"][..., 36:39] != 0).all()
    assert torch.equal(td["observation"][..., :36], td["expert_observation"][..., :36])
    assert td["next", "success"].shape == (50, 1) and td["next", "success"].dtype == torch.bool
    assert td["next", "reward"].shape == (50, 1)
    assert td["step_count"].squeeze(-1).tolist() == list(range(50))
    done = td["next", "done"].squeeze(-1)
    assert not done[:-1].any() and done[-1] and td["next", "truncated"][-1].item()
    assert not td["next", "terminated"].any()


def test_episodes_longer_than_metaworld_horizon(suite):
    env = suite.make_env("reach-v3", seed=0, max_episode_steps=510)  # metaworld's own horizon is 500
    assert env.rollout(600).shape == (510,)


def test_variations(suite):
    fixed = suite.make_env("push-v3", seed=0, variation=7)
    first = [fixed.reset()["expert_observation"] for _ in range(3)]
    assert all(torch.equal(first[0], o) for o in first)
    drawn = [suite.make_env("push-v3", seed=0).reset()["expert_observation"] for _ in range(2)]
    assert torch.equal(drawn[0], drawn[1])  # same seed, same draw
    env = suite.make_env("push-v3", seed=0)
    resets = torch.stack([env.reset()["expert_observation"] for _ in range(4)])
    assert len(torch.unique(resets[:, 36:39], dim=0)) > 1  # a new goal at reset


def test_one_goal_per_task(suite):
    """goals="per-task": every reset of a task, any seed, any batch, runs its first goal variation."""
    one_goal = get_suite("metaworld-ml45-one-goal", max_episode_steps=50)
    assert one_goal.name == "metaworld-ml45-one-goal" and one_goal.goals == "per-task"
    assert [t.name for t in one_goal.tasks] == [t.name for t in suite.tasks]
    goals = []
    for seed in (0, 1, 2):  # different episode seeds, batched envs too: one goal, the first variation's
        env = one_goal.make_env("push-v3", seed=seed, num_envs=2)
        goals += [td["expert_observation"][:, 36:39] for td in (env.reset(), env.reset())]
    goals = torch.cat(goals)
    assert torch.equal(goals, goals[:1].expand_as(goals))
    pinned = suite.make_env("push-v3", variation=0).reset()
    assert torch.equal(goals[0], pinned["expert_observation"][36:39])
    # a variation given still wins over the suite's
    other = one_goal.make_env("push-v3", seed=0, variation=7).reset()["expert_observation"][36:39]
    assert not torch.equal(other, goals[0])
    assert MetaWorldSuite("ML10", goals="per-task").name == "metaworld-ml10-one-goal"
    with pytest.raises(ValueError, match="goals must be one of"):
        MetaWorldSuite("ML45", goals="per-demo")


def _object_files(env_cls) -> set[str]:
    """The model file of a metaworld env and the object assets it includes (shared ones left out)."""
    path = env_cls().model_name
    included = re.findall(r'include file="([^"]+)"', Path(path).read_text())
    return {Path(path).name} | {Path(i).name for i in included
                                if "objects/assets" in i and "dependencies" not in i and "xyz_base" not in i}


def test_novel_objects_validation_set(suite):
    """ML45's "novel-objects" validation tasks: no training task left in train has their model file or
    any of their objects (as 4 of the 5 test envs have none a training task has)."""
    bench = _load_benchmark("ML45", None, 0)
    held = suite.validation_sets["novel-objects"]
    assert len(held) == 9 and set(held) <= set(bench.train_classes)
    rest = set().union(*(_object_files(c) for n, c in bench.train_classes.items() if n not in held))
    assert all(not _object_files(bench.train_classes[n]) & rest for n in held)
    novel_tests = [n for n, c in bench.test_classes.items() if not _object_files(c) & rest]
    assert novel_tests == [n for n in ML45_TEST if n != "hand-insert-v3"]  # its table with a hole is sweep-into's
    drawn = [t.name for t in task_splits(suite)["validation"]]
    assert {"door-open-v3", "drawer-close-v3", "faucet-open-v3"} <= set(drawn)  # the draw holds out siblings:
    assert {"door-close-v3", "drawer-open-v3", "faucet-close-v3"} <= set(bench.train_classes) - set(drawn)
    assert get_suite("metaworld-ml45-one-goal").validation_sets == suite.validation_sets
    assert MetaWorldSuite("ML10").validation_sets == {}


@pytest.mark.parametrize("kind", ["flat", "feature_dim"])
def test_episode_success_criterion(suite, kind):
    def crit(rewards, successes):
        reward = torch.tensor(rewards, dtype=torch.float32)
        success = torch.tensor(successes)
        if kind == "feature_dim":
            reward, success = reward.unsqueeze(-1), success.unsqueeze(-1)
        return suite.episode_success(reward, success).tolist()

    t = 200
    six = [i < 6 for i in range(t)]
    five = [i < 5 for i in range(t)]
    assert crit([[1.6] * t], [six]) == [True]  # 320 and 6 success steps
    assert crit([[1.5] * t], [six]) == [False]  # return exactly 300
    assert crit([[10.0] * t], [five]) == [False]  # exactly 5 success steps
    assert crit([[1.6] * t, [1.5] * t, [0.0] * t], [six, six, [True] * t]) == [True, False, False]


@pytest.mark.parametrize("name", ["reach-v3", "door-lock-v3"])
def test_expert_succeeds(name):
    suite = MetaWorldSuite(max_episode_steps=200)
    env = suite.make_env(name, seed=0, variation=0)
    td = env.rollout(200, suite.make_expert(name))
    assert td["action"].dtype == torch.float32 and td["action"].abs().max() <= 1
    assert suite.episode_success(td["next", "reward"], td["next", "success"]).item()


def test_expert_needs_the_goal(suite):
    """reach's expert reads the goal: fed the agent observation (goal zeroed) it acts differently."""
    env = suite.make_env("reach-v3", seed=0, variation=0)
    expert = suite.make_expert("reach-v3")
    td = env.reset()
    blind = td.clone().set("expert_observation", td["observation"])
    assert not torch.allclose(expert(td)["action"], expert(blind)["action"])


def test_patched_press_expert_beats_raw_policy():
    patched = MetaWorldSuite(max_episode_steps=200)
    raw = MetaWorldSuite(max_episode_steps=200, patched_experts=False)
    results = []
    for s in (patched, raw):
        td = s.make_env("button-press-v3", seed=0, variation=0).rollout(200, s.make_expert("button-press-v3"))
        results.append(s.episode_success(td["next", "reward"], td["next", "success"]).item())
    assert results == [True, False]  # metaworld's policy: return about 205 < 300


def test_serial_env_and_collector(suite):
    env = SerialEnv(2, [suite.env_factory("door-lock-v3", seed=0), suite.env_factory("reach-v3", seed=1)])
    expert = suite.make_expert("door-lock-v3")
    td = env.rollout(60, expert)
    assert td.shape == (2, 50)
    assert td["next", "success"].shape == (2, 50, 1)
    env.close()
    collector = Collector(suite.env_factory("door-lock-v3", seed=0), expert, frames_per_batch=20, total_frames=40,
                          auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["expert_observation"].shape == (20, 39)


def test_vectorized_batch(suite):
    env = suite.make_env("push-v3", seed=0, num_envs=3)
    td = env.rollout(100, suite.make_expert("push-v3"))
    assert td.shape == (3, 50) and td["next", "success"].shape == (3, 50, 1)
    assert (td["observation"][..., 36:39] == 0).all()
    goals = td["expert_observation"][:, 0, 36:39]
    assert len(torch.unique(goals, dim=0)) == 3  # env i is seeded with seed + i
    seed_episodes(env, [5, 5, 5])
    goals = env.reset()["expert_observation"][:, 36:39]
    assert len(torch.unique(goals, dim=0)) == 1


def test_suite_pickles(suite):
    clone = pickle.loads(pickle.dumps(suite))
    assert clone.tasks == suite.tasks and clone.max_episode_steps == 50
    factory = pickle.loads(pickle.dumps(suite.env_factory("bin-picking-v3", seed=0)))
    assert factory().rollout(3).shape == (3,)


def test_expert_quality():
    suite = get_suite("metaworld-ml45", max_episode_steps=100)
    clean = expert_quality(suite, episodes=2, tasks=["reach-v3"])["reach-v3"]
    noisy = expert_quality(suite, episodes=2, noise=0.5, tasks=["reach-v3"])["reach-v3"]
    assert clean["split"] == "train" and clean["success_rate"] == 1.0
    assert clean["mean_return"] > 300 and clean["mean_success_steps"] > 5
    assert noisy["mean_return"] != clean["mean_return"]


def test_a_rendered_env_gives_frames(suite):
    """``render_mode="rgb_array"`` (the videos' env): metaworld's corner camera at the asked size."""
    from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
    from torchrl_hdt.record.videos import record_episodes

    actor = make_dt_actor(DecisionTransformer(39, 4, embed_dim=16, n_layers=1, n_heads=1))
    frames = record_episodes(suite, suite.tasks_in("test")[0], actor, 1.0, None, "x", context=4, render_size=24,
                             max_steps=3)
    assert frames.shape == (1, 4, 24, 24, 3) and frames.float().std() > 0
