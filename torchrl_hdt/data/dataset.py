"""The on-disk expert dataset: one memory-mapped TensorDict per task, plus metadata and statistics.

Layout of a dataset directory ``DIR`` (this is the contract the trainers read):

* ``meta.json``: ``format_version``, ``suite`` (registry name), ``suite_kwargs`` (constructor
  kwargs), ``episodes`` (noisy expert episodes per training task), ``demos`` (noise-free
  demonstrations per task), ``noise`` (Gaussian action-noise std), ``seed``, ``obs_dim``,
  ``act_dim``, ``episode_length`` (``T``), ``task_names`` (the ``--tasks`` selection, ``null``
  for all) and ``tasks`` (``[{"task_id", "name", "split"}, ...]``, ``task_id`` being the index
  into the suite's task table).
* ``episodes/<task_name>/``: a ``TensorDict.memmap`` of batch size ``[E, T]`` for every training
  task, with the keys of :data:`EPISODE_KEYS`:

  - ``"observation"`` float32 ``[E, T, obs_dim]``: what the agent sees (never the expert's view);
  - ``"action"`` float32 ``[E, T, act_dim]``: the action executed (noise included, in [-1, 1]);
  - ``("next", "reward")`` float32 ``[E, T, 1]``;
  - ``("next", "success")`` and ``("next", "done")`` bool ``[E, T, 1]``;
  - ``"return_to_go"`` float32 ``[E, T, 1]``: ``rtg_t = sum_{i >= t} r_i`` (undiscounted);
  - ``"timestep"`` int64 ``[E, T]``: ``0 .. T-1``.

  Episodes only end by truncation, so every episode of a suite has the same length ``T``.
* ``demos/<task_name>/``: the same layout, ``[D, T]``, noise-free, for every task (train and test).
* ``stats.json``: state normalisation from the *training* tasks' episodes only (never a test task,
  nor any demo): ``obs_loc`` (per-dimension mean), ``obs_scale`` (per-dimension std clamped from
  below at :data:`OBS_SCALE_MIN`, so that a dimension constant in training, e.g. Meta-World's hidden
  goal, cannot blow up when it moves at test time), ``return_scale`` (the largest absolute training
  episode return, 1.0 if all are zero: training returns-to-go divided by it lie in [-1, 1]) and
  ``tasks`` (the tasks they come from).

Each key of a task part is one raw C-order array file, ``<key>.memmap`` (``next/reward.memmap``
for a nested key), and ``manifest.json`` records every file's shape, dtype, size in bytes and
BLAKE2b hash. A part is written into a hidden temporary sibling and renamed into place only once
complete, manifest included (:func:`write_task`), and the JSON files are replaced atomically
(:func:`torchrl_hdt.io.write_json`), so a directory that exists is a complete part: an interrupted collection
never leaves a half-written task that looks complete.

Loading checks every file's size against its recorded shape before mapping it, and maps it
privately (copy-on-write): writing into a loaded tensor never reaches the file, and a truncated
file is an error naming the task and the command that recollects it, never zeros.
:meth:`ExpertDataset.verify` also checks the hashes. Parts written before manifests existed
(tensordict's ``TensorDict.memmap`` layout, same file names) load with their shapes taken from
``meta.json``: sizes are checked, hashes cannot be.

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from torchrl_hdt.io import write_json
    >>> root = tempfile.mkdtemp()
    >>> T = 4
    >>> write_json(f"{root}/meta.json", {
    ...     "format_version": 1, "suite": "toy", "suite_kwargs": {}, "episodes": 2, "demos": 1,
    ...     "noise": 0.1, "seed": 0, "obs_dim": 3, "act_dim": 1, "episode_length": T,
    ...     "task_names": None, "tasks": [{"task_id": 0, "name": "a", "split": "train"},
    ...               {"task_id": 1, "name": "b", "split": "test"}]})
    >>> def rollout(n):  # what ``env.rollout`` returns, stacked over ``n`` episodes
    ...     done = torch.zeros(n, T, 1, dtype=torch.bool)
    ...     done[:, -1] = True
    ...     return TensorDict({"observation": torch.randn(n, T, 3), "action": torch.rand(n, T, 1),
    ...                        "next": {"reward": torch.ones(n, T, 1), "done": done,
    ...                                 "success": done.clone()}}, [n, T])
    >>> write_task(root, "episodes", "a", episode_layout(rollout(2)))
    >>> write_task(root, "demos", "a", episode_layout(rollout(1)))
    >>> write_task(root, "demos", "b", episode_layout(rollout(1)))
    >>> write_json(f"{root}/stats.json", compute_stats(ExpertDataset(root)))
    >>> data = ExpertDataset(root)
    >>> data.is_complete()
    True
    >>> data.episodes("a")["return_to_go"][0, :, 0].tolist()
    [4.0, 3.0, 2.0, 1.0]
    >>> data.stats["return_scale"]
    4.0
"""
from __future__ import annotations

import hashlib
import json
import logging
import shlex
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives.value.functional import reward2go

from torchrl_hdt.envs.suite import TASK_SPLITS, Task
from torchrl_hdt.io import atomic_path, read_json, write_json

__all__ = ["EPISODE_KEYS", "OBS_SCALE_MIN", "PARTS", "ExpertDataset", "episode_layout", "return_to_go",
           "part_bytes", "write_task", "compute_stats", "collect_command"]

log = logging.getLogger("torchrl_hdt")

#: the keys of every ``episodes/<task>`` and ``demos/<task>`` TensorDict
EPISODE_KEYS = ("observation", "action", ("next", "reward"), ("next", "success"), ("next", "done"),
                "return_to_go", "timestep")
#: lower bound of ``stats.json``'s ``obs_scale``
OBS_SCALE_MIN = 1e-2
#: the two per-task parts of a dataset
PARTS = ("episodes", "demos")
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
#: the keys of ``meta.json`` a dataset needs
META_KEYS = ("suite", "episodes", "demos", "noise", "seed", "obs_dim", "act_dim", "episode_length", "tasks")


def _file(key: str | tuple) -> str:
    """The file of a key inside a task part: ``"observation.memmap"``, ``"next/reward.memmap"``."""
    return "/".join(key if isinstance(key, tuple) else (key,)) + ".memmap"


def _layout(n: int, length: int, obs_dim: int, act_dim: int) -> dict[str, tuple[list, torch.dtype]]:
    """``{file: (shape, dtype)}`` of a part of ``n`` episodes of ``length`` steps."""
    step = {"observation": ([obs_dim], torch.float32), "action": ([act_dim], torch.float32),
            ("next", "reward"): ([1], torch.float32), ("next", "success"): ([1], torch.bool),
            ("next", "done"): ([1], torch.bool), "return_to_go": ([1], torch.float32),
            "timestep": ([], torch.int64)}
    return {_file(k): ([n, length, *step[k][0]], step[k][1]) for k in EPISODE_KEYS}


def part_bytes(n: int, length: int, obs_dim: int, act_dim: int) -> int:
    """Bytes on disk of a task part of ``n`` episodes of ``length`` steps (what a collection needs).

    Examples:
        >>> part_bytes(1, 1, obs_dim=3, act_dim=2)  # 5 float32, 1 float32 reward and return, 2 bool, 1 int64
        38
    """
    return sum(_nbytes(shape, dtype) for shape, dtype in _layout(n, length, obs_dim, act_dim).values())


def _nbytes(shape: list, dtype: torch.dtype) -> int:
    return torch.Size(shape).numel() * dtype.itemsize


def _digest(data) -> str:
    return hashlib.blake2b(data).hexdigest()


def _file_digest(path: Path) -> str:
    h = hashlib.blake2b()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 24):
            h.update(chunk)
    return h.hexdigest()


def return_to_go(reward: torch.Tensor) -> torch.Tensor:
    """Undiscounted returns-to-go along the time dim ``-2``: ``rtg_t = sum_{i >= t} r_i``, by
    TorchRL's :func:`~torchrl.objectives.value.functional.reward2go` (``gamma=1``, each episode
    done at its last step).

    Summed in float64 (exact for long episodes of dense rewards), returned in ``reward``'s dtype.

    Args:
        reward: ``[..., T, 1]`` rewards of whole episodes.

    Examples:
        >>> return_to_go(torch.tensor([[1.0], [2.0], [3.0]]))[:, 0]
        tensor([6., 5., 3.])
    """
    done = torch.zeros(reward.shape, dtype=torch.bool, device=reward.device)
    done[..., -1, :] = True
    return reward2go(reward.double(), done, gamma=1.0, time_dim=-2).to(reward.dtype)


def episode_layout(rollouts: TensorDictBase) -> TensorDict:
    """Turns stacked ``env.rollout`` outputs ``[E, T]`` into the dataset layout (:data:`EPISODE_KEYS`).

    Keeps only the agent's ``"observation"`` (never ``"expert_observation"``), adds
    ``"return_to_go"`` and ``"timestep"``.

    Raises:
        ValueError: if an episode is done before its last step or not done at it (episodes must end
            by truncation only, so all have length ``T``).

    Examples:
        >>> E, T = 2, 3
        >>> done = torch.tensor([False, False, True]).expand(E, T).unsqueeze(-1)
        >>> td = TensorDict({"observation": torch.zeros(E, T, 4), "action": torch.zeros(E, T, 2),
        ...                  "next": {"reward": torch.ones(E, T, 1), "done": done,
        ...                           "success": torch.zeros(E, T, 1, dtype=torch.bool)}}, [E, T])
        >>> episode_layout(td)["timestep"]
        tensor([[0, 1, 2],
                [0, 1, 2]])
    """
    if rollouts.batch_dims != 2:
        raise ValueError(f"expected a [E, T] batch of episodes, got batch size {rollouts.batch_size}")
    n_episodes, length = rollouts.batch_size
    done = rollouts.get(("next", "done")).reshape(n_episodes, length).bool()
    if done[:, :-1].any() or not done[:, -1].all():
        raise ValueError("every episode must be done at its last step and only there (episodes end "
                         f"by truncation only); done steps: {done.nonzero().tolist()[:10]}")
    reward = rollouts.get(("next", "reward")).float().reshape(n_episodes, length, 1)
    return TensorDict({
        "observation": rollouts.get("observation").float(),
        "action": rollouts.get("action").float(),
        "next": {"reward": reward,
                 "success": rollouts.get(("next", "success")).bool().reshape(n_episodes, length, 1),
                 "done": done.unsqueeze(-1)},
        "return_to_go": return_to_go(reward),
        "timestep": torch.arange(length).expand(n_episodes, length).clone(),
    }, batch_size=[n_episodes, length])


def write_task(root: str | Path, part: str, task_name: str, td: TensorDictBase) -> None:
    """Writes one task part (``"episodes"`` or ``"demos"``) atomically, with its manifest.

    Every key goes to a raw array file in a hidden temporary sibling directory (plain writes, so a
    full disk is an ``OSError(ENOSPC)``, never a ``SIGBUS``), which is renamed to
    ``root/part/task_name`` only when complete and removed on any failure.

    Raises:
        FileExistsError: if the part exists already (parts are written once).
        ValueError: for a wrong ``part`` or a TensorDict that is not in the layout.
    """
    if part not in PARTS:
        raise ValueError(f"part must be one of {PARTS}, got {part!r}")
    missing = [k for k in EPISODE_KEYS if k not in td.keys(include_nested=True)]
    if td.batch_dims != 2 or missing:
        raise ValueError(f"not in the episode layout: batch size {td.batch_size}, missing {missing}")
    final = Path(root) / part / task_name
    if final.exists():
        raise FileExistsError(f"{final} exists already")
    with atomic_path(final) as tmp:
        manifest = {}
        for key in EPISODE_KEYS:
            array = td.get(key).contiguous().numpy()
            path = tmp / _file(key)
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "wb") as f:
                f.write(array.data)
            path.chmod(0o444)
            manifest[_file(key)] = {"shape": list(array.shape), "dtype": str(array.dtype),
                                    "bytes": array.nbytes, "blake2b": _digest(array.data)}
        (tmp / MANIFEST).write_text(json.dumps({"format_version": FORMAT_VERSION, "files": manifest}, indent=1))


def collect_command(meta: dict, out: str | Path) -> str:
    """The ``torchrl_hdt.data.collect`` command line that (re)creates the dataset ``meta`` describes.

    Examples:
        >>> collect_command({"suite": "pointmaze", "suite_kwargs": {}, "episodes": 100, "demos": 1,
        ...                  "noise": 0.1, "seed": 0, "task_names": None}, "data/pm")
        'python -m torchrl_hdt.data.collect --suite pointmaze --episodes 100 --demos 1 --noise 0.1 --seed 0 --out data/pm'
    """
    cmd = ["python", "-m", "torchrl_hdt.data.collect", "--suite", meta["suite"],
           "--episodes", str(meta["episodes"]), "--demos", str(meta["demos"]),
           "--noise", str(meta["noise"]), "--seed", str(meta["seed"]), "--out", str(out)]
    if meta.get("suite_kwargs"):
        cmd += ["--suite-kwargs", json.dumps(meta["suite_kwargs"], sort_keys=True)]
    if meta.get("task_names"):
        cmd += ["--tasks", ",".join(meta["task_names"])]
    return shlex.join(cmd)


class ExpertDataset:
    """Read access to a dataset directory written by :mod:`torchrl_hdt.data.collect`.

    See the module docstring for the layout.

    Args:
        root: the dataset directory.

    Raises:
        FileNotFoundError: if ``root/meta.json`` does not exist (the message says how to collect).

    Examples:
        >>> ExpertDataset("no/such/dir")
        Traceback (most recent call last):
        ...
        FileNotFoundError: no expert dataset at 'no/such/dir' (no meta.json); collect one with: python -m torchrl_hdt.data.collect --suite SUITE --episodes N --demos 1 --noise 0.1 --out no/such/dir
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        meta_path = self.root / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(
                f"no expert dataset at {str(root)!r} (no meta.json); collect one with: python -m "
                f"torchrl_hdt.data.collect --suite SUITE --episodes N --demos 1 --noise 0.1 --out {root}")
        self.meta: dict = read_json(meta_path, "collect the dataset anew with --overwrite, or restore the file")
        lacking = [k for k in META_KEYS if k not in self.meta]
        if lacking:
            raise ValueError(f"{meta_path} is damaged (lacks {lacking}); collect the dataset anew with "
                             "--overwrite, or restore the file")
        self._tasks = {t["name"]: Task(t["task_id"], t["name"], t["split"]) for t in self.meta["tasks"]}
        self._stats: dict | None = None

    @property
    def episode_length(self) -> int:
        """``T``, the length of every episode."""
        return self.meta["episode_length"]

    @property
    def command(self) -> str:
        """The collect command that creates (or finishes) this dataset."""
        return collect_command(self.meta, self.root)

    def tasks(self, split: str | None = None) -> list[Task]:
        """The dataset's tasks, by ``task_id``; only those of ``split`` (one of
        :data:`~torchrl_hdt.envs.suite.TASK_SPLITS`) if given."""
        if split is not None and split not in TASK_SPLITS:
            raise ValueError(f"split must be one of {', '.join(TASK_SPLITS)} or None, got {split!r}")
        return [t for t in self._tasks.values() if split is None or t.split == split]

    def task(self, key: int | str | Task) -> Task:
        """Looks a task up by name or ``task_id``.

        Raises:
            ValueError: for an unknown task, naming the available ones.
        """
        name = key.name if isinstance(key, Task) else key
        for t in self._tasks.values():
            if t.name == name or (isinstance(name, int) and t.task_id == name):
                return t
        raise ValueError(f"unknown task {key!r} in {self.root}; available: {', '.join(self._tasks)}")

    def _path(self, part: str, task: int | str | Task) -> Path:
        return self.root / part / self.task(task).name

    def is_complete(self, task: int | str | Task | None = None) -> bool:
        """Whether the task's parts are all written (episodes for a training task, demos always);
        without a task: whether every task is and ``stats.json`` exists."""
        if task is None:
            return (self.root / "stats.json").is_file() and all(map(self.is_complete, self._tasks))
        task = self.task(task)
        parts = PARTS if task.split == "train" else ("demos",)
        return all(self._path(p, task).is_dir() for p in parts)

    def _files(self, part: str, task: Task) -> tuple[dict, bool]:
        """``({file: (shape, dtype, manifest entry or None)}, has a manifest)`` of a written part."""
        path = self._path(part, task)
        manifest_path = path / MANIFEST
        if not manifest_path.is_file():  # written before manifests: the shapes meta.json implies
            m = self.meta
            layout = _layout(m[part], m["episode_length"], m["obs_dim"], m["act_dim"])
            return {f: (shape, dtype, None) for f, (shape, dtype) in layout.items()}, False
        manifest = read_json(manifest_path, self.repair_command(part, task))
        files = {}
        for f, entry in manifest.get("files", {}).items():
            dtype = getattr(torch, entry.get("dtype", ""), None)
            if not isinstance(dtype, torch.dtype):
                raise ValueError(f"{manifest_path} is damaged (dtype {entry.get('dtype')!r} of {f}); "
                                 f"recollect the task with: {self.repair_command(part, task)}")
            files[f] = (entry["shape"], dtype, entry)
        if set(files) != {_file(k) for k in EPISODE_KEYS}:
            raise ValueError(f"{manifest_path} is damaged (files {sorted(files)}); recollect the task "
                             f"with: {self.repair_command(part, task)}")
        return files, True

    def _damage(self, part: str, task: Task, hashes: bool) -> list[str]:
        """What is wrong with a written part's files: missing, of the wrong size, or (``hashes``)
        with other bytes than recorded."""
        path, problems = self._path(part, task), []
        files, _ = self._files(part, task)
        for f, (shape, dtype, entry) in files.items():
            expected = _nbytes(shape, dtype)
            size = (path / f).stat().st_size if (path / f).is_file() else None
            if size is None:
                problems.append(f"{f} missing")
            elif size != expected:
                dtype_name = str(dtype).removeprefix("torch.")
                problems.append(f"{f} has {size} bytes, {expected} expected for {dtype_name} {list(shape)}")
            elif hashes and entry is not None and _file_digest(path / f) != entry["blake2b"]:
                problems.append(f"{f} has other bytes than recorded (hash mismatch)")
        return problems

    def repair_command(self, part: str, task: int | str | Task) -> str:
        """The shell command that recollects one task part: delete it, then resume the collection
        (which writes exactly the missing parts, the same data as before)."""
        return f"rm -r {shlex.quote(str(self._path(part, task)))} && {self.command}"

    def verify(self, hashes: bool = True, tasks: list | None = None) -> None:
        """Checks the written parts of ``tasks`` (default: all): every file's size, and its hash
        against ``manifest.json`` if ``hashes`` (reading every byte: seconds per GB).

        Raises:
            ValueError: naming every damaged task part and the command that recollects it.
        """
        damaged, unhashed = [], 0
        for task in [self.task(t) for t in tasks] if tasks is not None else self.tasks():
            for part in PARTS if task.split == "train" else ("demos",):
                if not self._path(part, task).is_dir():
                    continue
                unhashed += not self._files(part, task)[1]
                problems = self._damage(part, task, hashes)
                if problems:
                    damaged.append(f"{part} of task {task.name!r} ({'; '.join(problems)}): recollect it with: "
                                   f"{self.repair_command(part, task)}")
        if hashes and unhashed:
            log.warning("%s: %d task part(s) were written before manifests existed: their sizes are "
                        "checked, their contents cannot be (collect anew to get hashes)", self.root, unhashed)
        if damaged:
            raise ValueError(f"damaged data in {self.root}: " + " | ".join(damaged))

    def _load(self, part: str, task: int | str | Task) -> TensorDictBase:
        task = self.task(task)
        if part == "episodes" and task.split != "train":
            raise ValueError(f"{task.name!r} is a {task.split} task: it has demos only")
        path = self._path(part, task)
        if not path.is_dir():
            raise FileNotFoundError(f"{part} of task {task.name!r} not collected (yet) in {self.root}; "
                                    f"finish the collection with: {self.command}")
        problems = self._damage(part, task, hashes=False)
        if problems:
            raise ValueError(f"{part} of task {task.name!r} in {self.root} are damaged ({'; '.join(problems)}); "
                             f"recollect that task with: {self.repair_command(part, task)}")
        files, _ = self._files(part, task)
        td = TensorDict(batch_size=files[_file("timestep")][0])
        for key in EPISODE_KEYS:
            shape, dtype, _ = files[_file(key)]
            # a private (copy-on-write) mapping: writes into the tensor never reach the file
            data = torch.from_file(str(path / _file(key)), shared=False, size=torch.Size(shape).numel(), dtype=dtype)
            td.set(key, data.view(shape))
        return td

    def episodes(self, task: int | str | Task) -> TensorDictBase:
        """The noisy expert episodes ``[E, T]`` of a training task (memory-mapped; treat as read-only)."""
        return self._load("episodes", task)

    def demos(self, task: int | str | Task) -> TensorDictBase:
        """The noise-free demonstrations ``[D, T]`` of any task (memory-mapped; treat as read-only)."""
        return self._load("demos", task)

    @property
    def stats(self) -> dict:
        """``stats.json`` with ``obs_loc`` / ``obs_scale`` as float32 tensors ``[obs_dim]``."""
        if self._stats is None:
            path = self.root / "stats.json"
            if not path.is_file():
                raise FileNotFoundError(f"{path} missing: the collection is unfinished; finish it "
                                        f"with: {self.command}")
            stats = read_json(path, f"delete it and run the collection again to recompute it: {self.command}")
            for k in ("obs_loc", "obs_scale"):
                stats[k] = torch.tensor(stats[k], dtype=torch.float32)
            self._stats = stats
        return self._stats

    def __repr__(self) -> str:
        m = self.meta
        n_train, n_test = len(self.tasks("train")), len(self.tasks("test"))
        done = sum(map(self.is_complete, self._tasks))
        return (f"{type(self).__name__}(root={str(self.root)!r}, suite={m['suite']!r}, "
                f"train={n_train} tasks x {m['episodes']} episodes, test={n_test} tasks, "
                f"demos={m['demos']}/task, T={m['episode_length']}, obs_dim={m['obs_dim']}, "
                f"act_dim={m['act_dim']}, noise={m['noise']}, complete={done}/{len(self._tasks)} tasks)")


def compute_stats(dataset: ExpertDataset, tasks: list | None = None) -> dict:
    """The normalisation statistics of ``stats.json`` (see the module docstring), from the episodes
    of the dataset's training tasks only (or of ``tasks``, e.g. without a validation split).

    Accumulates float64 sums task by task, so memory stays at one task's episodes.
    """
    tasks = dataset.tasks("train") if tasks is None else [dataset.task(t) for t in tasks]
    if not tasks:
        raise ValueError(f"{dataset.root} has no training task to compute statistics from")
    total = torch.zeros(dataset.meta["obs_dim"], dtype=torch.float64)
    total_sq = torch.zeros_like(total)
    count, max_return = 0, 0.0
    for task in tasks:
        td = dataset.episodes(task)
        obs = td["observation"].reshape(-1, total.numel()).double()
        total += obs.sum(0)
        total_sq += obs.square().sum(0)
        count += obs.shape[0]
        max_return = max(max_return, td["return_to_go"][:, 0].abs().max().item())
    loc = total / count
    scale = (total_sq / count - loc.square()).clamp_min(0).sqrt().clamp_min(OBS_SCALE_MIN)
    return {"obs_loc": loc.tolist(), "obs_scale": scale.tolist(),
            "return_scale": max_return if max_return > 0 else 1.0,
            "obs_scale_min": OBS_SCALE_MIN, "transitions": count, "tasks": [t.name for t in tasks]}
