"""The offline half shared by the examples: expert data, model, DT pre-training, hypernetwork.

Also :func:`example_config`, the examples' Hydra configuration, and :func:`run_main`.
"""
from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Sequence

import torch
from torch import nn

from torchrl_hdt.data.collect import collect
from torchrl_hdt.data.dataset import ExpertDataset, compute_stats
from torchrl_hdt.io import read_json, write_json
from torchrl_hdt.device import resolve_device
from torchrl_hdt.envs.suite import Suite, get_suite
from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.precision import precision_key
from torchrl_hdt.presets import get_model
from torchrl_hdt.record.loggers import resolve_logger
from torchrl_hdt.train.compose import compose_config, split_config
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.distributed import barrier, init_distributed, is_main, local_device
from torchrl_hdt.train.offline import pretrain_dt, set_aside_stale_hypernetwork, set_normalization, train_hypernetwork
from torchrl_hdt.train.protocol import settings_key, task_splits
from torchrl_hdt.train.provenance import stage_provenance

__all__ = ["example_config", "suite_kwargs", "Offline", "offline_keys", "run_offline", "adaptation_tasks",
           "run_main"]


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


def print_help(doc: str, config_dir: str | Path, config_name: str, argv: Sequence[str]) -> bool:
    """With ``-h`` / ``--help`` in ``argv``: prints ``doc`` and the composed config (every key, the
    other overrides applied) and returns True."""
    if not {"-h", "--help"} & set(argv):
        return False
    from omegaconf import OmegaConf

    cfg, choices = compose_config(config_name, [a for a in argv if a not in ("-h", "--help")], config_dir)
    print(f"{doc.strip()}\n\nGroups: {', '.join(f'{k}={v}' for k, v in choices.items())}\n"
          f"Every key (override any as key=value):\n\n{OmegaConf.to_yaml(cfg)}")
    return True


def example_config(config_dir: str | Path, config_name: str, overrides: Sequence[str] = ()
                   ) -> tuple[PipelineConfig, SimpleNamespace, dict]:
    """An example's configuration from its YAML config and Hydra ``overrides`` (see
    :mod:`torchrl_hdt.train.compose`): ``(PipelineConfig, the example's own options, the chosen
    group options)``, every option checked before any work starts."""
    composed, choices = compose_config(config_name, overrides, config_dir)
    cfg, options = split_config(composed, choices)
    args = SimpleNamespace(**options)
    if args.init not in ("hypernet", "random"):
        raise ValueError(f"init must be hypernet (HDT) or random (HDT-Rand), got {args.init!r}")
    if any(not isinstance(s, int) or s < 0 for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
        raise ValueError(f"seeds must be distinct integers >= 0, got {args.seeds}")
    for name in ("threads", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(args, name)}")
    if args.seed < 0 or args.episode_steps < 0:
        raise ValueError(f"seed and episode_steps must be >= 0, got {args.seed} and {args.episode_steps}")
    if isinstance(cfg.model, str):
        get_model(cfg.model)  # an unknown model is refused here, not after the data are collected
    return cfg, args, choices


def adaptation_tasks(suite: Suite, cfg: PipelineConfig, names: str | list[str] = "") -> list[str]:
    """The tasks to adapt to: ``names`` (comma-separated or a list; default: every test task),
    checked before any work starts: unknown names, repeats and tasks the offline stages train on
    (adapting to those is not adaptation) are refused; validation tasks are allowed."""
    names = [n for n in (names.split(",") if isinstance(names, str) else names) if n]
    splits = task_splits(suite, **cfg.data.split_kwargs())
    if not names:
        return [t.name for t in splits["test"]]
    if len(set(names)) != len(names):
        raise ValueError(f"tasks repeats a task: {names}")
    trained = {t.name for t in splits["train"]}
    for name in names:
        suite.task(name)  # unknown names raise
        if name in trained:
            raise ValueError(f"task {name!r} is a training task (the offline stages learn it): adapt to a "
                             f"test task or a validation task ({', '.join(t.name for t in splits['validation'])})")
    return names


def suite_kwargs(args) -> dict:
    """Suite constructor options from the examples' ``suite_kwargs`` (a mapping) and
    ``episode_steps``."""
    if not isinstance(args.suite_kwargs or {}, dict):
        raise ValueError(f"suite_kwargs must be a mapping, e.g. suite_kwargs={{goal_observable:false}}, "
                         f"got {args.suite_kwargs!r}")
    kwargs = dict(args.suite_kwargs or {})
    if args.episode_steps < 0:
        raise ValueError(f"episode_steps must be >= 0, got {args.episode_steps}")
    if args.episode_steps:
        kwargs["max_episode_steps"] = args.episode_steps
    return kwargs


@dataclass
class Offline:
    """What the offline stages produce: the trained models, the task splits they were trained on
    (``splits["train"]``; ``"validation"`` and ``"test"`` were never trained on), ``key``, the
    settings key naming everything that made them, and ``seconds``, each stage's training wall time
    as its checkpoint recorded it, by ``<checkpoint directory>/<stage>`` (``None`` where one predates
    that record; models sharing a pre-trained DT share its entry), and ``provenance``, by the same
    keys, each stage's ``{"digest", "runs"}`` (:mod:`torchrl_hdt.train.provenance`: what its trained
    state is and where it was trained)."""

    suite: Suite
    dataset: ExpertDataset
    spec: HDTSpec
    backbone: nn.Module
    hypernet: nn.Module | None
    splits: dict = field(default_factory=dict)
    key: str = ""
    seconds: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)


#: the settings the offline stages read (a change trains them anew in their own directory): the
#: ``offline`` group's, less the iteration counts, and the shared ones
PRETRAIN_SETTINGS = ("context", "offline.batch_per_task", "offline.lr", "weight_decay", "offline.warmup_steps",
                     "grad_clip", "offline.updates_per_iteration", "autocast")


def offline_keys(cfg: PipelineConfig, spec: HDTSpec, dataset_meta: dict, train_tasks, seed: int,
                 device: str | torch.device = "cpu") -> tuple[str, str]:
    """``(pretrain key, hypernetwork key)``: what made each offline checkpoint (its settings, the
    backbone / adapter / hypernetwork specs, the dataset's settings, the training tasks and the
    seed), so changing any of them never reuses a model made otherwise. ``autocast`` enters as the
    precision it resolves to on ``device`` (:func:`~torchrl_hdt.precision.precision_key`): ``"auto"``
    trains in bf16 where the hardware has native bf16 and in fp32 elsewhere, and those are two models.
    Iteration counts are left out: a longer run extends a stage and a shorter one is refused by the
    stage itself; with ``offline.lr_schedule="cosine"`` they are in (the rate decays over each
    stage's own length)."""
    settings = {}  # keyed by the settings' last names, as before the groups: the same keys
    for name in PRETRAIN_SETTINGS:
        group, _, key = name.rpartition(".")
        settings[key] = getattr(getattr(cfg, group) if group else cfg, key)
    settings["autocast"] = precision_key(cfg.autocast, device)
    cosine = cfg.offline.lr_schedule == "cosine"  # the constant rate leaves the keys as they were
    if cosine:
        settings.update(lr_schedule="cosine", pretrain_iterations=cfg.offline.pretrain_iterations)
    pretrain = settings_key(settings, spec.backbone, spec.finetune == "prompt", dataset_meta,
                            [t.name for t in train_tasks], seed)
    # the paper's demonstrations, whole, leave the key as it was before the settings existed
    demos = [] if cfg.offline.hypernet_demos == "demos" else [cfg.offline.hypernet_demos]
    demos += [f"crop={cfg.offline.hypernet_demo_crop}"] if cfg.offline.hypernet_demo_crop else []
    demos += [f"cosine={cfg.offline.hypernet_iterations}"] if cosine else []
    return pretrain, settings_key(pretrain, _hashed(spec.adapter), _hashed(spec.hypernet), *demos)


def _hashed(spec):
    """An adapter or hypernetwork spec as its key hashes it: without the Hydra keys (``_target_``,
    ``_recursive_``) where they are the defaults, so checkpoints keyed before these specs had them
    keep their keys; a changed ``_target_`` changes the key."""
    if spec is None:
        return None
    hydra = {f.name for f in dataclasses.fields(spec) if f.name.startswith("_") and getattr(spec, f.name) == f.default}
    return {"_class": type(spec).__name__, **{k: v for k, v in dataclasses.asdict(spec).items() if k not in hydra}}


def run_offline(suite_name: str, cfg: PipelineConfig, run_dir: str | Path, data_dir: str | Path,
                workers: int = 2, seed: int = 0, logger="csv", train_hypernet: bool = True,
                progress: bool = True, suite_kwargs: dict | None = None) -> Offline:
    """Collects (or resumes) the expert data and verifies it (sizes and hashes: a damaged task is an
    error naming it and the command that recollects it), builds ``cfg.model``, pre-trains the DT
    and trains the hypernetwork on the training tasks less the validation split
    (``cfg.data.validation_tasks``, see :func:`~torchrl_hdt.train.protocol.task_splits`); every step
    resumes from its checkpoint and is a no-op once done.

    Checkpoints go to ``<run_dir>/checkpoints/pretrain-<key>/`` and ``hypernet-<key>/``, keyed by
    :func:`offline_keys`: models with the same backbone and settings (HDT, HDT-Rand, HDT-IA3 and
    DT) share one pre-trained DT, and a changed setting trains anew.

    ``suite_kwargs`` (e.g. ``{"max_episode_steps": 100}``) build the suite, for the data and the
    online episodes alike. ``logger``: a TorchRL logger, ``None``, or a kind for
    :func:`~torchrl_hdt.record.loggers.make_logger` (``"csv"``, the default, ``"tensorboard"``,
    ``"wandb"``, ``"mlflow"``): then each stage gets one of its own beside its checkpoint, in
    ``<run_dir>/checkpoints/pretrain-<key>/logs`` and ``hypernet-<key>/logs``, with ``cfg`` as
    hparams, so two models trained into one run directory never share a curve."""
    suite_kwargs = dict(suite_kwargs or {})
    suite = get_suite(suite_name, **suite_kwargs)
    device = local_device(resolve_device(cfg.device))  # an absent GPU is refused before any work
    init_distributed(device)  # under torchrun: data-parallel offline stages (distributed.py)

    def logs(directory: Path):  # rank 0 logs for the group
        return resolve_logger(logger, directory, "logs", hparams=cfg) if is_main() else None

    if is_main():
        collect(suite_name, data_dir, workers=workers, seed=seed, report=True, progress=progress,
                suite_kwargs=suite_kwargs, **cfg.data.collect_kwargs())
    barrier()
    dataset = ExpertDataset(data_dir)
    dataset.verify(hashes=is_main())  # every byte trained on or adapted from is the one collected
    splits = task_splits(suite, **cfg.data.split_kwargs())
    train = [t for t in splits["train"] if t.name in {d.name for d in dataset.tasks("train")}]
    spec = get_model(cfg.model)
    torch.manual_seed(seed)  # the initial weights are the seed's, whatever drew random numbers before
    backbone, hypernet = spec.build(suite.obs_dim, suite.act_dim)
    backbone.to(device)
    if hypernet is not None:
        hypernet.to(device)
    meta = {k: v for k, v in dataset.meta.items() if k != "task_names"}
    pretrain_key, hypernet_key = offline_keys(cfg, spec, meta, train, seed, device)
    ckpt = Path(run_dir) / "checkpoints"
    stats_path = ckpt / f"pretrain-{pretrain_key}" / "stats.json"
    if is_main() and not stats_path.is_file():  # normalisation from the training tasks only
        write_json(stats_path, compute_stats(dataset, train))
    barrier()
    set_normalization(dataset, backbone, hypernet,
                      stats=read_json(stats_path, "delete it: it is recomputed from the dataset"))
    done = pretrain_dt(spec, backbone, dataset, cfg, ckpt / f"pretrain-{pretrain_key}", seed=seed,
                       logger=logs(ckpt / f"pretrain-{pretrain_key}"), progress=progress, tasks=train)
    key, seconds = pretrain_key, {f"pretrain-{pretrain_key}/pretrain": done["seconds"]}
    provenance = {f"pretrain-{pretrain_key}/pretrain": stage_provenance(done)}
    if hypernet is not None and train_hypernet:
        directory = ckpt / f"hypernet-{hypernet_key}"
        if is_main():  # after a DT pre-trained further: the hypernetwork of the shorter one is kept, not read
            set_aside_stale_hypernetwork(directory, cfg.offline.pretrain_iterations)
        barrier()
        done = train_hypernetwork(backbone, hypernet, dataset, cfg, directory, seed=seed, logger=logs(directory),
                                  progress=progress, tasks=train)
        key, seconds[f"hypernet-{hypernet_key}/hypernet"] = hypernet_key, done["seconds"]
        provenance[f"hypernet-{hypernet_key}/hypernet"] = stage_provenance(done)
    return Offline(suite, dataset, spec, backbone, hypernet, splits, key, seconds, provenance)

