"""The task-suite contract: what every benchmark (Meta-World, PointMaze, ...) provides.

A :class:`Suite` is a small object: a task table, an env factory usable by TorchRL's
``ParallelEnv`` / ``Collector``, an expert factory and the paper's success criterion. Trainers only
ever talk to this interface, so adding a suite never touches them: subclass :class:`Suite` and
register it with :func:`register_suite`.

Every env a suite makes is a TorchRL ``EnvBase`` whose tensordicts carry (per step):

* ``"observation"``: float32 ``[obs_dim]``, what the agent sees;
* ``"expert_observation"``: float32, what the scripted expert needs (it may contain privileged
  information, such as Meta-World's goal); never fed to an agent;
* ``("next", "reward")``, ``("next", "done")``, ``("next", "terminated")``, ``("next", "truncated")``;
* ``("next", "success")``: bool ``[1]``, the environment's per-step success signal;
* ``"step_count"``: int64 ``[1]``, the timestep (TorchRL's ``StepCounter``), episodes are truncated
  at ``max_episode_steps``.

``make_env(task, num_envs=N)`` gives a batch of ``N`` envs of the task stepped as ONE TorchRL env
(batch size ``[N]``) over gymnasium's ``SyncVectorEnv``: one TorchRL step per batch instead of one
per env, which is most of the cost of a step (:func:`wrap_gym` builds both kinds; a suite whose
envs are gymnasium envs only writes the gymnasium factory). Episodes of a batch run in lockstep:
every env is reset together (there is no partial reset).

An expert (from :meth:`Suite.make_expert`) is a callable ``TensorDictBase -> TensorDictBase`` that
reads ``"expert_observation"`` (batched or not) and writes ``"action"`` in ``[-1, 1]``, so it plugs
into a ``Collector`` like any policy.
"""
from __future__ import annotations

import abc
import functools
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import gymnasium as gym
import torch
from torchrl.data import Categorical
from torchrl.envs import GymWrapper, StepCounter, TransformedEnv, default_info_dict_reader

__all__ = ["Task", "Suite", "TASK_SPLITS", "register_suite", "get_suite", "available_suites", "wrap_gym",
           "seed_episodes", "free_render_contexts", "task_names"]

#: the splits of a suite's task table: training tasks (the only ones with training episodes), the
#: paper's test tasks, and held-out tasks of another kind of shift (PointMaze's start cells in
#: neither split; empty elsewhere), a validation split for what the carved one cannot show
TASK_SPLITS = ("train", "test", "new-starts")


@dataclass(frozen=True)
class Task:
    """One entry of a suite's task table.

    Args:
        task_id: index into the suite's task table (train tasks first, then test tasks, then
            any ``"new-starts"`` ones).
        name: unique, human-readable name (e.g. ``"bin-picking-v3"`` or ``"s3_3-g1_1"``).
        split: one of :data:`TASK_SPLITS`.
        params: suite-specific description (Meta-World env name, PointMaze start/goal cells, ...).
    """

    task_id: int
    name: str
    split: str
    params: dict = field(default_factory=dict, compare=False, hash=False)


class Suite(abc.ABC):
    """A benchmark: its task table, envs, experts and success criterion."""

    #: registry name, e.g. ``"pointmaze"``
    name: str = ""
    #: whether ``make_env(task, num_envs=N)`` gives a batch ``[N]`` that :func:`seed_episodes` seeds
    #: env by env (suites built on :func:`wrap_gym`); otherwise batches are TorchRL ``SerialEnv`` s
    vectorized: bool = False
    #: where training episodes may start (``make_env(..., start=...)``): ``"task"``, the task's own
    #: start; PointMaze also offers ``"any"`` (a free cell drawn at every reset)
    starts: tuple[str, ...] = ("task",)
    #: named validation splits (``{name: training task names}``) for a shift the seeded draw of
    #: :func:`~torchrl_hdt.train.protocol.task_splits` cannot show, chosen by
    #: ``PipelineConfig.data.validation_set`` (ML45: ``"novel-objects"``)
    validation_sets: dict[str, tuple[str, ...]] = {}
    obs_dim: int
    act_dim: int
    max_episode_steps: int

    @property
    @abc.abstractmethod
    def tasks(self) -> list[Task]:
        """All tasks, train tasks first; ``tasks[i].task_id == i``."""

    def tasks_in(self, split: str) -> list[Task]:
        """The tasks of one split: ``"train"``, ``"test"`` or ``"new-starts"`` (PointMaze's held-out
        tasks from start cells in neither of the paper's splits; none elsewhere)."""
        if split not in TASK_SPLITS:
            raise ValueError(f"split must be one of {', '.join(TASK_SPLITS)}, got {split!r}")
        return [t for t in self.tasks if t.split == split]

    def task(self, key: int | str | Task) -> Task:
        """Looks a task up by id or name; raises ``ValueError`` on an unknown one."""
        if isinstance(key, Task):
            return key
        for t in self.tasks:
            if (isinstance(key, int) and t.task_id == key) or t.name == key:
                return t
        names = ", ".join(t.name for t in self.tasks[:8])
        raise ValueError(f"unknown task {key!r} in suite {self.name!r} (tasks: {names}, ...)")

    @abc.abstractmethod
    def make_env(self, task: int | str | Task, seed: int | None = None, num_envs: int | None = None,
                 **kwargs: Any):
        """A TorchRL env for ``task`` with the keys described in this module's docstring; with
        ``num_envs``, a batch ``[num_envs]`` of them (see :func:`wrap_gym`). The built-in suites
        also take ``render_mode="rgb_array"`` and ``render_size`` (one env renders frames, for
        :mod:`torchrl_hdt.record.videos`)."""

    def env_factory(self, task: int | str | Task, seed: int | None = None, **kwargs: Any) -> Callable:
        """A picklable zero-argument callable making the env, for ``ParallelEnv`` / ``Collector``.

        Suites keep only plain attributes, so the bound method pickles across processes.
        """
        return functools.partial(self.make_env, self.task(task).task_id, seed=seed, **kwargs)

    @abc.abstractmethod
    def make_expert(self, task: int | str | Task) -> Callable:
        """The scripted expert of ``task``: reads ``"expert_observation"``, writes ``"action"``."""

    @abc.abstractmethod
    def episode_success(self, reward: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
        """The paper's episode criterion.

        Args:
            reward: ``[..., T]`` or ``[..., T, 1]`` per-step rewards of whole episodes.
            success: same shape, per-step success signal.

        Returns:
            bool tensor of shape ``[...]``.
        """

    def __repr__(self) -> str:
        n_train, n_test = len(self.tasks_in("train")), len(self.tasks_in("test"))
        return (f"{type(self).__name__}(name={self.name!r}, train={n_train}, test={n_test}, "
                f"obs_dim={self.obs_dim}, act_dim={self.act_dim}, "
                f"max_episode_steps={self.max_episode_steps})")


_REGISTRY: dict[str, Callable[..., Suite]] = {}


def register_suite(name: str, factory: Callable[..., Suite]) -> None:
    """Registers ``factory(**kwargs) -> Suite`` under ``name`` (also accepts name prefixes, see
    :func:`get_suite`)."""
    _REGISTRY[name] = factory


def available_suites() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def get_suite(name: str, **kwargs: Any) -> Suite:
    """Builds a registered suite by name, e.g. ``get_suite("pointmaze")``.

    Raises:
        ValueError: for an unknown suite name.
    """
    _load_builtin()
    if name not in _REGISTRY:
        raise ValueError(f"unknown suite {name!r}; available: {', '.join(available_suites())}")
    try:
        return _REGISTRY[name](**kwargs)
    except TypeError as e:  # an unknown or missing keyword argument
        raise ValueError(f"suite {name!r} does not take {sorted(kwargs)}: {e}") from None


def task_names(words: Sequence[str]) -> list[str]:
    """Task names as the command lines take them, space- or comma-separated (``a b`` or ``a,b``).

    Examples:
        >>> task_names(["s3_2-g1_1,s3_2-g4_4", "s3_4-g4_6"])
        ['s3_2-g1_1', 's3_2-g4_4', 's3_4-g4_6']
    """
    return [name for word in words for name in word.split(",") if name]


def wrap_gym(make_gym_env: Callable[[], gym.Env], max_episode_steps: int, num_envs: int | None = None,
             seed: int | None = None, info_keys: tuple[str, ...] = ("success",),
             **wrapper_kwargs: Any) -> TransformedEnv:
    """A gymnasium env factory as a TorchRL env: ``GymWrapper`` + boolean info entries (e.g.
    ``("next", "success")``) + ``StepCounter(max_episode_steps)``.

    Args:
        make_gym_env: zero-argument factory of one gymnasium env (already truncating at
            ``max_episode_steps`` and casting its info values, see docs/design.md).
        max_episode_steps: episode length.
        num_envs: ``None`` for one env (batch ``[]``), else a ``SyncVectorEnv`` of that many
            (batch ``[num_envs]``, autoreset disabled: TorchRL resets the whole batch).
        seed: seeds the env (env ``i`` of a batch gets ``seed + i``).
        info_keys: boolean info entries read into the tensordict, shape ``[1]`` per env.
        wrapper_kwargs: passed to ``GymWrapper`` (e.g. ``device``).
    """
    if num_envs is None:
        gym_env, shape = make_gym_env(), (1,)
    else:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        gym_env = gym.vector.SyncVectorEnv([make_gym_env] * num_envs,
                                           autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        shape = (num_envs, 1)
    env = GymWrapper(gym_env, **wrapper_kwargs)
    env.set_info_dict_reader(default_info_dict_reader(
        list(info_keys), spec={k: Categorical(2, shape=shape, dtype=torch.bool) for k in info_keys}))
    env = TransformedEnv(env, StepCounter(max_steps=max_episode_steps))
    if seed is not None:
        env.set_seed(seed)
    return env


def seed_episodes(env: TransformedEnv, seeds: list[int]) -> None:
    """Seeds every env of a batch from :func:`wrap_gym` with its own seed (what ``env.set_seed``
    does with ``seed + i``), so the next episodes depend on these seeds only."""
    gym_env = getattr(env.base_env, "_env", None)
    if isinstance(gym_env, gym.vector.VectorEnv):
        if len(seeds) != gym_env.num_envs:
            raise ValueError(f"{len(seeds)} seeds for {gym_env.num_envs} envs")
        gym_env.reset(seed=[int(s) for s in seeds])
    else:
        (seed,) = seeds
        env.set_seed(int(seed))


def free_render_contexts(renderer) -> None:
    """Frees the MuJoCo render contexts of a gymnasium ``MujocoRenderer``, each under its own
    OpenGL context; call it before the env's ``close()``.

    gymnasium's ``close()`` destroys every viewer's OpenGL context but leaves its ``MjrContext``
    to the garbage collector, whose ``mjr_freeContext`` then deletes the framebuffers of whatever
    context is current at that moment: another env's renderer, whose frames from then on come out
    black (measured: a video recorded after a closed rendered env turned black from its second
    frame when a collection fell inside its episode). Freeing twice is harmless.

    Args:
        renderer: a ``gymnasium.envs.mujoco.mujoco_rendering.MujocoRenderer`` (or ``None``: an
            env made without ``render_mode``).
    """
    for viewer in getattr(renderer, "_viewers", {}).values():
        viewer.make_context_current()
        viewer.con.free()


def _load_builtin() -> None:
    # importing the modules registers the built-in suites
    from torchrl_hdt.envs import metaworld, pointmaze  # noqa: F401

