"""Algorithm 3: multi-task DT pre-training (and Prompt-DT's, with the demo as prompt)."""
from __future__ import annotations

from pathlib import Path

from torch import nn

from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.modules import make_dt_actor, make_pdt_actor
from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.offline import fit_offline

__all__ = ["pretrain_dt"]


def pretrain_dt(spec: HDTSpec, backbone: nn.Module, dataset: ExpertDataset, cfg: PipelineConfig,
                directory: str | Path, seed: int = 0, logger=None, progress: bool = True,
                tasks: list | None = None) -> dict:
    """Trains every parameter of ``backbone`` on M windows of every training task per update.

    With ``spec.finetune == "prompt"`` (PDT) the batch's demonstration (without actions) is the
    prompt. Resumable: the stage's checkpoint is ``<directory>/pretrain.pt``.
    """
    actor = make_pdt_actor(backbone) if spec.finetune == "prompt" else make_dt_actor(backbone)
    return fit_offline("pretrain", actor, [backbone], dataset, cfg, cfg.offline.pretrain_iterations,
                       directory, seed, logger, progress, tasks)
