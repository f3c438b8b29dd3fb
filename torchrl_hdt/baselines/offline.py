"""The baselines' offline stage: multi-task training on the expert transitions of the training tasks.

The same data and split as the DT's pre-training: the expert dataset of the pipeline preset
(collected, or resumed, and verified as :func:`~torchrl_hdt.train.pipeline.run_offline` does), the
training tasks less the validation split (:func:`~torchrl_hdt.train.protocol.task_splits`), one
agent over all of them (the observation is the suite's agent observation, with no task or
demonstration input: the paper's appendix gives these baselines none), the observation statistics
of the training tasks only. It runs ``cfg.offline.pretrain_iterations`` iterations of
``spec.updates_per_iteration`` updates as a resumable :class:`~torchrl_hdt.train.stage.Stage`;
the checkpoint goes to ``<run_dir>/checkpoints/<algorithm>-<key>/``, keyed by what made it
(:func:`baseline_key`). The agent lives on ``cfg.device`` (the data stay on the CPU).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torchrl.data import TensorDictReplayBuffer

from torchrl_hdt.baselines.agent import Agent
from torchrl_hdt.baselines.specs import BaselineSpec, get_baseline_preset
from torchrl_hdt.baselines.transitions import episode_transitions, transition_buffer
from torchrl_hdt.data.collect import collect
from torchrl_hdt.data.dataset import ExpertDataset, compute_stats
from torchrl_hdt.device import resolve_device
from torchrl_hdt.io import read_json, write_json
from torchrl_hdt.envs.suite import Suite, get_suite
from torchrl_hdt.record.loggers import resolve_logger
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.protocol import settings_key, task_splits
from torchrl_hdt.train.provenance import stage_provenance
from torchrl_hdt.train.stage import Stage

__all__ = ["BaselineOffline", "baseline_key", "expert_data", "run_baseline_offline", "training_stats"]


@dataclass
class BaselineOffline:
    """What the offline stage produces (the counterpart of
    :class:`~torchrl_hdt.train.pipeline.Offline`): the trained ``agent``, the ``stats`` it
    normalises with, the task splits, ``key``, naming what made it, ``seconds``, its stage's
    recorded training time, and ``provenance``, its stage's digest and where it trained
    (:func:`~torchrl_hdt.train.provenance.stage_provenance`)."""

    suite: Suite
    dataset: ExpertDataset
    spec: BaselineSpec
    agent: Agent
    stats: dict
    splits: dict = field(default_factory=dict)
    key: str = ""
    #: the training transitions it learnt from, read only (meta-LfO mixes them with the online ones)
    buffer: TensorDictReplayBuffer | None = None
    seconds: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def new_agent(self) -> Agent:
        """A copy of the trained agent (networks, targets, optimiser state) to fine-tune."""
        agent = Agent(self.spec, self.suite.obs_dim, self.suite.act_dim, self.stats, self.agent.device)
        agent.load_state_dict(self.agent.state_dict())
        return agent


def baseline_key(spec: BaselineSpec, dataset_meta: dict, train_tasks, seed: int) -> str:
    """What made an offline baseline checkpoint: its spec, the dataset's settings, the training
    tasks and the seed (iteration counts left out: a longer run extends the stage)."""
    return settings_key("baseline", spec, dataset_meta, [t.name for t in train_tasks], seed)


def expert_data(suite_name: str, cfg: PipelineConfig, data_dir: str | Path, workers: int = 2, seed: int = 0,
                progress: bool = True, suite_kwargs: dict | None = None) -> tuple:
    """``(suite, dataset, splits, train tasks, dataset settings)``: the expert data of the pipeline
    preset, collected (or resumed) and verified, and the DT's training split (the validation
    tasks held out), shared by every method that is not DT-based."""
    suite_kwargs = dict(suite_kwargs or {})
    suite = get_suite(suite_name, **suite_kwargs)
    collect(suite_name, data_dir, workers=workers, seed=seed, report=True, progress=progress,
            suite_kwargs=suite_kwargs, **cfg.data.collect_kwargs())
    dataset = ExpertDataset(data_dir)
    dataset.verify(hashes=True)
    splits = task_splits(suite, **cfg.data.split_kwargs())
    train = [t for t in splits["train"] if t.name in {d.name for d in dataset.tasks("train")}]
    return suite, dataset, splits, train, {k: v for k, v in dataset.meta.items() if k != "task_names"}


def training_stats(directory: str | Path, dataset: ExpertDataset, train) -> dict:
    """The observation statistics of the training tasks ``train``, computed once and kept in
    ``<directory>/stats.json`` (a checkpoint directory's: the offline agent is normalised by them)."""
    path = Path(directory) / "stats.json"
    if not path.is_file():
        write_json(path, compute_stats(dataset, train))
    return read_json(path, "delete it: it is recomputed from the dataset")


def run_baseline_offline(suite_name: str, cfg: PipelineConfig, run_dir: str | Path, data_dir: str | Path,
                         workers: int = 2, seed: int = 0, logger=None, progress: bool = True,
                         suite_kwargs: dict | None = None, spec: BaselineSpec | None = None) -> BaselineOffline:
    """Collects (or resumes) and verifies the expert data, then trains (or resumes) the baseline
    ``spec`` (default: the preset named ``cfg.model``, see
    :data:`~torchrl_hdt.baselines.specs.BASELINE_PRESETS`) on the training tasks' transitions (see
    the module docstring). ``logger``: a TorchRL logger, ``None`` or a kind, then built in the
    checkpoint's directory (``<run_dir>/checkpoints/<algorithm>-<key>/logs``)."""
    spec = get_baseline_preset(cfg.model) if spec is None else spec
    device = resolve_device(cfg.device)  # an absent GPU is refused before any work
    suite, dataset, splits, train, meta = expert_data(suite_name, cfg, data_dir, workers, seed, progress, suite_kwargs)
    key = baseline_key(spec, meta, train, seed)
    directory = Path(run_dir) / "checkpoints" / f"{spec.algorithm}-{key}"
    stats = training_stats(directory, dataset, train)
    logger = resolve_logger(logger, directory, "logs", hparams=cfg)  # a kind: beside the checkpoint
    torch.manual_seed(seed)  # the initial weights are the seed's, whatever drew random numbers before
    agent = Agent(spec, suite.obs_dim, suite.act_dim, stats, device)
    buffer = transition_buffer(torch.cat([episode_transitions(dataset.episodes(t).to_tensordict()) for t in train]),
                               spec.batch_size)

    def step(_: int) -> dict:
        agent.actor.train()
        metrics = [agent.update(buffer.sample()) for _ in range(spec.updates_per_iteration)]
        # CQL's warm-up may end inside an iteration: each term averaged over the updates that had it
        terms = {k: [m[k] for m in metrics if k in m] for k in dict.fromkeys(k for m in metrics for k in m)}
        return {k: sum(v) / len(v) for k, v in terms.items()}

    torch.manual_seed(seed)
    done = Stage(f"offline-{spec.algorithm}", directory, cfg.offline.pretrain_iterations, cfg.checkpoint_interval,
                 logger, progress).run({"agent": agent}, step)
    stage = f"{directory.name}/offline-{spec.algorithm}"
    return BaselineOffline(suite, dataset, spec, agent, stats, splits, key, buffer, {stage: done["seconds"]},
                           {stage: stage_provenance(done)})
