"""The offline stages: DT pre-training (Algorithm 3, :func:`pretrain_dt`) and hypernetwork
training (Algorithm 1, :func:`train_hypernetwork`), one loop (:func:`fit_offline`):
``updates_per_iteration`` updates per iteration on :class:`~torchrl_hdt.data.MultiTaskSampler`
batches, run by the resumable :class:`~torchrl_hdt.train.stage.Stage`; data-parallel under
``torchrun`` (:mod:`torchrl_hdt.train.distributed`)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.data.sampler import MultiTaskSampler
from torchrl_hdt.modules import make_dt_actor, make_hdt_actor, make_pdt_actor
from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.objectives import make_dt_loss
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.distributed import barrier, broadcast_module, world
from torchrl_hdt.train.learner import Learner
from torchrl_hdt.train.stage import GeneratorState, Stage

__all__ = ["fit_offline", "pretrain_dt", "set_aside_stale_hypernetwork", "set_normalization", "train_hypernetwork"]


def set_normalization(dataset: ExpertDataset, *modules: torch.nn.Module, stats: dict | None = None) -> None:
    """Copies the training tasks' statistics of ``dataset`` (or ``stats``, from
    :func:`~torchrl_hdt.data.dataset.compute_stats`) into every module's ``normalizer``."""
    stats = dataset.stats if stats is None else stats
    stats = {k: torch.as_tensor(v, dtype=torch.float32) if k in ("obs_loc", "obs_scale") else v
             for k, v in stats.items()}
    for m in modules:
        if m is not None:
            m.normalizer.set(stats["obs_loc"], stats["obs_scale"], stats["return_scale"])


def fit_offline(name: str, actor: TensorDictModuleBase, trained: Iterable[torch.nn.Module],
                dataset: ExpertDataset, cfg: PipelineConfig, iterations: int, directory: str | Path,
                seed: int = 0, logger=None, progress: bool = True, tasks: list | None = None,
                demos_from: str = "demos", made_from: dict | None = None, demo_crop: float = 0.0) -> dict:
    """Trains the parameters of ``trained`` modules (everything else in ``actor`` stays frozen) on
    windows of ``tasks`` (default: the dataset's training tasks), each paired with a demonstration
    drawn as ``demos_from`` and cropped as ``demo_crop`` say
    (:class:`~torchrl_hdt.data.MultiTaskSampler`); ``made_from`` as in
    :class:`~torchrl_hdt.train.stage.Stage` (what the frozen part was trained with).

    Returns the stage's result (see :meth:`Stage.run`).
    """
    trained = list(trained)
    trained_ids = {id(p) for m in trained for p in m.parameters()}
    for p in actor.parameters():
        p.requires_grad_(id(p) in trained_ids)
    params = [p for m in trained for p in m.parameters()]
    rank, world_size = world()
    broadcast_module(actor)  # a fresh model starts alike on every rank
    sampler = MultiTaskSampler(dataset, tasks, batch_per_task=cfg.offline.batch_per_task, context=cfg.context,
                               demos_from=demos_from, seed=seed, shard=(rank, world_size), demo_crop=demo_crop)
    learner = Learner(make_dt_loss(actor), params, lr=cfg.offline.lr, weight_decay=cfg.weight_decay,
                      warmup_steps=cfg.offline.warmup_steps, grad_clip=cfg.grad_clip, autocast=cfg.autocast,
                      cosine_steps=iterations * cfg.offline.updates_per_iteration
                      if cfg.offline.lr_schedule == "cosine" else 0, data_parallel=True)
    state = {f"module{i}": m for i, m in enumerate(trained)}
    state.update(learner=learner, sampler=GeneratorState(sampler.generator))

    def step(_: int) -> dict:
        actor.train()
        losses = [learner.update(sampler.sample()) for _ in range(cfg.offline.updates_per_iteration)]
        return {"loss": sum(losses) / len(losses), "lr": learner.last_lr}  # the iteration's last update's

    torch.manual_seed(seed)
    main = rank == 0  # writes the checkpoints and logs; every rank reads them on resume
    stage = Stage(name, directory, iterations, cfg.checkpoint_interval, logger if main else None,
                  progress and main, writer=main, made_from=made_from)
    result = stage.run(state, step)
    barrier()  # the final checkpoint is written before any rank goes on
    return result


def pretrain_dt(spec: HDTSpec, backbone: nn.Module, dataset: ExpertDataset, cfg: PipelineConfig,
                directory: str | Path, seed: int = 0, logger=None, progress: bool = True,
                tasks: list | None = None) -> dict:
    """Algorithm 3, multi-task DT pre-training: every parameter of ``backbone`` learns, on M windows
    of every training task per update.

    With ``spec.finetune == "prompt"`` (PDT) the batch's demonstration (without actions) is the
    prompt. Resumable: the stage's checkpoint is ``<directory>/pretrain.pt``.
    """
    actor = make_pdt_actor(backbone) if spec.finetune == "prompt" else make_dt_actor(backbone)
    return fit_offline("pretrain", actor, [backbone], dataset, cfg, cfg.offline.pretrain_iterations,
                       directory, seed, logger, progress, tasks)


def train_hypernetwork(backbone: nn.Module, hypernet: nn.Module, dataset: ExpertDataset,
                       cfg: PipelineConfig, directory: str | Path, seed: int = 0, logger=None,
                       progress: bool = True, tasks: list | None = None) -> dict:
    """Algorithm 1, hypernetwork training with the pre-trained DT frozen: only the hypernetwork
    learns, every window's adapters generated from a demonstration of its task (without actions),
    per sample, drawn from ``cfg.offline.hypernet_demos`` (suffixes of them with
    ``cfg.offline.hypernet_demo_crop``). The DT's weights get no gradient and stay
    bit-identical. Resumable: the stage's checkpoint is ``<directory>/hypernet.pt``; it records the
    DT's pre-training iterations (``cfg.offline.pretrain_iterations``, which the directory's key
    leaves out), so a DT pre-trained further never reads back a hypernetwork fit to the shorter one
    (the stage refuses it; :func:`set_aside_stale_hypernetwork` moves it out of the way first).
    """
    actor = make_hdt_actor(backbone, hypernet)
    return fit_offline("hypernet", actor, [hypernet], dataset, cfg, cfg.offline.hypernet_iterations,
                       directory, seed, logger, progress, tasks, demos_from=cfg.offline.hypernet_demos,
                       demo_crop=cfg.offline.hypernet_demo_crop,
                       made_from=_made_from(cfg.offline.pretrain_iterations))


def _made_from(pretrain_iterations: int) -> dict:
    """What the hypernetwork stage records of the DT it is fit to (its directory's key leaves it out)."""
    return {"pretrain_iterations": pretrain_iterations}


def set_aside_stale_hypernetwork(directory: str | Path, pretrain_iterations: int) -> Path | None:
    """Moves the hypernetwork checkpoints and logs in ``directory`` that were trained against a
    DT of other pre-training iterations into ``<directory>/made-from-pretrain-<N>/``
    (:meth:`~torchrl_hdt.train.stage.Stage.set_aside_if_stale`), so that the stage trains anew
    instead of refusing. The DT stage extends its checkpoint in place, so the DT such a
    hypernetwork was fit to is gone: it could only be read back against the wrong DT. Returns
    where they went, ``None`` when nothing was stale.

    Examples:
        >>> import tempfile
        >>> set_aside_stale_hypernetwork(tempfile.mkdtemp(), 400) is None  # nothing trained yet
        True
    """
    directory = Path(directory)
    stage = Stage("hypernet", directory, 0, progress=False, made_from=_made_from(pretrain_iterations))
    return stage.set_aside_if_stale(also=[directory / "logs"])
