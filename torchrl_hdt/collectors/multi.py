"""Rollouts over several processes with TorchRL's ``MultiSyncCollector``, the data of one process.

A batch of ``N`` envs of one task is split into contiguous slices (:func:`split_batch`), one per
worker process; every worker steps its slice as one batched env and the collector concatenates
the slices back into ``[N, T]``. The data equal those of the single-process path for the same
seeds because nothing random depends on which process holds an env:

* env seeds are per episode (the same lists the single-process path gives
  :func:`~torchrl_hdt.envs.suite.seed_episodes`), each worker seeding its slice of them;
* across iterations of a long-lived collector, :class:`EnvSlice` seeds its envs at every reset
  with the seeds of the current iteration (a reset that follows steps starts the next one), so
  however many resets TorchRL's collector issues between two batches, the episodes start where
  the single-process path starts them;
* exploration that draws for the whole batch at once (ε-greedy) is wrapped in
  :class:`ExplorationSlice`: every worker draws the whole batch's random numbers from the same
  seeded generator and keeps its rows.

Workers are forked on Linux (:func:`start_method`; spawned workers import torch, TorchRL and the
simulator anew, ~45 s each measured on a loaded 2-core machine) and run one torch thread.

Many machines: TorchRL's ``torchrl.collectors.distributed`` (``DistributedCollector``,
``RPCCollector``, ``RayCollector``) take the same env factories and policy; not used nor tested
here (Ray is not a dependency), see the README's "Beyond one CPU".
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import sys
from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import MultiSyncCollector
from torchrl.data import Unbounded
from torchrl.envs import Transform

from torchrl_hdt.collectors.online import make_rollout_env
from torchrl_hdt.envs.suite import seed_episodes

__all__ = ["split_batch", "EnvSlice", "ExplorationSlice", "start_method", "make_multi_collector",
           "rollout_env_slice"]


def split_batch(n: int, workers: int) -> list[range]:
    """``range(n)`` cut into at most ``workers`` contiguous, non-empty slices of near-equal sizes.

    Examples:
        >>> split_batch(5, 2)
        [range(0, 3), range(3, 5)]
        >>> split_batch(1, 4)
        [range(0, 1)]
    """
    if n < 1 or workers < 1:
        raise ValueError(f"need n >= 1 envs and workers >= 1, got n={n}, workers={workers}")
    workers = min(workers, n)
    bounds = [-(-n * w // workers) for w in range(workers + 1)]  # the larger slices first
    return [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


class EnvSlice(Transform):
    """Marks a batch of envs as rows ``[start, start + n)`` of a larger batch and seeds them.

    Writes, at reset and step, ``index_key`` (int64 ``[n, 1]``: every env's row in the larger
    batch) and ``iteration_key`` (int64 ``[n, 1]``: the iteration the episodes belong to), both
    read by :class:`ExplorationSlice`. With ``seeds`` (``iteration -> the larger batch's episode
    seeds``), every reset first seeds the envs with their rows of ``seeds(iteration)``
    (:func:`~torchrl_hdt.envs.suite.seed_episodes`). ``iteration`` starts at ``first`` and moves on
    at the first reset after a step: the envs must run whole episodes in lockstep, one batch of
    episodes per iteration (what :func:`make_multi_collector` collects).

    Args:
        start: the first env's row in the larger batch.
        seeds: ``iteration -> sequence of seeds`` of the larger batch, or one sequence for every
            iteration (``None``: no seeding).
        first: the first iteration.
        index_key, iteration_key: where the rows and the iteration go.
    """

    def __init__(self, start: int, seeds: Callable[[int], Sequence[int]] | Sequence[int] | None = None, first: int = 0,
                 index_key: str = "env_index", iteration_key: str = "iteration"):
        super().__init__(in_keys=[], out_keys=[index_key, iteration_key])
        self.start, self.seeds, self.iteration = start, seeds, first
        self.index_key, self.iteration_key = index_key, iteration_key
        self._stepped = False

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = self.parent.batch_size
        rows = torch.arange(self.start, self.start + batch.numel()).reshape(*batch, 1)
        tensordict.set(self.index_key, rows)
        return tensordict.set(self.iteration_key, torch.full_like(rows, self.iteration))

    def _reset_env_preprocess(self, tensordict):
        if self._stepped:
            self.iteration += 1
        if self.seeds is not None:
            n = self.parent.batch_size.numel()
            seeds = self.seeds(self.iteration) if callable(self.seeds) else self.seeds
            seed_episodes(self.parent, list(seeds)[self.start:self.start + n])
        self._stepped = False
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._stepped = True
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec):
        for key in (self.index_key, self.iteration_key):
            observation_spec[key] = Unbounded((*self.parent.batch_size, 1), dtype=torch.int64,
                                              device=observation_spec.device)
        return observation_spec


class ExplorationSlice(TensorDictModuleBase):
    """Runs ``exploration`` on the whole batch of ``total`` envs, keeping this worker's rows.

    The rows are read from ``index_key`` (written by :class:`EnvSlice`); the other rows' actions
    are zeros, so an exploration whose random draws depend only on the batch's shape (such as
    :class:`~torchrl_hdt.collectors.EpsilonGreedy`) makes the same draws for an env in any worker.
    With ``seeds`` (``iteration -> seed``), the exploration is re-seeded (``set_seed``) at the first
    step of every batch of episodes (every ``step_count`` zero) with the seed of the iteration the
    env says it is in (``iteration_key``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hdt.collectors import EpsilonGreedy
        >>> whole = EpsilonGreedy(0.5, seed=0)(TensorDict(action=torch.zeros(4, 2), batch_size=[4]))
        >>> part = ExplorationSlice(EpsilonGreedy(0.5, seed=0), total=4)
        >>> td = part(TensorDict(action=torch.zeros(2, 2), env_index=torch.tensor([[2], [3]]), batch_size=[2]))
        >>> torch.equal(td["action"], whole["action"][2:])
        True
    """

    def __init__(self, exploration: TensorDictModuleBase, total: int, seeds: Callable[[int], int] | None = None,
                 action_key: str = "action", index_key: str = "env_index", iteration_key: str = "iteration",
                 step_count_key: str = "step_count"):
        super().__init__()
        self.exploration, self.total, self.seeds = exploration, total, seeds
        self.action_key, self.index_key = action_key, index_key
        self.iteration_key, self.step_count_key = iteration_key, step_count_key
        self.in_keys = [action_key, index_key]
        self.out_keys = list(exploration.out_keys)

    def set_seed(self, seed: int) -> None:
        self.exploration.set_seed(seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.seeds is not None and not bool(tensordict.get(self.step_count_key).any()):
            self.exploration.set_seed(self.seeds(int(tensordict.get(self.iteration_key).reshape(-1)[0])))
        action = tensordict.get(self.action_key)
        rows = tensordict.get(self.index_key).reshape(-1)
        full = torch.zeros(self.total, action.shape[-1], dtype=action.dtype, device=action.device)
        full[rows] = action.reshape(-1, action.shape[-1])
        out = self.exploration(TensorDict({self.action_key: full}, batch_size=[self.total]))
        for key in self.out_keys:
            value = out.get(key)[rows]
            tensordict.set(key, value.reshape(*tensordict.batch_size, *value.shape[1:]))
        return tensordict


@contextlib.contextmanager
def start_method(method: str | None = None):
    """Makes ``method`` (default: ``fork`` on Linux, ``spawn`` elsewhere) the global
    multiprocessing start method inside the block, as TorchRL's multi-process collectors read it
    when they start their workers; the previous setting is restored after."""
    method = method or ("fork" if sys.platform.startswith("linux") else "spawn")
    previous = mp.get_start_method(allow_none=True)
    mp.set_start_method(method, force=True)
    try:
        yield
    finally:
        mp.set_start_method(previous, force=True)


def make_multi_collector(env_factories: Sequence[Callable], policy=None, *, frames_per_batch: Sequence[int],
                         policy_factories: Sequence[Callable] | None = None, total_frames: int = -1,
                         reset_at_each_iter: bool = True) -> MultiSyncCollector:
    """TorchRL's ``MultiSyncCollector``, one worker per env factory, concatenating the workers'
    batches along the env dimension (``cat_results=0``), workers forked where possible
    (:func:`start_method`), one torch thread each.

    Args:
        env_factories: one zero-argument env factory per worker (a batched env each).
        policy: the policy every worker runs (its weights are shared with the workers; call
            ``update_policy_weights_()`` after changing them); or ``policy_factories``.
        frames_per_batch: every worker's frames per batch (e.g. ``n_envs * episode_length``).
        policy_factories: one zero-argument policy factory per worker, for policies without
            weights that differ by worker (e.g. seeded noise).
        total_frames: frames before the collector stops (``-1``: never).
        reset_at_each_iter: reset the envs before every batch.
    """
    with start_method():
        return MultiSyncCollector(
            list(env_factories), policy, policy_factory=None if policy_factories is None else list(policy_factories),
            frames_per_batch=list(frames_per_batch), total_frames=total_frames, cat_results=0,
            reset_at_each_iter=reset_at_each_iter, trust_policy=True, auto_register_policy_transforms=False,
            num_sub_threads=1, use_buffers=True)  # static specs: preallocated batches


def rollout_env_slice(suite, task, rows: range, target_return: float,
                      seeds: Callable[[int], Sequence[int]] | None = None, first: int = 0, **env_kwargs):
    """Rows ``rows`` of a :func:`~torchrl_hdt.collectors.make_rollout_env` batch as their own
    batched env, with :class:`EnvSlice` (the rows' index, and their seeds of every iteration)."""
    env = make_rollout_env(suite, task, len(rows), target_return, **env_kwargs)
    return env.append_transform(EnvSlice(rows.start, seeds, first))
