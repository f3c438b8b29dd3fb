import pickle

import numpy as np
import pytest
import torch
from gymnasium_robotics.envs.maze.maps import MEDIUM_MAZE
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from torchrl_hdt.envs.pointmaze import PointMazeExpert, PointMazeSuite, cell_to_xy
from torchrl_hdt.envs.suite import Task, get_suite


@pytest.fixture(scope="module")
def suite():
    return PointMazeSuite()


def _in_cell(xy, cell, slack=0.25 + 1e-5):
    """Within the env's +-0.25 reset noise of the cell's centre."""
    centre = torch.tensor(cell_to_xy(cell))
    return bool(((xy - centre).abs() <= slack).all())


def test_task_table(suite):
    train, test = suite.tasks_in("train"), suite.tasks_in("test")
    assert len(train) == 50 and len(test) == 10 and len(suite.tasks) == 70
    assert [t.task_id for t in suite.tasks] == list(range(70))
    assert len({t.name for t in suite.tasks}) == 70
    # a few pairs copied from the paper's appendix C.2
    expected = {0: ((3, 3), (1, 1)), 24: ((3, 3), (6, 6)), 25: ((4, 4), (1, 1)),
                35: ((4, 4), (3, 3)), 49: ((4, 4), (6, 6)), 50: ((3, 2), (1, 1)),
                53: ((3, 4), (4, 6)), 56: ((4, 5), (6, 5)), 59: ((5, 4), (3, 2))}
    for task_id, (start, goal) in expected.items():
        task = suite.task(task_id)
        assert (task.params["start"], task.params["goal"]) == (start, goal)
        assert task.split == ("train" if task_id < 50 else "test")
    assert [t.task_id for t in suite.tasks_in("new-starts")] == list(range(60, 70))
    assert suite.task("s3_3-g1_1").task_id == 0
    assert suite.task(59).name == "s5_4-g3_2"
    # every start and goal is a free cell of the medium maze
    for t in suite.tasks:
        for i, j in (t.params["start"], t.params["goal"]):
            assert MEDIUM_MAZE[i][j] == 0


def test_new_start_tasks_start_two_steps_from_the_training_starts_in_neither_split(suite):
    """The held-out shift of the test tasks, one step further: the test tasks start next to a
    training start cell, these two moves away, in cells no training or test task starts in."""
    def cells(split):
        return {t.params["start"] for t in suite.tasks_in(split)}

    def neighbours(cell):
        i, j = cell
        return {(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)) if MEDIUM_MAZE[i + di][j + dj] == 0}

    train, test, new = cells("train"), cells("test"), cells("new-starts")
    assert test == set().union(*map(neighbours, train)) - train  # every free neighbour of a training start
    assert new == set().union(*map(neighbours, test)) - train - test and len(new) == 5
    assert len(suite.tasks_in("new-starts")) == 10 and all(t.params["start"] != t.params["goal"]
                                                          for t in suite.tasks_in("new-starts"))
    with pytest.raises(ValueError, match="split must be one of train, test, new-starts"):
        suite.tasks_in("validation")


@pytest.mark.parametrize("key", ["nope", 70, -1])
def test_unknown_task_raises(suite, key):
    with pytest.raises(ValueError, match="unknown task"):
        suite.make_env(key)


def test_wall_cells_raise(suite):
    for params in ({"start": (0, 0), "goal": (1, 1)}, {"start": (3, 3), "goal": (1, 3)},
                   {"start": (3, 3), "goal": (9, 1)}):
        task = Task(0, "bad", "train", params)
        with pytest.raises(ValueError, match="wall"):
            suite.make_env(task)
        with pytest.raises(ValueError, match="wall"):
            suite.make_expert(task)


def test_cell_to_xy_matches_gymnasium_robotics():
    from gymnasium_robotics.envs.maze.maze_v4 import Maze

    maze = Maze(MEDIUM_MAZE, maze_size_scaling=1.0, maze_height=0.4)
    assert cell_to_xy((3, 3)) == (-0.5, 0.5)
    assert cell_to_xy((1, 6)) == (2.5, 2.5)
    assert cell_to_xy((6, 1)) == (-2.5, -2.5)
    for i in range(8):
        for j in range(8):
            np.testing.assert_allclose(cell_to_xy((i, j)), maze.cell_rowcol_to_xy(np.array([i, j])))
            assert tuple(maze.cell_xy_to_rowcol(np.array(cell_to_xy((i, j))))) == (i, j)


@pytest.mark.parametrize("task_id", [0, 37, 57])
def test_reset_places_start_and_goal(suite, task_id):
    task = suite.task(task_id)
    env = suite.make_env(task_id, seed=task_id)
    for _ in range(3):  # every reset, including TorchRL's own, uses the task's cells
        td = env.reset()
        obs = td["expert_observation"]
        assert _in_cell(obs[:2], task.params["start"])
        assert _in_cell(obs[4:6], task.params["goal"])
        assert torch.equal(obs[2:4], torch.zeros(2))
        assert torch.equal(td["observation"], obs)  # goal observable by default


def test_seeding_is_reproducible(suite):
    a = suite.make_env(3, seed=7).reset()["expert_observation"]
    b = suite.make_env(3, seed=7).reset()["expert_observation"]
    c = suite.make_env(3, seed=8).reset()["expert_observation"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_goal_observable_and_hidden():
    assert PointMazeSuite().obs_dim == 6
    hidden = PointMazeSuite(goal_observable=False)
    assert hidden.obs_dim == 4
    env = hidden.make_env(0, seed=0)
    td = env.rand_step(env.reset())
    for key in ("observation", ("next", "observation")):
        assert td[key].shape == (4,) and td[key].dtype == torch.float32
    assert torch.equal(td["observation"], td["expert_observation"][:4])
    assert td["expert_observation"].shape == (6,)
    assert env.observation_spec["observation"].shape == (4,)
    # per-env override
    shown = hidden.make_env(0, goal_observable=True).reset()
    assert shown["observation"].shape == (6,)


def test_episode_continues_past_goal(suite):
    env = suite.make_env(10, seed=0, max_episode_steps=200)  # s3_3-g3_4: goal one cell away
    td = env.rollout(1000, suite.make_expert(10), break_when_any_done=True)
    assert td.shape == (200,)
    assert td["next", "step_count"][-1].item() == 200
    done = td["next", "done"].squeeze(-1)
    assert done[-1] and not done[:-1].any()
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
    success = td["next", "success"]
    assert success.shape == (200, 1) and success.dtype == torch.bool
    first = int(success.squeeze(-1).float().argmax())
    assert success[first] and first < 100
    # after the first contact the episode went on, the goal stayed put and kept paying
    assert success[first:].sum() > 50
    goals = td["next", "expert_observation"][:, 4:]
    assert torch.equal(goals, goals[:1].expand_as(goals))
    reward = td["next", "reward"]
    assert reward.shape == (200, 1) and torch.equal(reward > 0, success)
    assert set(reward.unique().tolist()) == {0.0, 1.0}


def test_episode_success_criterion(suite):
    reward = torch.zeros(3, 10)
    reward[0, :5] = 1  # exactly 5: not a success
    reward[1, :6] = 1  # 6: success
    success = reward > 0
    expected = torch.tensor([False, True, False])
    assert torch.equal(suite.episode_success(reward, success), expected)
    assert torch.equal(suite.episode_success(reward[..., None], success[..., None]), expected)
    assert suite.episode_success(reward[1], success[1]).shape == ()
    assert bool(suite.episode_success(reward[1], success[1]))


def test_expert_batched_matches_unbatched():
    expert = PointMazeExpert()
    obs = torch.tensor([[-0.5, 0.5, 0.0, 0.0, -2.5, 2.5],     # (3, 3) -> (1, 1): go left
                        [0.5, -0.5, 0.0, 0.0, 0.5, 0.5],      # (4, 4) -> (3, 4): go up
                        [-2.4, 2.6, 0.3, -0.2, -2.5, 2.5]])   # in the goal cell: PD to the goal
    batched = expert(TensorDict(expert_observation=obs, batch_size=[3]))["action"]
    assert batched.shape == (3, 2) and batched.dtype == torch.float32
    for k in range(3):
        single = expert(TensorDict(expert_observation=obs[k]))["action"]
        assert torch.equal(single, batched[k])
    assert torch.equal(batched[0], torch.tensor([-1.0, 0.0]))
    assert torch.equal(batched[1], torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(batched[2], torch.tensor([-1.0 - 0.3, -1.0 + 0.2]).clamp(-1, 1))
    assert (batched.abs() <= 1).all()


@pytest.mark.parametrize("task_id", [0, 24, 41, 52, 59, *range(60, 70)])
def test_expert_succeeds(suite, task_id):
    env = suite.make_env(task_id, seed=task_id)
    td = env.rollout(suite.max_episode_steps, suite.make_expert(task_id))
    assert td.shape == (300,)
    assert bool(suite.episode_success(td["next", "reward"], td["next", "success"]))


def test_serial_env_and_collector(suite):
    env = SerialEnv(2, [suite.env_factory(0), suite.env_factory(55)])
    env.set_seed(0)
    expert = suite.make_expert(0)
    td = env.rollout(300, expert)
    assert td.shape == (2, 300)
    assert td["observation"].shape == (2, 300, 6)
    assert td["next", "success"].shape == (2, 300, 1)
    assert suite.episode_success(td["next", "reward"], td["next", "success"]).all()
    # the two sub-envs hold their own tasks
    assert _in_cell(td["expert_observation"][0, 0, 4:], suite.task(0).params["goal"])
    assert _in_cell(td["expert_observation"][1, 0, 4:], suite.task(55).params["goal"])
    env.close()

    collector = Collector(suite.env_factory(50, seed=0), expert, frames_per_batch=300,
                          total_frames=300, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.numel() == 300
    assert bool(suite.episode_success(batch["next", "reward"], batch["next", "success"]))


def test_pickles(suite):
    clone = pickle.loads(pickle.dumps(suite))
    assert clone.tasks == suite.tasks and clone.obs_dim == suite.obs_dim
    factory = pickle.loads(pickle.dumps(suite.env_factory("s4_5-g6_5", seed=1)))
    assert factory().reset()["observation"].shape == (6,)
    expert = pickle.loads(pickle.dumps(suite.make_expert(0)))
    assert torch.equal(expert.next_cell, suite.make_expert(0).next_cell)


def test_registered():
    pytest.importorskip("torchrl_hdt.envs.metaworld")  # get_suite imports every built-in suite
    built = get_suite("pointmaze", goal_observable=False)
    assert isinstance(built, PointMazeSuite) and built.obs_dim == 4


def test_batched_env_matches_single_envs_episode_by_episode():
    from torchrl_hdt.envs.suite import seed_episodes

    suite = PointMazeSuite(max_episode_steps=40)
    expert = suite.make_expert(50)
    batched = suite.make_env(50, num_envs=3)
    assert batched.batch_size == (3,)
    seed_episodes(batched, [11, 12, 13])
    out = batched.rollout(40, expert, break_when_any_done=False)
    assert out.shape == (3, 40) and out["next", "success"].shape == (3, 40, 1)
    for i, seed in enumerate((11, 12, 13)):
        single = suite.make_env(50)
        seed_episodes(single, [seed])
        ref = single.rollout(40, expert, break_when_any_done=False)
        torch.testing.assert_close(out["observation"][i], ref["observation"])
        torch.testing.assert_close(out["next", "reward"][i], ref["next", "reward"])
    with pytest.raises(ValueError):
        seed_episodes(batched, [1, 2])


def test_envs_leave_no_temporary_xml(suite, tmp_path, monkeypatch):
    # gymnasium-robotics writes one maze XML per env into the temp dir and never deletes it
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    env = suite.make_env(0, num_envs=3, seed=0)
    env.rollout(5)
    env.close()
    assert list(tmp_path.iterdir()) == []


def _cell_of(xy):
    """The maze cell ``(row, column)`` holding position ``xy``."""
    return int(np.floor(len(MEDIUM_MAZE) / 2 - float(xy[1]))), int(np.floor(float(xy[0]) + len(MEDIUM_MAZE[0]) / 2))


def test_any_start_draws_free_cells_but_the_goal_reproducibly(suite):
    task = suite.task("s3_3-g1_1")
    env = suite.make_env(task, num_envs=10, start="any")
    from torchrl_hdt.envs.suite import seed_episodes

    def starts(seeds):
        seed_episodes(env, seeds)
        obs = env.reset()["expert_observation"]
        assert all(_in_cell(o[4:6], task.params["goal"]) for o in obs)  # the goal stays the task's
        return [_cell_of(o[:2]) for o in obs]

    first = starts(list(range(10)))
    assert first == starts(list(range(10)))  # the episode seeds fix the starts
    assert len(set(first)) >= 5 and task.params["goal"] not in first
    assert all(MEDIUM_MAZE[i][j] == 0 for i, j in first)
    many = {c for s in range(0, 100, 10) for c in starts(list(range(s, s + 10)))}
    assert len(many) >= 20  # of the 25 free cells other than the goal's
    env.close()
    # the task's start by default, and bad values refused
    assert _cell_of(suite.make_env(task, seed=0).reset()["expert_observation"][:2]) == task.params["start"]
    with pytest.raises(ValueError, match="start must be one of"):
        suite.make_env(task, start="random")
