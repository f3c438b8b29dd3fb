"""Multi-task batches of Algorithm 1: M context windows of every task, each with a demo of its task.

Written by hand rather than with TorchRL's ``SliceSampler`` / ``TensorDictReplayBuffer``:

* a window ending at step ``t < K - 1`` must be *left-padded* to ``K`` steps with a ``mask``
  (``SliceSampler`` returns shorter slices, or none, at episode starts);
* the batch must hold exactly ``M`` windows of every task (a per-task stratification);
* each window is paired with a whole demonstration of its own task, one per task and batch
  (Algorithm 1: "a demo :math:`h^o_i` from :math:`P_i`" for the task's M windows), so the
  hypernetwork encodes one demo per task per update however many demos a task has.

Each is a few index-tensor ops over the datasets held in memory, one gather per key for the whole
batch (:func:`gather_windows`); there is no per-sample Python loop. The data are copied into RAM
(on ``device``) once: Meta-World at the paper's volume (45 tasks x 1000 episodes x 200 steps) takes
about 1.6 GB, PointMaze's (50 x 100 x 300) about 55 MB. Keeping the memmaps and gathering task
by task instead was measured 3x slower (23 ms against 8 ms per 45 x 16 x 20 batch, loaded CPU).
About half of a batch's time is writing the demos out: ``[B, H, obs]`` is 22 MB for Meta-World.

Values are raw (unnormalised): the model normalises them with ``dataset.stats``, the same way at
rollout time.

Batch keys (``B = n_tasks * M``, ``K`` the context, ``H = T`` the demo length):

==============================  ==================  =========================================
key                             shape               meaning
==============================  ==================  =========================================
``observation``                 ``[B, K, obs]``     float32, steps ``t-K+1 .. t``
``action``                      ``[B, K, act]``     float32, the targets
``return_to_go``                ``[B, K, 1]``       float32, raw
``timestep``                    ``[B, K]``          int64
``mask``                        ``[B, K]``          bool, False on the left padding (zeros)
``task_id``                     ``[B]``             int64, the suite's task id
``("demo", "observation")``     ``[B, H, obs]``     a whole noise-free demo of the same task
``("demo", "return_to_go")``    ``[B, H, 1]``
``("demo", "timestep")``        ``[B, H]``
``("demo", "mask")``            ``[B, H]``          all True (demos are whole episodes; with
                                                    ``demo_crop``: False on a cropped demo's tail)
``("demo", "id")``              ``[B]``             int64, which demo (equal ids: the same demo)
``("demo", "action")``          ``[B, H, act]``     only with ``demo_actions=True`` (meta-IL)
==============================  ==================  =========================================

Rows ``i * M .. (i + 1) * M - 1`` belong to the ``i``-th task of ``sampler.tasks``.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.envs.suite import Task

__all__ = ["MultiTaskSampler", "demo_batch", "gather_windows", "gather_demos"]

WINDOW_KEYS = ("observation", "action", "return_to_go")
DEMO_KEYS = ("observation", "return_to_go")
DEMO_SOURCES = ("demos", "demos+episodes")


def gather_windows(episodes: TensorDictBase, episode: torch.Tensor, end: torch.Tensor,
                   context: int) -> TensorDict:
    """Left-padded windows of ``context`` steps ending at step ``end`` of episode ``episode``.

    Args:
        episodes: ``[N, T]`` episodes (any keys with the two batch dims).
        episode: ``[B]`` int64 episode indices into ``N``.
        end: ``[B]`` int64 last step of each window, in ``[0, T)``.
        context: ``K``.

    Returns:
        A ``[B, K]`` TensorDict of ``episodes``' keys plus ``"timestep"`` (int64) and ``"mask"``
        (bool, False on the left padding); padded entries are zero.

    Examples:
        >>> eps = TensorDict({"x": torch.arange(10.0).reshape(2, 5, 1)}, [2, 5])
        >>> w = gather_windows(eps, torch.tensor([1]), torch.tensor([1]), context=3)
        >>> w["x"][0, :, 0].tolist(), w["timestep"][0].tolist(), w["mask"][0].tolist()
        ([0.0, 5.0, 6.0], [0, 0, 1], [False, True, True])
    """
    steps = end.unsqueeze(-1) + torch.arange(1 - context, 1, device=end.device)  # [B, K]
    mask = steps >= 0
    steps = steps.clamp_min(0)
    out = episodes[episode.unsqueeze(-1), steps]

    def zero_padding(x: torch.Tensor) -> torch.Tensor:
        return x.masked_fill_(~mask.view(*mask.shape, *(1,) * (x.ndim - 2)), 0)

    out = out.apply_(zero_padding)
    out.set("timestep", steps.masked_fill_(~mask, 0))
    out.set("mask", mask)
    return out


def gather_demos(demos: TensorDictBase, index: torch.Tensor, start: torch.Tensor | None = None) -> TensorDict:
    """Whole demonstrations ``demos[index]`` (``[B, H]``) with ``"timestep"`` and an all-True ``"mask"``;
    with ``start`` (``[B]`` steps), each one's suffix from step ``start`` instead, moved to the front
    and timed from 0 as a demonstration that starts there would be, its tail ``mask=False``.

    Examples:
        >>> demos = TensorDict({"observation": torch.zeros(3, 4, 2)}, [3, 4])
        >>> d = gather_demos(demos, torch.tensor([2, 0]))
        >>> d["observation"].shape, d["timestep"][0].tolist(), bool(d["mask"].all())
        (torch.Size([2, 4, 2]), [0, 1, 2, 3], True)
        >>> demos = TensorDict({"observation": torch.arange(4.0).reshape(1, 4, 1)}, [1, 4])
        >>> d = gather_demos(demos, torch.tensor([0]), start=torch.tensor([1]))
        >>> d["observation"][0, :, 0].tolist(), d["timestep"][0].tolist(), d["mask"][0].tolist()
        ([1.0, 2.0, 3.0, 3.0], [0, 1, 2, 3], [True, True, True, False])
    """
    length = demos.shape[1]
    steps = torch.arange(length, device=index.device).repeat(len(index), 1)
    if start is None:
        out = demos[index]
        mask = torch.ones(len(index), length, dtype=torch.bool, device=index.device)
    else:
        if bool(((start < 0) | (start >= length)).any()):
            raise ValueError(f"demo crop starts must be in [0, {length}), got {start.tolist()}")
        source = (steps + start[:, None]).clamp(max=length - 1)  # the tail repeats the last step, masked out
        out = demos[index[:, None], source]
        mask = steps < length - start[:, None]
    out.set("timestep", steps)
    out.set("mask", mask)
    return out


def _batch(episodes: TensorDictBase, demos: TensorDictBase, episode: torch.Tensor, end: torch.Tensor,
           demo: torch.Tensor, task_id: torch.Tensor, context: int,
           demo_start: torch.Tensor | None = None) -> TensorDict:
    out = gather_windows(episodes, episode, end, context)
    out.batch_size = out.batch_size[:1]
    out.set("task_id", task_id)
    demo_td = gather_demos(demos, demo, demo_start)
    demo_td.batch_size = demo_td.batch_size[:1]
    demo_td.set("id", demo)  # samples sharing a demo share one hypernetwork encoding
    out.set("demo", demo_td)
    return out


def _same_length(tds: list[TensorDictBase]) -> int:
    sizes = {td.shape[0] for td in tds}
    if len(sizes) != 1:
        raise ValueError(f"every task must have as many episodes (demos) as the others, got {sizes}")
    return sizes.pop()


class MultiTaskSampler:
    """Algorithm 1's batch: ``M`` windows of ``K`` steps of every task, each with a demo of its task.

    A window ends at a uniformly drawn step ``t`` of a uniformly drawn episode of its task and covers
    steps ``t-K+1 .. t`` (left-padded with zeros and ``mask=False`` before the episode start). Each
    task's ``M`` windows are paired with one demonstration drawn uniformly from its demos. See the module
    docstring for the keys and shapes.

    Args:
        dataset: an :class:`~torchrl_hdt.data.dataset.ExpertDataset`.
        tasks: task names, ids or :class:`Task` s (default: the dataset's training tasks; only
            training tasks have episodes).
        batch_per_task: ``M``.
        context: ``K``.
        demo_actions: also return ``("demo", "action")`` (meta-IL); the hypernetwork never reads it.
        demos_from: where a window's demonstration is drawn from: ``"demos"`` (the task's
            noise-free demonstrations, the paper's) or ``"demos+episodes"`` (those and the task's
            noisy training episodes: more distinct demonstrations per task for the hypernetwork;
            their actions are never read unless ``demo_actions``).
        demo_crop: the largest fraction of a demonstration's steps cut from its start: each
            task's demo of a batch is its suffix from a step drawn uniformly in ``[0, demo_crop *
            H]``, timed from 0 (see :func:`gather_demos`), so the hypernetwork also reads
            demonstrations that start where none of the task's own do (0: whole demos, the paper's).
        device: where the data live and batches are made.
        seed: seed of the sampler's generator (``None``: drawn from torch's global RNG).
        shard: ``(rank, world_size)`` of data-parallel training: every rank draws the whole
            batch's indices with the same generator but gathers only its ``M / world_size``
            windows of every task, so the ranks' shards together are exactly the batch one
            process would sample (and every rank's generator state is the same: one checkpoint
            resumes them all). ``M`` must divide evenly.

    Examples:
        >>> import tempfile
        >>> from torchrl_hdt.data.collect import collect
        >>> out = tempfile.mkdtemp()
        >>> _ = collect("pointmaze", out, episodes=2, demos=1, tasks=["s3_3-g1_1", "s4_4-g2_2"],
        ...             suite_kwargs={"max_episode_steps": 30}, progress=False)
        >>> sampler = MultiTaskSampler(ExpertDataset(out), batch_per_task=4, context=20, seed=0)
        >>> batch = sampler.sample()
        >>> batch.shape, batch["observation"].shape, batch["demo", "observation"].shape
        (torch.Size([8]), torch.Size([8, 20, 6]), torch.Size([8, 30, 6]))
        >>> batch["task_id"].tolist()
        [0, 0, 0, 0, 30, 30, 30, 30]
    """

    def __init__(self, dataset: ExpertDataset, tasks: Sequence[int | str | Task] | None = None,
                 batch_per_task: int = 16, context: int = 20, demo_actions: bool = False,
                 demos_from: str = "demos", device: torch.device | str = "cpu", seed: int | None = None,
                 shard: tuple[int, int] = (0, 1), demo_crop: float = 0.0):
        rank, world = shard
        if not 0 <= rank < world or batch_per_task % world:
            raise ValueError(f"shard {shard}: need 0 <= rank < world_size and batch_per_task "
                             f"({batch_per_task}) a multiple of world_size")
        self.dataset = dataset
        self.tasks = [dataset.task(t) for t in tasks] if tasks is not None else dataset.tasks("train")
        if not self.tasks:
            raise ValueError(f"no tasks to sample from in {dataset.root}")
        if demos_from not in DEMO_SOURCES:
            raise ValueError(f"demos_from must be one of {DEMO_SOURCES}, got {demos_from!r}")
        if not 0.0 <= demo_crop < 1.0:
            raise ValueError(f"demo_crop must be in [0, 1), got {demo_crop}")
        self.demo_crop = demo_crop
        self.batch_per_task, self.context, self.demo_actions = batch_per_task, context, demo_actions
        self.device = torch.device(device)
        demo_keys = DEMO_KEYS + (("action",) if demo_actions else ())
        episodes = [dataset.episodes(t).select(*WINDOW_KEYS) for t in self.tasks]  # memmaps
        demos = [dataset.demos(t).select(*demo_keys) for t in self.tasks]
        if demos_from == "demos+episodes":
            demos = [torch.cat([d, dataset.episodes(t).select(*demo_keys)]) for d, t in zip(demos, self.tasks)]
        self.n_episodes, self.n_demos = _same_length(episodes), _same_length(demos)
        # one copy from the memmaps into RAM: [n_tasks * E, T], task i at rows i * E .. (i + 1) * E - 1
        self._episodes = torch.cat(episodes).to(self.device)
        self._demos = torch.cat(demos).to(self.device)
        self.generator = torch.Generator(self.device)
        self.generator.manual_seed(seed if seed is not None else int(torch.randint(2**62, ())))
        n = len(self.tasks)
        self._task_index = torch.arange(n, device=self.device).repeat_interleave(batch_per_task)
        self._task_id = torch.tensor([t.task_id for t in self.tasks],
                                     device=self.device).repeat_interleave(batch_per_task)
        share = batch_per_task // world  # this rank's rows of every task's M
        rows = torch.arange(n * batch_per_task, device=self.device).reshape(n, batch_per_task)
        self._rows = rows[:, rank * share:(rank + 1) * share].reshape(-1)

    @property
    def batch_size(self) -> int:
        """``n_tasks * M``: the indices drawn per batch (a shard gathers ``len(sample())`` of them)."""
        return len(self._task_index)

    def _randint(self, high: int) -> torch.Tensor:
        return torch.randint(high, (self.batch_size,), generator=self.generator, device=self.device)

    def _per_task(self, high: int) -> torch.Tensor:
        """One draw per task, shared by its M windows (drawn per window, the first kept: the same
        random stream as per-window draws, so one-demo datasets sample exactly as they did)."""
        drawn = self._randint(high).reshape(-1, self.batch_per_task)[:, :1]
        return drawn.expand(-1, self.batch_per_task).reshape(-1)

    def sample(self) -> TensorDict:
        """One batch ``[n_tasks * M]`` (keys in the module docstring)."""
        length = self._episodes.shape[1]
        episode = self._task_index * self.n_episodes + self._randint(self.n_episodes)
        demo = self._task_index * self.n_demos + self._per_task(self.n_demos)  # windows of a task share its demo
        end, rows = self._randint(length), self._rows
        # a cropped demo's suffix is the task's too: its windows share one encoding
        start = self._per_task(int(self.demo_crop * self._demos.shape[1]) + 1)[rows] if self.demo_crop else None
        return _batch(self._episodes, self._demos, episode[rows], end[rows], demo[rows],
                      self._task_id[rows], self.context, start)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(tasks={len(self.tasks)}, batch_per_task={self.batch_per_task}, "
                f"context={self.context}, episodes/task={self.n_episodes}, demos/task={self.n_demos}, "
                f"demo_actions={self.demo_actions}, demo_crop={self.demo_crop}, device={self.device})")


def demo_batch(demos: TensorDictBase, batch_size: int, context: int, demo_actions: bool = False,
               task_id: int = -1, generator: torch.Generator | None = None) -> TensorDict:
    """Algorithm 4's (meta-IL) batch: ``M`` windows of the demonstration, each paired with it.

    The windows (with their expert ``"action"`` targets) are drawn as in :class:`MultiTaskSampler`
    from the given demonstration(s), and each is paired with the demonstration it comes from, without
    actions unless ``demo_actions``. The keys are those of :class:`MultiTaskSampler`'s batches.

    Args:
        demos: the demonstration(s) in the dataset layout, ``[T]`` or ``[D, T]`` (e.g.
            ``dataset.demos(test_task)``).
        batch_size: ``M``.
        context: ``K``.
        demo_actions: also return ``("demo", "action")``.
        task_id: the value of ``"task_id"`` (default -1: unknown).
        generator: random generator on the demos' device.

    Examples:
        >>> T = 50
        >>> demo = TensorDict({"observation": torch.randn(T, 6), "action": torch.rand(T, 2),
        ...                    "return_to_go": torch.rand(T, 1)}, [T])
        >>> batch = demo_batch(demo, batch_size=16, context=20, task_id=55)
        >>> batch.shape, batch["action"].shape, ("demo", "action") in batch.keys(True)
        (torch.Size([16]), torch.Size([16, 20, 2]), False)
    """
    if demos.batch_dims == 1:
        demos = demos.unsqueeze(0)
    n_demos, length = demos.shape
    device = demos.device or torch.device("cpu")
    demo_keys = DEMO_KEYS + (("action",) if demo_actions else ())
    index = torch.randint(n_demos, (batch_size,), generator=generator, device=device)
    end = torch.randint(length, (batch_size,), generator=generator, device=device)
    task = torch.full((batch_size,), task_id, dtype=torch.int64, device=device)
    demos = demos.to_tensordict()  # plain tensors, even if memory-mapped
    return _batch(demos.select(*WINDOW_KEYS), demos.select(*demo_keys), index, end, index, task, context)
