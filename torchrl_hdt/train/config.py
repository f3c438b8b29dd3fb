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
    #: False (they stay in the context but are no targets, see
    #: ``OnlineEpisodeBuffer.sample_windows``) or "successful" (only in episodes that succeeded)
    imitate_exploration: bool | str = False
    #: which collected episodes the adapters learn from: "all" (the paper's), "successful" (only
    #: episodes that met the success criterion; no update while there is none) or "improving"
    #: (successful ones whose return is at least the current greedy policy's: the mean return
    #: of the latest iteration's ``lfo_greedy_episodes``)
    lfo_train_on: str = "all"
    #: of every iteration's episodes, this many are collected greedily (ε = 0), measuring the
    #: current policy's own return (needed by ``lfo_train_on="improving"``); they count as online
    #: episodes like the others
    lfo_greedy_episodes: int = 0
    # evaluation
    eval_episodes: int = 10
    checkpoint_interval: int = 50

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
        checkpoint_interval=10, imitate_exploration="successful", lfo_train_on="improving",
        lfo_greedy_episodes=2),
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
