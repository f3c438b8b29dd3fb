"""SiMPL's settings (Nam et al., 2022, skill-based meta-RL following SPiRL), one preset.

SiMPL learns skills from offline data (a skill VAE: ``H`` actions -> a latent skill ``z``, a
closed-loop decoder ``(state, z) -> action`` and a skill prior ``p(z | state)``), meta-trains a
task-conditioned high-level policy ``pi(z | state, e)`` over the training tasks (``e`` from a
permutation-invariant encoder of transitions, PEARL's), and fine-tunes it online on each test task
with SAC, regularised towards the meta-trained policy, the high-level policy acting every ``H``
steps. The sizes follow the SiMPL / SPiRL papers where they give them (``H = 10``, a 10-D skill,
a 5-D task embedding, the skill VAE's ``beta``); the fine-tuning learning rate is the HDT paper's
(its table of hyper-parameters: "SiMPL learning rate 5e-5"). How long each stage runs comes from
the pipeline preset (:mod:`torchrl_hdt.baselines.simpl`).

Examples:
    >>> spec = get_simpl_preset("simpl")
    >>> spec.horizon, spec.skill_dim, spec.finetune_lr
    (10, 10, 5e-05)
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SimplSpec", "SIMPL_PRESETS", "get_simpl_preset"]


@dataclass(frozen=True)
class SimplSpec:
    """SiMPL's networks and optimisation.

    Args:
        horizon: ``H``, the steps of one skill (the high-level policy acts every ``H`` steps).
        skill_dim: size of the latent skill ``z``.
        task_dim: size of the task embedding ``e``.
        hidden: hidden layer sizes of every network.
        batch_size: skill windows per skill-VAE update, and high-level transitions per
            fine-tuning update.
        batch_per_task: high-level transitions per training task in a meta-training update.
        context_size: high-level transitions per training task the task encoder reads in
            meta-training.
        updates_per_iteration: gradient updates per offline iteration (both offline stages).
        skill_lr: Adam learning rate of the skill VAE and prior (SPiRL's 1e-3).
        meta_lr: Adam learning rate of meta-training (SAC's 3e-4).
        finetune_lr: Adam learning rate of the online fine-tuning (the HDT paper's 5e-5).
        beta: weight of the skill posterior's KL to ``N(0, I)`` (SPiRL's 5e-4).
        task_kl: weight of the task posterior's KL to ``N(0, I)`` (PEARL's 0.1).
        alpha: weight of the KL regulariser (towards the skill prior in meta-training, towards the
            meta-trained policy in fine-tuning): its initial value where a target KL is set,
            else fixed.
        target_kl: meta-training's target ``KL(pi || p(z | s))``: ``alpha`` is tuned to it by
            SACLoss's own temperature loss (SiMPL's maze setting, 0.5); ``None``: ``alpha`` fixed.
        finetune_target_kl: the same in fine-tuning, ``KL(pi || pi_meta)`` (SiMPL's maze
            setting, 1.0).
        alpha_lr: Adam learning rate of ``log alpha`` (SiMPL's is 3e-4 over millions of
            updates; 10x that here, where meta-training has 1,500 and fine-tuning 100).
        gamma: high-level discount (one high-level step = ``H`` env steps).
        tau: soft target-update rate of the critics.
    """

    horizon: int = 10
    skill_dim: int = 10
    task_dim: int = 5
    hidden: tuple = (128, 128)
    batch_size: int = 256
    batch_per_task: int = 16
    context_size: int = 16
    updates_per_iteration: int = 100
    skill_lr: float = 1e-3
    meta_lr: float = 3e-4
    finetune_lr: float = 5e-5
    beta: float = 5e-4
    task_kl: float = 0.1
    alpha: float = 0.1
    target_kl: float | None = 0.5
    finetune_target_kl: float | None = 1.0
    alpha_lr: float = 3e-3
    gamma: float = 0.99
    tau: float = 0.005

    def __post_init__(self):
        ints = ("horizon", "skill_dim", "task_dim", "batch_size", "batch_per_task", "context_size",
                "updates_per_iteration")
        for name in ints:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise ValueError(f"hidden must be positive layer sizes, got {self.hidden}")
        if not (self.skill_lr > 0 and self.meta_lr > 0 and self.finetune_lr > 0 and self.alpha_lr > 0):
            raise ValueError("skill_lr, meta_lr, finetune_lr and alpha_lr must be > 0")
        if min(self.beta, self.task_kl, self.alpha) < 0 or not (0 <= self.gamma <= 1 and 0 < self.tau <= 1):
            raise ValueError("beta, task_kl and alpha must be >= 0, gamma in [0, 1] and tau in (0, 1]")
        if any(k is not None and not k > 0 for k in (self.target_kl, self.finetune_target_kl)):
            raise ValueError("target_kl and finetune_target_kl must be > 0 or None (a fixed alpha)")


SIMPL_PRESETS: dict[str, SimplSpec] = {"simpl": SimplSpec()}


def get_simpl_preset(name: str) -> SimplSpec:
    if name not in SIMPL_PRESETS:
        raise ValueError(f"unknown SiMPL preset {name!r}; available: {', '.join(SIMPL_PRESETS)}")
    return SIMPL_PRESETS[name]
