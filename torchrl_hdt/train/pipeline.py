"""The offline half shared by the examples: expert data, model, DT pre-training, hypernetwork.

Also :func:`parse_args`, which turns a dataclass of arguments (one ``help`` per field, CleanRL
style) into a command line.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from torch import nn

from torchrl_hdt.data.collect import collect
from torchrl_hdt.data.dataset import ExpertDataset, compute_stats
from torchrl_hdt.io import read_json, write_json
from torchrl_hdt.device import resolve_device
from torchrl_hdt.envs.suite import Suite, get_suite
from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.presets import build_model, get_preset
from torchrl_hdt.train.config import PipelineConfig, get_pipeline_preset
from torchrl_hdt.train.distributed import barrier, init_distributed, is_main, local_device
from torchrl_hdt.train.offline import pretrain_dt, set_normalization, train_hypernetwork
from torchrl_hdt.train.protocol import settings_key, task_splits

__all__ = ["arg", "parse_args", "PipelineArgs", "pipeline_config", "suite_kwargs", "Offline",
           "offline_keys", "run_offline", "adaptation_tasks", "run_main"]


def arg(default: Any, help: str):
    """A dataclass field with a help line (lists get their own copy)."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"help": help})
    return field(default=default, metadata={"help": help})


def parse_args(cls, argv=None):
    """``--flag-name`` for every field of the dataclass ``cls``; returns an instance."""
    parser = argparse.ArgumentParser(description=(cls.__doc__ or "").strip().split("\n")[0])
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        kwargs = {"default": default, "help": f"{f.metadata.get('help', '')} (default: {default})"}
        if isinstance(default, list):
            kwargs.update(type=type(default[0]) if default else str, nargs="+")
        elif isinstance(default, bool):
            kwargs.update(action=argparse.BooleanOptionalAction)
        else:
            kwargs.update(type=type(default))
        parser.add_argument("--" + f.name.replace("_", "-"), **kwargs)
    return cls(**vars(parser.parse_args(argv)))


@dataclass
class PipelineArgs:
    """The arguments every example shares (each example adds its own)."""

    suite: str = arg("pointmaze", "task suite: pointmaze or metaworld-ml45")
    preset: str = arg("small", "hyperparameters: small (2-core CPU), paper, tiny (smoke test)")
    model: str = arg("", "model preset overriding the preset's (hdt, hdt-small, hdt-ia3, pdt, dt, ...)")
    init: str = arg("hypernet", "adapter initialisation: hypernet (HDT) or random (HDT-Rand)")
    seeds: list = arg([0], "adaptation seeds (data efficiency: mean of the two smallest over seeds)")
    tasks: str = arg("", "comma-separated test task names (default: all test tasks)")
    run_dir: str = arg("runs/meta_lfo", "data, checkpoints, CSV logs, results and the plot")
    data_dir: str = arg("", "expert dataset directory (default: <run-dir>/data)")
    episode_steps: int = arg(0, "episode length (0: the suite's: 300 PointMaze, 200 Meta-World)")
    suite_kwargs: str = arg("", 'JSON suite options, e.g. \'{"goal_observable": false}\' for PointMaze')
    workers: int = arg(2, "expert data collection processes")
    threads: int = arg(2, "torch intra-op threads")
    seed: int = arg(0, "seed of data collection and offline training")
    set: list = arg([], "settings of the preset to change, KEY=VALUE ... (e.g. lfo_lr=1e-3; "
                        "the fields of torchrl_hdt.train.PipelineConfig)")


def run_main(main: Callable[[], None]) -> None:
    """Runs a command's ``main``: a bad option (``ValueError``) or an unusable file or directory
    (``OSError``: a directory in use, a full disk, a read-only one) ends in one line on stderr, and
    Ctrl-C in one line saying where it stopped and that the same command resumes (every stage and
    finished result is checkpointed), instead of a traceback."""
    try:
        main()
    except (ValueError, OSError) as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt as e:
        where = f"{e}; " if str(e) else ""
        sys.exit(f"interrupted: {where}finished stages and (task, seed) results are kept; the same command resumes")


def pipeline_config(args) -> PipelineConfig:
    """The examples' configuration: the ``--preset``, its ``--model`` replaced, then ``--set``;
    the examples' other options are checked here too, before any work starts."""
    if args.init not in ("hypernet", "random"):
        raise ValueError(f"--init must be hypernet (HDT) or random (HDT-Rand), got {args.init!r}")
    if any(s < 0 for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
        raise ValueError(f"--seeds must be distinct and >= 0, got {args.seeds}")
    for name in ("threads", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.seed < 0 or args.episode_steps < 0:
        raise ValueError(f"--seed and --episode-steps must be >= 0, got {args.seed} and {args.episode_steps}")
    cfg = get_pipeline_preset(args.preset)
    if args.model:
        cfg = cfg.replace(model=args.model)
    cfg = cfg.override(args.set)
    get_preset(cfg.model)  # an unknown model is refused here, not after the data are collected
    return cfg


def adaptation_tasks(suite: Suite, cfg: PipelineConfig, names: str | list[str] = "") -> list[str]:
    """The tasks to adapt to: ``names`` (comma-separated or a list; default: every test task),
    checked before any work starts: unknown names, repeats and tasks the offline stages train on
    (adapting to those is not adaptation) are refused; validation tasks are allowed."""
    names = [n for n in (names.split(",") if isinstance(names, str) else names) if n]
    splits = task_splits(suite, cfg.validation_tasks, n_train=cfg.offline_tasks)
    if not names:
        return [t.name for t in splits["test"]]
    if len(set(names)) != len(names):
        raise ValueError(f"--tasks repeats a task: {names}")
    trained = {t.name for t in splits["train"]}
    for name in names:
        suite.task(name)  # unknown names raise
        if name in trained:
            raise ValueError(f"task {name!r} is a training task (the offline stages learn it): adapt to a "
                             f"test task or a validation task ({', '.join(t.name for t in splits['validation'])})")
    return names


def suite_kwargs(args) -> dict:
    """Suite constructor options from the examples' ``--suite-kwargs`` (JSON) and ``--episode-steps``."""
    try:
        kwargs = json.loads(args.suite_kwargs) if args.suite_kwargs else {}
    except json.JSONDecodeError as e:
        raise ValueError(f"--suite-kwargs is not valid JSON ({e}): {args.suite_kwargs!r}") from None
    if args.episode_steps < 0:
        raise ValueError(f"--episode-steps must be >= 0, got {args.episode_steps}")
    if not isinstance(kwargs, dict):
        raise ValueError(f"--suite-kwargs must be a JSON object, got {args.suite_kwargs!r}")
    if args.episode_steps:
        kwargs["max_episode_steps"] = args.episode_steps
    return kwargs


@dataclass
class Offline:
    """What the offline stages produce: the trained models, the task splits they were trained on
    (``splits["train"]``; ``"validation"`` and ``"test"`` were never trained on) and ``key``, the
    settings key naming everything that made them."""

    suite: Suite
    dataset: ExpertDataset
    spec: HDTSpec
    backbone: nn.Module
    hypernet: nn.Module | None
    splits: dict = field(default_factory=dict)
    key: str = ""


#: the settings each offline stage reads (a change trains that stage anew in its own directory)
PRETRAIN_SETTINGS = ("context", "batch_per_task", "lr", "weight_decay", "warmup_steps", "grad_clip",
                     "updates_per_iteration", "autocast")


def offline_keys(cfg: PipelineConfig, spec: HDTSpec, dataset_meta: dict, train_tasks, seed: int) -> tuple[str, str]:
    """``(pretrain key, hypernetwork key)``: what made each offline checkpoint (its settings, the
    backbone / adapter / hypernetwork specs, the dataset's settings, the training tasks and the
    seed), so changing any of them never reuses a model made otherwise. Iteration counts are left
    out: a longer run extends a stage and a shorter one is refused by the stage itself."""
    settings = {k: getattr(cfg, k) for k in PRETRAIN_SETTINGS}
    pretrain = settings_key(settings, spec.backbone, spec.finetune == "prompt", dataset_meta,
                            [t.name for t in train_tasks], seed)
    return pretrain, settings_key(pretrain, spec.adapter, spec.hypernet)


def run_offline(suite_name: str, cfg: PipelineConfig, run_dir: str | Path, data_dir: str | Path,
                workers: int = 2, seed: int = 0, logger=None, train_hypernet: bool = True,
                progress: bool = True, suite_kwargs: dict | None = None) -> Offline:
    """Collects (or resumes) the expert data and verifies it (sizes and hashes: a damaged task is an
    error naming it and the command that recollects it), builds ``cfg.model``, pre-trains the DT
    and trains the hypernetwork on the training tasks less the validation split
    (``cfg.validation_tasks``, see :func:`~torchrl_hdt.train.protocol.task_splits`); every step
    resumes from its checkpoint and is a no-op once done.

    Checkpoints go to ``<run_dir>/checkpoints/pretrain-<key>/`` and ``hypernet-<key>/``, keyed by
    :func:`offline_keys`: models with the same backbone and settings (HDT, HDT-Rand, HDT-IA3 and
    DT) share one pre-trained DT, and a changed setting trains anew.

    ``suite_kwargs`` (e.g. ``{"max_episode_steps": 100}``) build the suite, for the data and the
    online episodes alike."""
    suite_kwargs = dict(suite_kwargs or {})
    suite = get_suite(suite_name, **suite_kwargs)
    device = local_device(resolve_device(cfg.device))  # an absent GPU is refused before any work
    init_distributed(device)  # under torchrun: data-parallel offline stages (distributed.py)
    if is_main():
        collect(suite_name, data_dir, episodes=cfg.episodes_per_task, demos=cfg.demos_per_task,
                noise=cfg.expert_noise, workers=workers, seed=seed, report=True, progress=progress,
                suite_kwargs=suite_kwargs)
    barrier()
    dataset = ExpertDataset(data_dir)
    dataset.verify(hashes=is_main())  # every byte trained on or adapted from is the one collected
    splits = task_splits(suite, cfg.validation_tasks, n_train=cfg.offline_tasks)
    train = [t for t in splits["train"] if t.name in {d.name for d in dataset.tasks("train")}]
    spec = get_preset(cfg.model)
    backbone, hypernet = build_model(spec, suite.obs_dim, suite.act_dim)
    backbone.to(device)
    if hypernet is not None:
        hypernet.to(device)
    meta = {k: v for k, v in dataset.meta.items() if k != "task_names"}
    pretrain_key, hypernet_key = offline_keys(cfg, spec, meta, train, seed)
    ckpt = Path(run_dir) / "checkpoints"
    stats_path = ckpt / f"pretrain-{pretrain_key}" / "stats.json"
    if is_main() and not stats_path.is_file():  # normalisation from the training tasks only
        write_json(stats_path, compute_stats(dataset, train))
    barrier()
    set_normalization(dataset, backbone, hypernet,
                      stats=read_json(stats_path, "delete it: it is recomputed from the dataset"))
    pretrain_dt(spec, backbone, dataset, cfg, ckpt / f"pretrain-{pretrain_key}", seed=seed, logger=logger,
                progress=progress, tasks=train)
    key = pretrain_key
    if hypernet is not None and train_hypernet:
        train_hypernetwork(backbone, hypernet, dataset, cfg, ckpt / f"hypernet-{hypernet_key}", seed=seed,
                           logger=logger, progress=progress, tasks=train)
        key = hypernet_key
    return Offline(suite, dataset, spec, backbone, hypernet, splits, key)
