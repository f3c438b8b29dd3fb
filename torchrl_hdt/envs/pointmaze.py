"""PointMaze: the paper's 50 training and 10 test navigation tasks (appendix C.2), medium maze.

A task is a (start cell, goal cell) pair of gymnasium-robotics' ``PointMaze_Medium-v3`` layout (the
same 8 x 8 map as D4RL's ``maze2d-medium``, outer wall included). The paper's cell indices are
``(row, column)`` of that map counted *with* the outer wall, exactly gymnasium-robotics' convention:
all 26 free cells appear, and the 25 goals of each training start are every free cell but the start.
Cell ``(i, j)`` has its centre at ``x = j + 0.5 - 4``, ``y = 4 - (i + 0.5)``; the env adds uniform
noise of +-0.25 to both the start and the goal position at every reset.

Env keys (float32 unless noted): ``"observation"`` (x, y, vx, vy) followed by the goal (x, y)
when the goal is observable (6 dims, the default) or without it (4 dims); ``"expert_observation"``
(x, y, vx, vy, goal_x, goal_y); ``("next", "reward")`` the sparse reward (1 within 0.45 of the goal,
else 0); ``("next", "success")`` bool ``[1]``, reward > 0; ``"step_count"`` (``StepCounter``).

Episodes last ``max_episode_steps`` (300 by default) and do *not* end when the ball reaches the goal
(``continuing_task=True, reset_target=False``: the goal stays put and the sparse reward keeps paying
1 per step within 0.45 of it), because the paper's success criterion is an accumulated sparse
reward larger than 5.

The waypoint expert (:class:`PointMazeExpert`) is written here; the paper used D4RL's rule-based
controller, which is the same idea (waypoints from a grid search, then a PD controller).
"""
from __future__ import annotations

import functools
import os
from collections import deque
from typing import Any, Sequence

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import torch
from gymnasium_robotics.envs.maze.maps import MEDIUM_MAZE
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import TransformedEnv

from torchrl_hdt.envs.suite import Suite, Task, free_render_contexts, register_suite, wrap_gym

__all__ = ["PointMazeSuite", "PointMazeExpert", "PointMazeTaskWrapper", "cell_to_xy", "TRAIN_TASKS",
           "TEST_TASKS", "NEW_START_TASKS"]

gym.register_envs(gymnasium_robotics)

#: the paper's training tasks (appendix C.2), ``(start cell, goal cell)``, task ids 0-49
TRAIN_TASKS: tuple[tuple[tuple[int, int], tuple[int, int]], ...] = (
    ((3, 3), (1, 1)), ((3, 3), (1, 2)), ((3, 3), (1, 5)), ((3, 3), (1, 6)), ((3, 3), (2, 1)),
    ((3, 3), (2, 2)), ((3, 3), (2, 4)), ((3, 3), (2, 5)), ((3, 3), (2, 6)), ((3, 3), (3, 2)),
    ((3, 3), (3, 4)), ((3, 3), (4, 1)), ((3, 3), (4, 2)), ((3, 3), (4, 4)), ((3, 3), (4, 5)),
    ((3, 3), (4, 6)), ((3, 3), (5, 1)), ((3, 3), (5, 3)), ((3, 3), (5, 4)), ((3, 3), (5, 6)),
    ((3, 3), (6, 1)), ((3, 3), (6, 2)), ((3, 3), (6, 3)), ((3, 3), (6, 5)), ((3, 3), (6, 6)),
    ((4, 4), (1, 1)), ((4, 4), (1, 2)), ((4, 4), (1, 5)), ((4, 4), (1, 6)), ((4, 4), (2, 1)),
    ((4, 4), (2, 2)), ((4, 4), (2, 4)), ((4, 4), (2, 5)), ((4, 4), (2, 6)), ((4, 4), (3, 2)),
    ((4, 4), (3, 3)), ((4, 4), (3, 4)), ((4, 4), (4, 1)), ((4, 4), (4, 2)), ((4, 4), (4, 5)),
    ((4, 4), (4, 6)), ((4, 4), (5, 1)), ((4, 4), (5, 3)), ((4, 4), (5, 4)), ((4, 4), (5, 6)),
    ((4, 4), (6, 1)), ((4, 4), (6, 2)), ((4, 4), (6, 3)), ((4, 4), (6, 5)), ((4, 4), (6, 6)),
)
#: the paper's test tasks (appendix C.2), task ids 50-59
TEST_TASKS: tuple[tuple[tuple[int, int], tuple[int, int]], ...] = (
    ((3, 2), (1, 1)), ((3, 2), (4, 4)), ((3, 2), (2, 5)), ((3, 4), (4, 6)), ((3, 4), (1, 6)),
    ((3, 4), (2, 2)), ((4, 5), (6, 5)), ((4, 5), (3, 2)), ((4, 5), (5, 3)), ((5, 4), (3, 2)),
)
#: not the paper's, task ids 60-69 (split ``"new-starts"``): every training task starts in (3, 3)
#: or (4, 4) and every test task in a cell next to those, so the validation tasks carved from the
#: training split cannot show how a method does from a start cell it never trained from. These
#: start in the five cells two steps from the training starts (in neither split), two goals each,
#: and are never trained on: the validation split for that shift.
NEW_START_TASKS: tuple[tuple[tuple[int, int], tuple[int, int]], ...] = (
    ((2, 2), (4, 4)), ((2, 2), (6, 5)), ((4, 2), (1, 5)), ((4, 2), (3, 4)), ((2, 4), (1, 1)),
    ((2, 4), (6, 2)), ((4, 6), (2, 1)), ((4, 6), (5, 3)), ((5, 3), (1, 6)), ((5, 3), (2, 2)),
)


def cell_to_xy(cell: Sequence[int], maze_map: list[list[int]] = MEDIUM_MAZE) -> tuple[float, float]:
    """The centre of maze cell ``(row, column)``, as gymnasium-robotics' ``cell_rowcol_to_xy``.

    Examples:
        >>> cell_to_xy((3, 3))
        (-0.5, 0.5)
    """
    i, j = cell
    return j + 0.5 - len(maze_map[0]) / 2, len(maze_map) / 2 - (i + 0.5)


class PointMazeTaskWrapper(gym.Wrapper):
    """Pins a PointMaze env to one task and flattens its observation for TorchRL.

    Every reset (also those TorchRL issues) places the ball in ``start`` and the goal in ``goal``;
    with ``start=None`` the ball's cell is drawn anew at every reset, uniformly among the free cells
    other than the goal's, from a generator seeded by the resets that pass a seed (the episodes
    stay reproducible from their seeds).
    Observations become a dict of float32 arrays: ``"observation"`` = (x, y, vx, vy) followed by the
    goal (x, y) when ``goal_observable``, and ``"expert_observation"`` = (x, y, vx, vy, goal_x,
    goal_y); ``info`` holds only ``"success"`` (bool ``[1]``: the sparse reward is positive).

    Args:
        env: a gymnasium-robotics PointMaze env.
        start: start cell ``(row, column)``, or ``None``: any free cell but the goal's.
        goal: goal cell ``(row, column)``.
        goal_observable: whether ``"observation"`` contains the goal.

    Examples:
        >>> import gymnasium as gym
        >>> env = PointMazeTaskWrapper(gym.make("PointMaze_Medium-v3"), (3, 3), (1, 1))
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, obs["expert_observation"].dtype, info["success"]
        ((6,), dtype('float32'), array([False]))
    """

    def __init__(self, env: gym.Env, start: Sequence[int] | None, goal: Sequence[int],
                 goal_observable: bool = True):
        super().__init__(env)
        self._options = {"reset_cell": None if start is None else np.asarray(start), "goal_cell": np.asarray(goal)}
        free = np.argwhere(np.asarray(env.unwrapped.maze.maze_map) == 0)
        self._start_cells = free[(free != np.asarray(goal)).any(-1)]
        self._start_rng = np.random.default_rng(0)
        self.goal_observable = goal_observable
        obs_dim = 6 if goal_observable else 4
        self.observation_space = gym.spaces.Dict({
            "observation": gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32),
            "expert_observation": gym.spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32),
        })

    def _obs(self, obs: dict) -> dict:
        expert_obs = np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float32)
        return {"observation": expert_obs if self.goal_observable else expert_obs[:4],
                "expert_observation": expert_obs}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = self._options
        if options["reset_cell"] is None:
            if seed is not None:
                self._start_rng = np.random.default_rng(seed)
            options = {**options, "reset_cell": self._start_cells[self._start_rng.integers(len(self._start_cells))]}
        obs, info = self.env.reset(seed=seed, options=options)
        return self._obs(obs), {"success": np.array([info["success"]])}

    def step(self, action):
        obs, reward, terminated, truncated, _ = self.env.step(action)
        return (self._obs(obs), float(reward), terminated, truncated,
                {"success": np.array([reward > 0])})

    def close(self):
        free_render_contexts(self.env.unwrapped.point_env.mujoco_renderer)
        super().close()


def _bfs_next_cells(free: np.ndarray) -> np.ndarray:
    """``next[c, g]``: the flat index of the cell after ``c`` on a shortest 4-connected path of free
    cells to ``g``; ``g`` itself where ``c == g`` or ``c`` cannot reach ``g``."""
    rows, cols = free.shape
    n = rows * cols
    nxt = np.tile(np.arange(n), (n, 1))  # nxt[c, g] = g
    for g in np.flatnonzero(free):
        # BFS outwards from the goal: the cell we came from is the next step towards the goal
        queue = deque([g])
        seen = {g}
        while queue:
            c = queue.popleft()
            i, j = divmod(c, cols)
            for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                ni, nj = i + di, j + dj
                nc = ni * cols + nj
                if 0 <= ni < rows and 0 <= nj < cols and free[ni, nj] and nc not in seen:
                    seen.add(nc)
                    nxt[nc, g] = c
                    queue.append(nc)
    return nxt


class PointMazeExpert(TensorDictModuleBase):
    """Waypoint expert: shortest path on the maze grid, then a PD controller to the next waypoint.

    The next cell towards the goal cell is looked up in a table precomputed by BFS over the free
    cells for every (cell, goal cell) pair, so the plan is redone from the current cell at every
    step (it changes only when the cell changes) and a batch costs a few tensor ops. The waypoint is
    the centre of the next cell, or the goal position itself in the goal cell; the action is
    ``clip(kp * (waypoint - pos) - kd * vel, -1, 1)``.

    Reads ``"expert_observation"`` = (x, y, vx, vy, goal_x, goal_y), batched ``[..., 6]`` or not,
    writes ``"action"`` (float32 ``[..., 2]``).

    Args:
        maze_map: the maze layout, ``1`` for walls (default: the medium maze).
        kp: proportional gain.
        kd: derivative (velocity) gain.

    Examples:
        >>> from tensordict import TensorDict
        >>> expert = PointMazeExpert()
        >>> obs = torch.tensor([-0.5, 0.5, 0.0, 0.0, -2.5, 2.5])  # in cell (3, 3), goal in (1, 1)
        >>> expert(TensorDict(expert_observation=obs))["action"]  # next cell: (3, 2), to the left
        tensor([-1.,  0.])
    """

    in_keys = ["expert_observation"]
    out_keys = ["action"]

    def __init__(self, maze_map: list[list[int]] = MEDIUM_MAZE, kp: float = 10.0, kd: float = 1.0):
        super().__init__()
        free = np.asarray(maze_map) == 0
        self.rows, self.cols = free.shape
        self.kp, self.kd = kp, kd
        centres = [cell_to_xy(divmod(c, self.cols), maze_map) for c in range(free.size)]
        self.register_buffer("next_cell", torch.as_tensor(_bfs_next_cells(free)))
        self.register_buffer("centres", torch.tensor(centres, dtype=torch.float32))

    def _cell(self, xy: torch.Tensor) -> torch.Tensor:
        i = torch.floor(self.rows / 2 - xy[..., 1]).long().clamp(0, self.rows - 1)
        j = torch.floor(xy[..., 0] + self.cols / 2).long().clamp(0, self.cols - 1)
        return i * self.cols + j

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("expert_observation").float()
        pos, vel, goal = obs[..., 0:2], obs[..., 2:4], obs[..., 4:6]
        cell, goal_cell = self._cell(torch.stack([pos, goal], -2)).unbind(-1)
        in_goal_cell = (cell == goal_cell).unsqueeze(-1)
        waypoint = torch.where(in_goal_cell, goal, self.centres[self.next_cell[cell, goal_cell]])
        action = (self.kp * (waypoint - pos) - self.kd * vel).clamp(-1.0, 1.0)
        tensordict.set("action", action)
        return tensordict


class PointMazeSuite(Suite):
    """The paper's PointMaze benchmark (appendix C.2): 50 training and 10 test tasks, and 10
    held-out tasks from new start cells (:data:`NEW_START_TASKS`).

    Task ids 0-49 are the training tasks, 50-59 the test tasks, in the paper's order, 60-69 the
    ``"new-starts"`` ones; names read
    ``"s{start}-g{goal}"`` (e.g. ``"s3_3-g1_1"``) and ``Task.params`` is
    ``{"start": (row, column), "goal": (row, column)}``.

    Args:
        goal_observable: whether the agent's ``"observation"`` ends with the goal position (6 dims,
            the default: the paper's plain DT reaches 0.94 on the training tasks, only possible if
            it sees its goal) or is (x, y, vx, vy) only (4 dims; the goal must come from a demo).
        max_episode_steps: default episode length.

    Examples:
        >>> suite = PointMazeSuite()
        >>> suite.task(0)
        Task(task_id=0, name='s3_3-g1_1', split='train', params={'start': (3, 3), 'goal': (1, 1)})
        >>> env = suite.make_env("s3_2-g1_1", seed=0)
        >>> rollout = env.rollout(300, suite.make_expert("s3_2-g1_1"))
        >>> rollout.shape, rollout["observation"].shape
        (torch.Size([300]), torch.Size([300, 6]))
        >>> bool(suite.episode_success(rollout["next", "reward"], rollout["next", "success"]))
        True
    """

    name = "pointmaze"
    act_dim = 2
    vectorized = True
    starts = ("task", "any")

    def __init__(self, goal_observable: bool = True, max_episode_steps: int = 300):
        if not isinstance(goal_observable, bool):
            raise ValueError(f"goal_observable must be True or False, got {goal_observable!r}")
        if not isinstance(max_episode_steps, int) or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
        self.goal_observable = goal_observable
        self.obs_dim = 6 if goal_observable else 4
        self.max_episode_steps = max_episode_steps
        self._tasks = [
            Task(task_id, f"s{s[0]}_{s[1]}-g{g[0]}_{g[1]}", split, {"start": s, "goal": g})
            for task_id, ((s, g), split) in enumerate(
                [(t, "train") for t in TRAIN_TASKS] + [(t, "test") for t in TEST_TASKS]
                + [(t, "new-starts") for t in NEW_START_TASKS])
        ]

    @property
    def tasks(self) -> list[Task]:
        return self._tasks

    def _cells(self, task: int | str | Task) -> tuple[tuple[int, int], tuple[int, int]]:
        task = self.task(task)
        cells = task.params["start"], task.params["goal"]
        for what, (i, j) in zip(("start", "goal"), cells):
            inside = 0 <= i < len(MEDIUM_MAZE) and 0 <= j < len(MEDIUM_MAZE[0])
            if not inside or MEDIUM_MAZE[i][j]:
                raise ValueError(f"task {task.name!r}: {what} cell {(i, j)} is a wall or outside "
                                 "the medium maze")
        return cells

    def make_env(self, task: int | str | Task, seed: int | None = None, num_envs: int | None = None,
                 max_episode_steps: int | None = None, goal_observable: bool | None = None,
                 render_mode: str | None = None, render_size: int = 240, start: str = "task",
                 **kwargs: Any) -> TransformedEnv:
        """A TorchRL env of one task (see the module docstring for its keys).

        Args:
            task: task id, name or :class:`Task`.
            seed: seeds the env (start / goal noise) when given.
            num_envs: a batch of that many envs of the task as one env (see
                :func:`~torchrl_hdt.envs.suite.wrap_gym`).
            max_episode_steps: episode length, defaults to the suite's.
            goal_observable: overrides the suite's choice for this env.
            render_mode: gymnasium's ``render_mode`` (``"rgb_array"`` for videos, see
                :mod:`torchrl_hdt.record.videos`; MuJoCo renders headless with ``MUJOCO_GL=egl``).
            render_size: width and height of the rendered frames.
            start: ``"task"``, the task's start cell, or ``"any"``: a free cell other than the
                goal's, drawn at every reset (expert data from many starts to the task's goal,
                ``data.episode_starts``).
            **kwargs: forwarded to ``GymWrapper`` (e.g. ``device``).
        """
        if start not in self.starts:
            raise ValueError(f"start must be one of {self.starts}, got {start!r}")
        start_cell, goal = self._cells(task)
        start = start_cell if start == "task" else None
        steps = self.max_episode_steps if max_episode_steps is None else max_episode_steps
        observable = self.goal_observable if goal_observable is None else goal_observable
        factory = functools.partial(_make_gym, start, goal, observable, steps, render_mode, render_size)
        return wrap_gym(factory, steps, num_envs, seed, **kwargs)

    def make_expert(self, task: int | str | Task) -> PointMazeExpert:
        """The waypoint expert (the same for every task: it reads the goal from
        ``"expert_observation"``)."""
        self._cells(task)
        return PointMazeExpert()

    def episode_success(self, reward: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
        """The paper's criterion: accumulated sparse reward > 5 (``success`` is not needed).

        ``reward`` is ``[..., T]`` or ``[..., T, 1]`` (a trailing dim of size 1 is read as the
        latter).

        Examples:
            >>> reward = torch.tensor([[1.0] * 5 + [0.0] * 5, [1.0] * 6 + [0.0] * 4])
            >>> PointMazeSuite().episode_success(reward, reward > 0)
            tensor([False,  True])
        """
        if reward.ndim >= 2 and reward.shape[-1] == 1:
            reward = reward.squeeze(-1)
        return reward.sum(-1) > 5


def _make_gym(start, goal, observable: bool, steps: int, render_mode: str | None = None,
              render_size: int = 240) -> gym.Env:
    render = {} if render_mode is None else {"render_mode": render_mode, "width": render_size, "height": render_size}
    env = gym.make("PointMaze_Medium-v3", continuing_task=True, reset_target=False, max_episode_steps=steps, **render)
    # gymnasium-robotics writes the maze's MuJoCo XML to a new temporary file per env and never
    # deletes it; the model is loaded by now, so the file can go
    xml = getattr(env.unwrapped, "tmp_xml_file_path", None)
    if xml is not None and os.path.exists(xml):
        os.remove(xml)
    return PointMazeTaskWrapper(env, start, goal, observable)


register_suite("pointmaze", PointMazeSuite)
