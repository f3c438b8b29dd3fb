"""Training and adaptation hyperparameters: the paper's (appendix, "Hyper-parameters") and a small
preset that runs the whole pipeline on a 2-core CPU.

Examples:
    >>> cfg = get_pipeline_preset("paper")
    >>> cfg.context, cfg.batch_per_task, cfg.lr, cfg.lfo_episodes_per_iteration, cfg.eps
    (20, 16, 0.0001, 20, 0.2)
    >>> cfg.lfo_iterations * cfg.lfo_episodes_per_iteration  # the online budget
    4000
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace

__all__ = ["PipelineConfig", "PIPELINE_PRESETS", "get_pipeline_preset"]


@dataclass(frozen=True)
class PipelineConfig:
    """Every knob of the four algorithms (defaults: the paper's)."""

    model: str = "hdt"  #: model preset (see ``torchrl_hdt.presets``)
    #: training tasks held out of both offline stages as the validation split (where adaptation
    #: settings are tuned); -1: a fifth of them (PointMaze 10 of 50, ML45 9 of 45)
    validation_tasks: int = -1
    #: training tasks the offline stages learn from, spread evenly over the rest of the training
    #: split (0: all of them; 10: the paper's "HDT-small-train" ablation)
    offline_tasks: int = 0
    # expert data
    episodes_per_task: int = 1000  #: noisy expert episodes per training task (PointMaze: 100)
    demos_per_task: int = 1
    expert_noise: float = 0.1
    # shared by every stage
    context: int = 20  #: K
    batch_per_task: int = 16  #: M
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 1000
    grad_clip: float = 0.25
    #: bf16 autocast: True, False or "auto" (on where bf16 is fast: AMX, AVX512-BF16, bf16 GPUs)
    autocast: bool | str = "auto"
    #: where the models run: "auto" (CUDA when torch sees a GPU), "cpu", "cuda" or "cuda:N"; the
    #: data and the envs stay on the CPU (see ``torchrl_hdt.device``)
    device: str = "auto"
    # Algorithm 3: DT pre-training, and Algorithm 1: hypernetwork training
    pretrain_iterations: int = 4000
    hypernet_iterations: int = 4000
    updates_per_iteration: int = 10
    # Algorithm 4: meta-IL
    il_iterations: int = 200
    il_batch_size: int = 16
    # Algorithm 2: meta-LfO
    lfo_iterations: int = 200
    lfo_episodes_per_iteration: int = 20
    lfo_updates_per_iteration: int = 10
    lfo_batch_size: int = 16
    lfo_lr: float = 1e-4
    eps: float = 0.2  #: ε-greedy exploration rate
    #: regress on the random actions of ε-greedy steps too: True (the paper's literal reading),
    #: False (they stay in the context but are no targets), "selected" (only in the episodes
    #: ``lfo_train_on`` selected) or "successful" (only in episodes that succeeded); see
    #: ``torchrl_hdt.train.selection.imitation_mask``
    imitate_exploration: bool | str = False
    #: which collected episodes the adapters learn from: "all" (the paper's), "top" (the best
    #: ``lfo_top_fraction`` by return, at least as good as the greedy policy: reward-only),
    #: "successful" (episodes that met the success criterion) or "improving" (successful ones at
    #: least as good as the greedy policy); see ``torchrl_hdt.train.selection.select_episodes``
    lfo_train_on: str = "all"
    lfo_top_fraction: float = 0.2
    #: of every iteration's episodes, this many are collected greedily (ε = 0), measuring the
    #: current policy's own return (needed by ``lfo_train_on="improving"``); they count as online
    #: episodes like the others
    lfo_greedy_episodes: int = 0
    # evaluation
    eval_episodes: int = 10
    checkpoint_interval: int = 50

    def __post_init__(self):
        from torchrl_hdt.train.selection import IMITATE, TRAIN_ON

        if self.lfo_train_on not in TRAIN_ON:
            raise ValueError(f"lfo_train_on must be one of {TRAIN_ON}, got {self.lfo_train_on!r}")
        if not any(self.imitate_exploration is o or (isinstance(o, str) and self.imitate_exploration == o)
                   for o in IMITATE):
            raise ValueError(f"imitate_exploration must be one of {IMITATE}, got {self.imitate_exploration!r}")
        if self.autocast not in (True, False, "auto"):
            raise ValueError(f"autocast must be True, False or 'auto', got {self.autocast!r}")
        n, g = self.lfo_episodes_per_iteration, self.lfo_greedy_episodes
        if not 0 <= g < n or (self.lfo_train_on == "improving" and g == 0):
            raise ValueError(f"lfo_greedy_episodes={g} must be in [0, {n}) (lfo_episodes_per_iteration), "
                             "and >= 1 for lfo_train_on='improving'")
        if not isinstance(self.device, str) or not (
                self.device in ("auto", "cpu") or self.device == "cuda" or self.device.startswith("cuda:")):
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        if not 0 < self.lfo_top_fraction <= 1:
            raise ValueError(f"lfo_top_fraction must be in (0, 1], got {self.lfo_top_fraction}")
        if not 0 <= self.eps <= 1:
            raise ValueError(f"eps must be a rate in [0, 1], got {self.eps}")
        if self.offline_tasks < 0:
            raise ValueError(f"offline_tasks must be >= 0 (0: every training task), got {self.offline_tasks}")
        if self.validation_tasks < -1:
            raise ValueError(f"validation_tasks must be >= 0 (or -1: a fifth), got {self.validation_tasks}")
        positive = ("episodes_per_task", "demos_per_task", "context", "batch_per_task", "updates_per_iteration",
                    "il_batch_size", "lfo_episodes_per_iteration", "lfo_batch_size", "eval_episodes",
                    "checkpoint_interval")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("pretrain_iterations", "hypernet_iterations", "il_iterations", "lfo_iterations",
                     "lfo_updates_per_iteration", "warmup_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    def replace(self, **changes) -> "PipelineConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)

    def override(self, assignments: list[str] | tuple[str, ...]) -> "PipelineConfig":
        """A copy with ``"key=value"`` assignments applied (the examples' ``--set``); values are
        read as JSON (``1e-3``, ``50``, ``true``) and fall back to plain strings (``hdt-small``).

        Examples:
            >>> cfg = PIPELINE_PRESETS["small"].override(["lfo_lr=1e-3", "lfo_updates_per_iteration=40"])
            >>> cfg.lfo_lr, cfg.lfo_updates_per_iteration
            (0.001, 40)
        """
        types = {f.name: f.type for f in fields(self)}
        changes = {}
        for item in assignments:
            key, sep, text = item.partition("=")
            key = key.strip().replace("-", "_")
            if not sep:
                raise ValueError(f"expected key=value, got {item!r}")
            if key not in types:
                raise ValueError(f"unknown setting {key!r}; available: {', '.join(types)}")
            try:
                value = text if types[key] == "str" else json.loads(text)
            except json.JSONDecodeError:
                value = text
            current = getattr(self, key)
            if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if "str" not in types[key] and type(value) is not type(current) and not (
                    "bool" in types[key] and isinstance(value, bool)):
                raise ValueError(f"{key} takes a {types[key]}, got {text!r}")
            changes[key] = value
        return self.replace(**changes)


PIPELINE_PRESETS: dict[str, PipelineConfig] = {
    "paper": PipelineConfig(),
    # about 16 minutes end to end on a 2-core CPU for PointMaze (see README for the measured time)
    "small": PipelineConfig(
        model="hdt-small", episodes_per_task=10, demos_per_task=1, batch_per_task=4,
        lr=1e-3, warmup_steps=50, pretrain_iterations=40, hypernet_iterations=15,
        updates_per_iteration=10, il_iterations=50, lfo_iterations=5, lfo_episodes_per_iteration=10,
        lfo_updates_per_iteration=20, lfo_batch_size=64, lfo_lr=1e-3, eval_episodes=10,
        checkpoint_interval=10, imitate_exploration="selected", lfo_train_on="top",
        lfo_greedy_episodes=2),  # the reward-only rule, chosen on the validation split (README)
    # seconds, for tests
    "tiny": PipelineConfig(
        model="hdt-small", episodes_per_task=2, demos_per_task=1, batch_per_task=2, lr=1e-3,
        warmup_steps=1, pretrain_iterations=2, hypernet_iterations=2, updates_per_iteration=2,
        il_iterations=2, il_batch_size=4, lfo_iterations=2, lfo_episodes_per_iteration=2,
        lfo_updates_per_iteration=2, lfo_batch_size=4, eval_episodes=2, checkpoint_interval=1,
        autocast=False),
}


def get_pipeline_preset(name: str) -> PipelineConfig:
    if name not in PIPELINE_PRESETS:
        raise ValueError(f"unknown pipeline preset {name!r}; available: {', '.join(PIPELINE_PRESETS)}")
    return PIPELINE_PRESETS[name]
