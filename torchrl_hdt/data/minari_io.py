"""Expert datasets in and out of `Minari <https://minari.farama.org>`_'s format.

:func:`to_minari` writes an :class:`~torchrl_hdt.data.dataset.ExpertDataset` as one local Minari
dataset (under ``$MINARI_DATASETS_PATH``, default ``~/.minari/datasets``): every episode of every
task, the training episodes first, then the demonstrations, each with per-step ``infos``
``"success"`` (the env's flag), ``"task_id"`` and ``"demo"`` (whether it is a demonstration). The
dataset's ``meta.json`` and ``stats.json`` go verbatim into the Minari metadata (key
``"torchrl_hdt"``), so :func:`from_minari` restores the same dataset bit for bit.

Minari stores ``T + 1`` observations per episode (the one after the last step too); an
``ExpertDataset`` keeps the ``T`` the agent acted on, so the exported final observation repeats
the last one (and is dropped on import).

:func:`from_minari` also reads Minari datasets made elsewhere (e.g. ``minari download ...``, run by
you: nothing here downloads) as ONE task whose first ``demos`` episodes are its demonstrations:
their episodes must all have the same length (an ``ExpertDataset`` holds fixed-length episodes),
observations a ``Box`` (or a ``Dict`` of them, concatenated in key order), a ``Box`` action space.

Needs ``pip install "torchrl_hdt[minari]"`` (Minari and h5py, its storage).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_hdt.data.dataset import (FORMAT_VERSION, PARTS, ExpertDataset, compute_stats, episode_layout,
                                      read_json, write_json, write_task)

__all__ = ["to_minari", "from_minari"]

META_KEY = "torchrl_hdt"


def _buffers(dataset: ExpertDataset):
    from minari.data_collector import EpisodeBuffer

    for part in PARTS:
        for task in dataset.tasks():
            if part == "episodes" and task.split != "train":
                continue
            td = dataset.episodes(task) if part == "episodes" else dataset.demos(task)
            length = td.shape[1]
            for e in range(td.shape[0]):
                obs = td["observation"][e].numpy()
                success = td["next", "success"][e, :, 0].numpy()
                yield EpisodeBuffer(
                    observations=np.concatenate([obs, obs[-1:]]),
                    actions=td["action"][e].numpy(),
                    rewards=td["next", "reward"][e, :, 0].numpy(),
                    terminations=np.zeros(length, dtype=bool),
                    truncations=td["next", "done"][e, :, 0].numpy(),
                    infos={"success": np.concatenate([[False], success]),
                           "task_id": np.full(length + 1, task.task_id, dtype=np.int64),
                           "demo": np.full(length + 1, part == "demos")})


def to_minari(dataset: ExpertDataset | str | Path, dataset_id: str, *, author: str | None = None,
              description: str | None = None, data_format: str = "hdf5"):
    """Writes ``dataset`` (complete, see :meth:`ExpertDataset.is_complete`) as the local Minari
    dataset ``dataset_id`` (e.g. ``"torchrl_hdt/pointmaze-expert-v0"``); returns the
    ``MinariDataset``.

    Raises:
        ValueError: for an incomplete dataset, or a ``dataset_id`` that exists already.
    """
    import gymnasium as gym
    import minari

    dataset = dataset if isinstance(dataset, ExpertDataset) else ExpertDataset(dataset)
    if not dataset.is_complete():
        raise ValueError(f"{dataset.root} is not complete; finish it first: {dataset.command}")
    if dataset_id in minari.list_local_datasets():
        raise ValueError(f"a Minari dataset {dataset_id!r} exists already; delete it with: "
                         f"minari delete {dataset_id}")
    meta = dataset.meta
    box = gym.spaces.Box(-np.inf, np.inf, (meta["obs_dim"],), np.float32)
    actions = gym.spaces.Box(-1.0, 1.0, (meta["act_dim"],), np.float32)
    out = minari.create_dataset_from_buffers(
        dataset_id, list(_buffers(dataset)), observation_space=box, action_space=actions,
        algorithm_name="scripted expert + Gaussian action noise (torchrl_hdt.data.collect)", author=author,
        description=description or f"torchrl_hdt expert dataset of suite {meta['suite']!r}: "
        f"{meta['episodes']} noisy episodes per training task, {meta['demos']} demonstrations per task",
        data_format=data_format)
    stats = read_json(dataset.root / "stats.json", dataset.command)
    out.storage.update_metadata({META_KEY: json.dumps({"meta": meta, "stats": stats})})
    return out


def _observations(obs: Any) -> np.ndarray:
    if isinstance(obs, dict):
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(len(obs[k]), -1)
                               for k in sorted(obs)], axis=-1)
    return np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)


def _part(episodes: list) -> TensorDict:
    """Minari episodes of one length as an ``[E, T]`` part of an ExpertDataset."""
    obs = torch.as_tensor(np.stack([_observations(e.observations)[:-1] for e in episodes]))
    n, length = obs.shape[:2]
    done = torch.zeros(n, length, 1, dtype=torch.bool)
    done[:, -1] = True  # an episode ends at its last step, by termination or truncation alike
    success = [np.asarray(e.infos["success"]).reshape(-1)[1:] if "success" in e.infos
               else np.zeros(length, dtype=bool) for e in episodes]
    return episode_layout(TensorDict({
        "observation": obs,
        "action": torch.as_tensor(np.stack([np.asarray(e.actions, dtype=np.float32) for e in episodes])),
        "next": {"reward": torch.as_tensor(np.stack([np.asarray(e.rewards, dtype=np.float32)
                                                     for e in episodes])).unsqueeze(-1),
                 "done": done, "success": torch.as_tensor(np.stack(success)).bool().unsqueeze(-1)},
    }, batch_size=[n, length]))


def from_minari(source, out: str | Path, *, task: str = "task0", demos: int = 1) -> ExpertDataset:
    """Writes the Minari dataset ``source`` (a local dataset id or a ``MinariDataset``) as an
    :class:`~torchrl_hdt.data.dataset.ExpertDataset` in ``out`` (a new directory) and returns it.

    A dataset written by :func:`to_minari` comes back as it was (tasks, splits, parts, meta and
    stats). Any other becomes one training task named ``task`` whose first ``demos`` episodes are
    its demonstrations and the rest its training episodes (see the module docstring).

    Raises:
        FileExistsError: if ``out`` holds a dataset already.
        ValueError: for episodes of different lengths, too few episodes, or unsupported spaces.
    """
    import gymnasium as gym
    import minari

    data = minari.load_dataset(source) if isinstance(source, str) else source
    root = Path(out)
    if (root / "meta.json").exists():
        raise FileExistsError(f"{root} holds a dataset already")
    dataset_id = data.spec.dataset_id
    episodes = list(data.iterate_episodes())
    lengths = sorted({len(e) for e in episodes})
    if len(lengths) != 1:
        raise ValueError(f"Minari dataset {dataset_id!r} has episodes of lengths {lengths[:10]}: an ExpertDataset "
                         "holds episodes of one length")
    ours = data.storage.metadata.get(META_KEY)
    if ours is not None:
        saved = json.loads(ours)
        meta, stats = saved["meta"], saved["stats"]
        names = {t["task_id"]: t["name"] for t in meta["tasks"]}
        groups: dict[tuple, list] = {}
        for e in episodes:
            key = ("demos" if bool(e.infos["demo"][0]) else "episodes", int(e.infos["task_id"][0]))
            groups.setdefault(key, []).append(e)
        for (part, task_id), group in groups.items():
            write_task(root, part, names[task_id], _part(group))
        write_json(root / "meta.json", meta)
        write_json(root / "stats.json", stats)
        return ExpertDataset(root)
    if not isinstance(data.spec.action_space, gym.spaces.Box):
        raise ValueError(f"Minari dataset {dataset_id!r}: actions must be a Box, got {data.spec.action_space}")
    if not 1 <= demos < len(episodes):
        raise ValueError(f"demos must be in [1, {len(episodes)}) (episodes of {dataset_id!r}), got {demos}")
    demo_part, train_part = _part(episodes[:demos]), _part(episodes[demos:])
    write_task(root, "demos", task, demo_part)
    write_task(root, "episodes", task, train_part)
    write_json(root / "meta.json", {
        "format_version": FORMAT_VERSION, "suite": f"minari:{dataset_id}", "suite_kwargs": {},
        "episodes": train_part.shape[0], "demos": demos, "noise": None, "seed": None,
        "obs_dim": int(train_part["observation"].shape[-1]), "act_dim": int(train_part["action"].shape[-1]),
        "episode_length": lengths[0], "task_names": None, "tasks": [{"task_id": 0, "name": task, "split": "train"}]})
    dataset = ExpertDataset(root)
    write_json(root / "stats.json", compute_stats(dataset))
    return ExpertDataset(root)
