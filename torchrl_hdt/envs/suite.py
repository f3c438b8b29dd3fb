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

An expert (from :meth:`Suite.make_expert`) is a callable ``TensorDictBase -> TensorDictBase`` that
reads ``"expert_observation"`` (batched or not) and writes ``"action"`` in ``[-1, 1]``, so it plugs
into a ``Collector`` like any policy.
"""
from __future__ import annotations

import abc
import functools
from dataclasses import dataclass, field
from typing import Any, Callable

import torch

__all__ = ["Task", "Suite", "register_suite", "get_suite", "available_suites"]


@dataclass(frozen=True)
class Task:
    """One entry of a suite's task table.

    Args:
        task_id: index into the suite's task table (train tasks first, then test tasks).
        name: unique, human-readable name (e.g. ``"bin-picking-v3"`` or ``"s3_3-g1_1"``).
        split: ``"train"`` or ``"test"``.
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
    obs_dim: int
    act_dim: int
    max_episode_steps: int

    @property
    @abc.abstractmethod
    def tasks(self) -> list[Task]:
        """All tasks, train tasks first; ``tasks[i].task_id == i``."""

    def tasks_in(self, split: str) -> list[Task]:
        """The tasks of one split (``"train"`` or ``"test"``)."""
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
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
    def make_env(self, task: int | str | Task, seed: int | None = None, **kwargs: Any):
        """A TorchRL env for ``task`` with the keys described in this module's docstring."""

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
    return _REGISTRY[name](**kwargs)


def _load_builtin() -> None:
    # importing the modules registers the built-in suites
    from torchrl_hdt.envs import metaworld, pointmaze  # noqa: F401

