"""Algorithm 1: hypernetwork training with the pre-trained DT frozen."""
from __future__ import annotations

from pathlib import Path

from torch import nn

from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.modules import make_hdt_actor
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.offline import fit_offline

__all__ = ["train_hypernetwork"]


def train_hypernetwork(backbone: nn.Module, hypernet: nn.Module, dataset: ExpertDataset,
                       cfg: PipelineConfig, directory: str | Path, seed: int = 0, logger=None,
                       progress: bool = True, tasks: list | None = None) -> dict:
    """Only the hypernetwork learns: every window's adapters are generated from a demonstration of
    its task (without actions), per sample. The DT's weights get no gradient and stay bit-identical.
    Resumable: the stage's checkpoint is ``<directory>/hypernet.pt``.
    """
    actor = make_hdt_actor(backbone, hypernet)
    return fit_offline("hypernet", actor, [hypernet], dataset, cfg, cfg.offline.hypernet_iterations,
                       directory, seed, logger, progress, tasks)
