"""Meta-World ML45 / ML10 / ML1 as a :class:`~torchrl_hdt.envs.suite.Suite`.

The task table, the goal variations and the train/test split all come from metaworld's own benchmark
objects (``metaworld.ML45(seed=...)`` and friends), never from a hard-coded list. Building such an
object takes about 40 s for ML45 (metaworld resets every env 50 times to draw the goals), so it is built
once per ``(benchmark, seed, metaworld version)``, pickled into ``$TORCHRL_HDT_CACHE/metaworld``
(default ``~/.cache/torchrl_hdt/metaworld``) and shared by every process (``ParallelEnv`` workers
included) afterwards.

Each env runs metaworld's goal-observable observation; the agent sees it with the goal slots
``obs[36:39]`` zeroed (the ML45 convention), the scripted expert sees it whole
(``"expert_observation"``): 26 of the 50 experts read the goal.

Examples:
    >>> from torchrl_hdt.envs.metaworld import MetaWorldSuite
    >>> suite = MetaWorldSuite("ML1", task_name="reach-v3", max_episode_steps=50)
    >>> [t.name for t in suite.tasks]
    ['reach-v3', 'reach-v3:test']
    >>> env = suite.make_env("reach-v3", seed=0)
    >>> td = env.rollout(50, suite.make_expert("reach-v3"))
    >>> td.shape, td["next", "success"].dtype
    (torch.Size([50]), torch.bool)
"""
from __future__ import annotations

import functools
import importlib.metadata
import os
import pickle
import warnings
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import TransformedEnv

from torchrl_hdt.envs.suite import Suite, Task, free_render_contexts, register_suite, wrap_gym
from torchrl_hdt.io import atomic_path

__all__ = ["MetaWorldSuite", "MetaWorldExpert"]

_BENCHMARKS = ("ML1", "ML10", "ML45")
_GOAL_DRAWS = ("per-episode", "per-task")
_GOAL = slice(36, 39)


def _cache_dir() -> Path:
    return Path(os.environ.get("TORCHRL_HDT_CACHE", Path.home() / ".cache" / "torchrl_hdt"))


@functools.lru_cache(maxsize=None)
def _load_benchmark(benchmark: str, task_name: str | None, seed: int):
    """``metaworld.<benchmark>(seed=seed)``, memoised in this process and pickled on disk."""
    import metaworld

    version = importlib.metadata.version("metaworld")
    stem = f"{benchmark}-{task_name}" if task_name else benchmark
    path = _cache_dir() / "metaworld" / f"{stem}-seed{seed}-mw{version}.pkl"
    if path.exists():
        with open(path, "rb") as f:
            return pickle.load(f)
    args = (task_name,) if benchmark == "ML1" else ()
    bench = getattr(metaworld, benchmark)(*args, seed=seed)
    # write-then-rename: parallel workers may build the same benchmark at once
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        pickle.dump(bench, f)
    return bench


def _policy_class(env_name: str) -> type:
    """The scripted policy class of a metaworld env name, from ``metaworld.policies.ENV_POLICY_MAP``."""
    from metaworld.policies import ENV_POLICY_MAP

    if env_name not in ENV_POLICY_MAP:
        raise ValueError(f"no scripted metaworld policy for {env_name!r}")
    return ENV_POLICY_MAP[env_name]


def _goal_observable(task) -> Any:
    """A copy of a metaworld ``Task`` that keeps the goal in the observation."""
    data = pickle.loads(task.data)
    data["partially_observable"] = False
    return type(task)(env_name=task.env_name, data=pickle.dumps(data))


class _MetaWorldGym(gymnasium.Env):
    """One metaworld env as a gymnasium env with a ``{"observation", "expert_observation"}`` dict
    observation, float32 arrays, numpy infos (``"success"`` a bool ``[1]``) and a new goal variation
    drawn from ``variations`` at each reset (unless ``variation`` pins one) with the generator that
    ``reset(seed=...)`` seeds."""

    def __init__(self, env_cls: type, variations: list, variation: int | None, max_episode_steps: int,
                 reward_function_version: str, render_mode: str | None = None, render_size: int = 240):
        render = {} if render_mode is None else {"render_mode": render_mode, "width": render_size,
                                                 "height": render_size, "camera_name": "corner"}
        self.env = env_cls(reward_function_version=reward_function_version, **render)
        self.render_mode = render_mode
        # metaworld truncates by itself at max_path_length (500 by default) and never terminates
        self.env.max_path_length = max_episode_steps
        self.variations = [_goal_observable(t) for t in variations]
        self.variation = variation
        self.rng = np.random.default_rng()
        box = gymnasium.spaces.Box(-np.inf, np.inf, (39,), np.float32)
        self.observation_space = gymnasium.spaces.Dict({"observation": box, "expert_observation": box})
        self.action_space = self.env.action_space

    @staticmethod
    def _obs(obs: np.ndarray) -> dict:
        expert = obs.astype(np.float32)
        agent = expert.copy()
        agent[_GOAL] = 0.0
        return {"observation": agent, "expert_observation": expert}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        i = self.variation if self.variation is not None else self.rng.integers(len(self.variations))
        self.env.set_task(self.variations[i])
        obs, _ = self.env.reset()
        return self._obs(obs), {"success": np.zeros(1, dtype=bool)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = {k: np.asarray(v, dtype=np.float32) for k, v in info.items()}
        info["success"] = info["success"].reshape(1) > 0
        return self._obs(obs), float(reward), terminated, truncated, info

    def render(self):
        return self.env.render()

    def close(self):
        free_render_contexts(self.env.mujoco_renderer)
        self.env.close()


class _PressToGoal:
    """A scripted press policy that stops pressing at the goal instead of pushing through it.

    metaworld's button and handle policies push towards a point far beyond the goal, so the object
    passes the goal (success for a few steps only) and, for the buttons, press with the wrist 11 cm
    away from the fingertips, where the v2 reward's press bonus (fingertips within 5 cm) never pays.
    This wrapper shows the base policy the object shifted by ``obj_shift`` (to press with the
    fingertips) and limits the motion along ``axis`` to what brings the object ``overshoot`` past the
    goal (``obs[36:39]``). See ``docs/experts.md`` for the measurements.
    """

    def __init__(self, base, axis: int, sign: float, obj_shift: tuple = (0.0, 0.0, 0.0),
                 overshoot: float = 0.012, gain: float = 25.0):
        self.base, self.axis, self.sign, self.overshoot, self.gain = base, axis, sign, overshoot, gain
        self.obj_shift = np.asarray(obj_shift)

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        shifted = obs.copy()
        shifted[4:7] += self.obj_shift
        action = self.base.get_action(shifted)
        to_goal = obs[36 + self.axis] - obs[4 + self.axis] + self.sign * self.overshoot
        limit = self.gain * to_goal
        action[self.axis] = min(action[self.axis], limit) if self.sign > 0 else max(action[self.axis], limit)
        return action


# (axis, sign, obj_shift): buttons are pressed along +y with the fingertips (4.5 cm below the hand,
# the policies aim the hand 7 cm below the button), handles pressed down along -z
_PRESS_FIXES = {
    "button-press-v3": (1, 1.0, (0.0, 0.0, 0.115)),
    "coffee-button-v3": (1, 1.0, (0.0, 0.0, 0.115)),
    "handle-press-v3": (2, -1.0, (0.0, 0.0, 0.0)),
    "handle-press-side-v3": (2, -1.0, (0.0, 0.0, 0.0)),
}


class MetaWorldExpert(TensorDictModuleBase):
    """Metaworld's scripted policy for one env as a TensorDict policy.

    Reads ``"expert_observation"`` (any batch shape), writes a float32 ``"action"`` clipped to
    ``[-1, 1]``. Stateless, so one instance serves any number of envs.

    Args:
        env_name: metaworld env name, e.g. ``"reach-v3"``.
        patched: for the four press tasks whose metaworld policy overshoots its goal (button-press,
            coffee-button, handle-press, handle-press-side), stop at the goal instead (see
            ``docs/experts.md``); ``False`` runs metaworld's policies unchanged.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> expert = MetaWorldExpert("reach-v3")
        >>> expert(TensorDict({"expert_observation": torch.rand(2, 3, 39)}, [2, 3]))["action"].shape
        torch.Size([2, 3, 4])
    """

    in_keys = ["expert_observation"]
    out_keys = ["action"]

    def __init__(self, env_name: str, patched: bool = True):
        super().__init__()
        self.env_name = env_name
        self.policy = _policy_class(env_name)()
        if patched and env_name in _PRESS_FIXES:
            self.policy = _PressToGoal(self.policy, *_PRESS_FIXES[env_name])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("expert_observation")
        flat = obs.detach().reshape(-1, obs.shape[-1]).to("cpu", torch.float64).numpy()
        with warnings.catch_warnings():
            # metaworld's ``move`` warns whenever its gains saturate the action; they always do
            warnings.simplefilter("ignore", UserWarning)
            actions = np.stack([self.policy.get_action(o) for o in flat])
        action = torch.as_tensor(actions, dtype=torch.float32).clamp_(-1.0, 1.0)
        tensordict.set("action", action.reshape(*obs.shape[:-1], -1).to(obs.device))
        return tensordict


#: ML45 training tasks whose objects no other training task has once these are held out (assembly
#: and disassemble share a nut and peg; each other one has its own: ball and hoop, dial, hammer and
#: nail, lever, the hole, shelf, ball and goal): held out together, a validation split for the test
#: tasks' shift, 4 of whose 5 envs have objects no training task has, which the seeded draw of
#: siblings (door-open beside door-close, push beside push-back, ...) cannot show
_NOVEL_OBJECTS = ("assembly-v3", "basketball-v3", "dial-turn-v3", "disassemble-v3", "hammer-v3", "lever-pull-v3",
                  "pick-out-of-hole-v3", "shelf-place-v3", "soccer-v3")


class MetaWorldSuite(Suite):
    """A Meta-World meta-learning benchmark (ML45, ML10 or ML1) as a task suite.

    Tasks are the benchmark's train env names (split ``"train"``) then its test env names (``"test"``),
    ``Task.params["env_name"]`` the metaworld env name. Each task's goal variations are the benchmark's
    metaworld ``Task`` objects of that env name in that split (50 of each). ML1 trains and tests on one
    env name with different goals, so its test task is named ``"<env>:test"``.

    Args:
        benchmark: ``"ML45"``, ``"ML10"`` or ``"ML1"``.
        task_name: the env name of ML1 (e.g. ``"reach-v3"``); ``None`` for the others.
        seed: seed of the benchmark (the goal variations), passed to ``metaworld.<benchmark>``.
        max_episode_steps: episode length; every episode lasts exactly this many steps (metaworld
            never terminates early).
        reward_function_version: metaworld's reward version, ``"v2"`` (dense, in ``[0, 10]`` per step,
            the one the paper's ``return > 300`` criterion is scaled for) or ``"v1"``.
        patched_experts: fix the four press experts that overshoot their goal (see
            :class:`MetaWorldExpert`); ``False`` gives metaworld's scripted policies unchanged.
        goals: ``"per-episode"`` (metaworld's meta-learning protocol: every reset draws one of the
            task's 50 goal variations, so a demonstration's hidden goal is not the next episode's) or
            ``"per-task"`` (every episode of a task, its demonstration, training episodes and
            evaluation alike, runs the task's first variation: one task is one goal, as Prompt-DT's
            Meta-World code builds its tasks, ``env.set_task(task)`` once; a reset then starts from
            the same state every time, and the episodes differ by the actions taken). The suite's
            name gets ``-one-goal`` (registered: ``metaworld-ml45-one-goal``).

    ML45's ``validation_sets`` holds ``"novel-objects"`` (``data.validation_set=novel-objects``):
    9 training tasks whose objects no remaining training task has, the test tasks' kind of shift.

    Examples:
        >>> from torchrl_hdt.envs.suite import get_suite
        >>> suite = get_suite("metaworld-ml45")
        >>> len(suite.tasks_in("train")), [t.name for t in suite.tasks_in("test")][:2]
        (45, ['bin-picking-v3', 'box-close-v3'])
        >>> env = suite.make_env("door-lock-v3", seed=0, variation=3)
        >>> td = env.rollout(200, suite.make_expert("door-lock-v3"))
        >>> bool(suite.episode_success(td["next", "reward"], td["next", "success"]))
        True
    """

    obs_dim = 39
    act_dim = 4
    vectorized = True

    def __init__(self, benchmark: str = "ML45", task_name: str | None = None, seed: int = 0,
                 max_episode_steps: int = 200, reward_function_version: str = "v2",
                 patched_experts: bool = True, goals: str = "per-episode"):
        if benchmark not in _BENCHMARKS:
            raise ValueError(f"benchmark must be one of {_BENCHMARKS}, got {benchmark!r}")
        if (benchmark == "ML1") != (task_name is not None):
            raise ValueError("task_name is required for ML1 and only for ML1")
        if reward_function_version not in ("v1", "v2"):
            raise ValueError(f"reward_function_version must be 'v1' or 'v2', got {reward_function_version!r}")
        if goals not in _GOAL_DRAWS:
            raise ValueError(f"goals must be one of {_GOAL_DRAWS}, got {goals!r}")
        if benchmark == "ML1":
            import metaworld

            if task_name not in metaworld.ML1.ENV_NAMES:
                raise ValueError(f"unknown metaworld task {task_name!r}; known: {metaworld.ML1.ENV_NAMES}")
        self.benchmark = benchmark
        self.task_name = task_name
        self.seed = seed
        self.max_episode_steps = max_episode_steps
        self.reward_function_version = reward_function_version
        self.patched_experts = patched_experts
        self.goals = goals
        self.name = f"metaworld-{benchmark.lower()}" + ("-one-goal" if goals == "per-task" else "")
        self.validation_sets = {"novel-objects": _NOVEL_OBJECTS} if benchmark == "ML45" else {}

    def _benchmark(self):
        return _load_benchmark(self.benchmark, self.task_name, self.seed)

    @property
    def tasks(self) -> list[Task]:
        bench = self._benchmark()
        train = [(n, "train") for n in bench.train_classes]
        test = [(n, "test") for n in bench.test_classes]
        return [Task(i, f"{env}:test" if split == "test" and env in bench.train_classes else env, split,
                     {"env_name": env}) for i, (env, split) in enumerate(train + test)]

    def variations(self, task: int | str | Task) -> list:
        """The metaworld ``Task`` objects (goal variations) of ``task``, in benchmark order."""
        task = self.task(task)
        bench = self._benchmark()
        pool = bench.train_tasks if task.split == "train" else bench.test_tasks
        return [t for t in pool if t.env_name == task.params["env_name"]]

    def make_env(self, task: int | str | Task, seed: int | None = None, num_envs: int | None = None,
                 variation: int | None = None, max_episode_steps: int | None = None,
                 render_mode: str | None = None, render_size: int = 240, **kwargs: Any) -> TransformedEnv:
        """A TorchRL env of ``task`` (see the module docstring of :mod:`torchrl_hdt.envs.suite`).

        Args:
            task: task id, name or :class:`Task`.
            seed: seeds the draw of goal variations (env ``i`` of a batch: ``seed + i``); ``None``:
                unseeded.
            num_envs: a batch of that many envs of the task as one env (see
                :func:`~torchrl_hdt.envs.suite.wrap_gym`).
            variation: index of the goal variation to use at every reset (see :meth:`variations`);
                ``None``: the suite's ``goals`` (a new one at every reset, or the first).
            max_episode_steps: episode length, defaults to the suite's.
            render_mode: gymnasium's ``render_mode`` (``"rgb_array"`` for videos, see
                :mod:`torchrl_hdt.record.videos`; MuJoCo renders headless with ``MUJOCO_GL=egl``).
            render_size: width and height of the rendered frames (metaworld's ``"corner"`` camera).
            **kwargs: forwarded to ``GymWrapper`` (e.g. ``device``).

        Raises:
            ValueError: for an unknown task or an out-of-range variation.
        """
        task = self.task(task)
        variations = self.variations(task)
        if variation is not None and not 0 <= variation < len(variations):
            raise ValueError(f"variation must be in [0, {len(variations)}), got {variation}")
        if variation is None and self.goals == "per-task":
            variation = 0
        bench = self._benchmark()
        classes = bench.train_classes if task.split == "train" else bench.test_classes
        steps = max_episode_steps or self.max_episode_steps
        factory = functools.partial(_MetaWorldGym, classes[task.params["env_name"]], variations, variation,
                                    steps, self.reward_function_version, render_mode, render_size)
        return wrap_gym(factory, steps, num_envs, seed, **kwargs)

    def make_expert(self, task: int | str | Task) -> MetaWorldExpert:
        """Metaworld's scripted policy of ``task``; see :class:`MetaWorldExpert`."""
        return MetaWorldExpert(self.task(task).params["env_name"], patched=self.patched_experts)

    def episode_success(self, reward: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
        """The paper's criterion: more than 5 success steps and a return above 300.

        A trailing dimension of size 1 (``[..., T, 1]``) is the feature dimension and is dropped.

        Examples:
            >>> import torch
            >>> suite = MetaWorldSuite()
            >>> suite.episode_success(torch.full((2, 200), 1.6), torch.arange(200).expand(2, 200) < 6)
            tensor([True, True])
        """
        if reward.ndim >= 2 and reward.shape[-1] == 1:
            reward, success = reward.squeeze(-1), success.squeeze(-1)
        return (success.sum(-1) > 5) & (reward.sum(-1) > 300)


register_suite("metaworld-ml45", functools.partial(MetaWorldSuite, "ML45"))
register_suite("metaworld-ml45-one-goal", functools.partial(MetaWorldSuite, "ML45", goals="per-task"))
register_suite("metaworld-ml10", functools.partial(MetaWorldSuite, "ML10"))
register_suite("metaworld-ml1", lambda task_name, **kwargs: MetaWorldSuite("ML1", task_name=task_name, **kwargs))
