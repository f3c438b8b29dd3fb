"""Training and adaptation hyperparameters, in typed groups, one per stage: the paper's (appendix,
"Hyper-parameters") and training presets that run the whole pipeline on a 2-core CPU.

* ``data``: the expert datasets and the task splits (read by the collection and the splits);
* ``offline``: DT pre-training (Algorithm 3) and hypernetwork training (Algorithm 1);
* ``il``: meta-IL (Algorithm 4); ``lfo``: meta-LfO (Algorithm 2);
* ``eval``: the greedy evaluations before and after adaptation;
* ``log``: the logger and the recorded test episodes;
* top level, shared by every stage: ``model`` (a model preset name, see
  :data:`~torchrl_hdt.presets.MODEL_PRESETS`, or an :class:`~torchrl_hdt.modules.HDTSpec`),
  ``context`` (K), ``device``, ``autocast``, ``weight_decay``, ``grad_clip``,
  ``checkpoint_interval``.

Every setting is checked at construction (its type, its ``Literal`` options, the rules between
settings), so a bad one fails before any stage runs, with a message naming it. On the command line
the examples take the same names as Hydra overrides (``lfo.lr=1e-3``, see
:mod:`torchrl_hdt.train.compose`).

Examples:
    >>> cfg = get_training_preset("paper")
    >>> cfg.context, cfg.offline.batch_per_task, cfg.offline.lr, cfg.lfo.episodes_per_iteration, cfg.lfo.eps
    (20, 16, 0.0001, 20, 0.2)
    >>> cfg.lfo.iterations * cfg.lfo.episodes_per_iteration  # the online budget
    4000
    >>> cfg.replace(lfo={"lr": 1e-3}).lfo.lr, cfg.lfo.lr
    (0.001, 0.0001)
    >>> PipelineConfig.from_dict({"lfo": {"train_on": "best"}})
    Traceback (most recent call last):
    ...
    ValueError: lfo.train_on must be one of ['all', 'top', 'successful', 'improving'], got 'best'
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal, Mapping, Union, get_args, get_origin, get_type_hints

from torchrl_hdt.data.sampler import DEMO_SOURCES
from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.train.keep_best import TIES as KEEP_BEST_TIES
from torchrl_hdt.train.selection import IMITATE, TRAIN_ON

#: the meta-LfO exploration kinds (``lfo.exploration``) and returns-to-go (``lfo.returns_to_go``)
EXPLORATION = ("uniform", "gaussian")
RETURNS_TO_GO = ("relabeled", "collected")
#: the offline stages' learning rate after the warm-up (``offline.lr_schedule``)
LR_SCHEDULES = ("constant", "cosine")

__all__ = ["PipelineConfig", "DataConfig", "OfflineConfig", "ILConfig", "LfOConfig", "EvalConfig", "LogConfig",
           "TRAINING_PRESETS", "get_training_preset", "LOGGERS"]

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
Autocast = Literal[True, False, "auto"]


def _checked(name: str, value: Any, hint: Any) -> Any:
    """``value`` if it has the type ``hint`` (ints are taken for floats; floats must be finite),
    else a ValueError naming the setting ``name``."""
    if get_origin(hint) is Literal:
        if any(value == o and type(value) is type(o) for o in get_args(hint)):
            return value
        raise ValueError(f"{name} must be one of {list(get_args(hint))}, got {value!r}")
    if get_origin(hint) is Union:
        for option in get_args(hint):
            try:
                return _checked(name, value, option)
            except ValueError:
                pass
        raise ValueError(f"{name} takes {' or '.join(getattr(o, '__name__', str(o)) for o in get_args(hint))}, "
                         f"got {value!r}")
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, hint) or (hint in (int, float) and isinstance(value, bool)):
        raise ValueError(f"{name} takes a {hint.__name__}, got {value!r}")
    if hint is float and not math.isfinite(value):  # no setting means anything at nan or inf
        raise ValueError(f"{name} takes a finite float, got {value!r}")
    return value


class _Group:
    """A typed, frozen group of settings: types checked (and ints made floats) at construction,
    then the group's own rules (:meth:`_rules`)."""

    _name = ""

    def __post_init__(self):
        hints = get_type_hints(type(self), globals())
        for f in fields(self):
            object.__setattr__(self, f.name, _checked(self._key(f.name), getattr(self, f.name), hints[f.name]))
        self._rules()

    def _key(self, name: str) -> str:
        return f"{self._name}.{name}" if self._name else name

    def _rules(self) -> None:
        pass

    def _at_least(self, bound: int, *names: str) -> None:
        for name in names:
            if getattr(self, name) < bound:
                raise ValueError(f"{self._key(name)} must be >= {bound}, got {getattr(self, name)}")

    def _positive(self, *names: str) -> None:
        for name in names:
            if getattr(self, name) <= 0:
                raise ValueError(f"{self._key(name)} must be > 0, got {getattr(self, name)}")

    @classmethod
    def from_dict(cls, values: Mapping) -> "_Group":
        _refuse_unknown(cls, values)
        return cls(**values)


def _refuse_unknown(cls, values: Mapping) -> None:
    known = [f.name for f in fields(cls)]
    unknown = [k for k in values if k not in known]
    if unknown:
        prefix = f"{cls._name}." if cls._name else ""
        raise ValueError(f"unknown setting {prefix + unknown[0]!r}; available: {', '.join(prefix + k for k in known)}")


@dataclass(frozen=True)
class DataConfig(_Group):
    """The expert data and the task splits."""

    _name = "data"
    #: training tasks held out of both offline stages as the validation split (where adaptation
    #: settings are tuned); -1: a fifth of them (PointMaze 10 of 50, ML45 9 of 45)
    validation_tasks: int = -1
    #: instead of the seeded draw: one of the suite's named validation splits (ML45:
    #: "novel-objects", training tasks whose objects no other training task has) or comma-separated
    #: training task names; "" draws ``validation_tasks`` of them
    validation_set: str = ""
    #: training tasks the offline stages learn from, spread evenly over the rest of the training
    #: split (0: all of them; 10: the paper's "HDT-small-train" ablation)
    offline_tasks: int = 0
    episodes_per_task: int = 1000  #: noisy expert episodes per training task (PointMaze: 100)
    demos_per_task: int = 1
    expert_noise: float = 0.1
    #: where the noisy training episodes start: "task" (the task's start cell, the paper's data) or
    #: "any" (PointMaze: a free cell drawn per episode, the task's goal kept; its demos keep the
    #: task's start): the DT then learns to reach a goal from every cell, as unseen tasks from other
    #: start cells need
    episode_starts: Literal["task", "any"] = "task"

    def split_kwargs(self) -> dict:
        """These settings as :func:`~torchrl_hdt.train.protocol.task_splits`' arguments."""
        return dict(n_validation=self.validation_tasks, n_train=self.offline_tasks, validation_set=self.validation_set)

    def collect_kwargs(self) -> dict:
        """These settings as :func:`~torchrl_hdt.data.collect.collect`'s arguments."""
        return dict(episodes=self.episodes_per_task, demos=self.demos_per_task, noise=self.expert_noise,
                    episode_starts=self.episode_starts)

    def _rules(self):
        self._at_least(1, "episodes_per_task", "demos_per_task")
        self._at_least(0, "offline_tasks", "expert_noise")
        self._at_least(-1, "validation_tasks")


@dataclass(frozen=True)
class OfflineConfig(_Group):
    """Algorithm 3 (DT pre-training) and Algorithm 1 (hypernetwork training)."""

    _name = "offline"
    pretrain_iterations: int = 4000
    hypernet_iterations: int = 4000
    updates_per_iteration: int = 10
    batch_per_task: int = 16  #: M windows of every training task per update
    lr: float = 1e-4
    warmup_steps: int = 1000
    #: the hypernetwork's demonstrations: "demos" (each training task's noise-free demos, the
    #: paper's) or "demos+episodes" (its noisy training episodes too, without their actions:
    #: ten times the distinct demonstrations at the small scale)
    hypernet_demos: Literal[DEMO_SOURCES] = "demos"
    #: the largest fraction of a demonstration's steps cut from its start in hypernetwork training
    #: (each task's demo of a batch is its suffix from a uniformly drawn step, timed from 0): demos
    #: that start in cells the training tasks never start in, as unseen tasks' do (0: the paper's)
    hypernet_demo_crop: float = 0.0
    #: the learning rate after the warm-up: "constant" (the paper's) or "cosine" (down to a tenth
    #: of ``lr`` by each stage's last update; the iteration counts then key the checkpoints, so a
    #: longer run trains anew instead of extending one whose rate has already decayed)
    lr_schedule: Literal[LR_SCHEDULES] = "constant"

    def _rules(self):
        self._at_least(1, "updates_per_iteration", "batch_per_task")
        self._at_least(0, "pretrain_iterations", "hypernet_iterations", "warmup_steps")
        self._positive("lr")
        if not 0.0 <= self.hypernet_demo_crop < 1.0:
            raise ValueError(f"offline.hypernet_demo_crop must be in [0, 1), got {self.hypernet_demo_crop}")


@dataclass(frozen=True)
class ILConfig(_Group):
    """Algorithm 4, meta-IL: updates of the fine-tuned parameters on the demonstration."""

    _name = "il"
    iterations: int = 200
    batch_size: int = 16
    lr: float = 1e-4

    def _rules(self):
        self._at_least(1, "batch_size")
        self._at_least(0, "iterations")
        self._positive("lr")


@dataclass(frozen=True)
class LfOConfig(_Group):
    """Algorithm 2, meta-LfO: online episodes and adapter updates."""

    _name = "lfo"
    iterations: int = 200
    episodes_per_iteration: int = 20
    updates_per_iteration: int = 10
    batch_size: int = 16
    lr: float = 1e-4
    #: how the exploring envs depart from the policy's action: "uniform" (ε-greedy, the paper's:
    #: a fraction ``eps`` of the steps take a uniform random action) or "gaussian" (every step adds
    #: ``N(0, noise_std^2)``, clipped to the bounds: :class:`~torchrl_hdt.collectors.GaussianNoise`)
    exploration: Literal[EXPLORATION] = "uniform"
    eps: float = 0.2  #: ε-greedy exploration rate
    noise_std: float = 0.2  #: the Gaussian exploration's std, in action units
    #: the Gaussian noise's correlation from one step of an episode to the next, in [0, 1): 0 draws
    #: it anew every step; ρ > 0 makes it a discretised Ornstein-Uhlenbeck process that pushes the
    #: same way for ~1 / (1 - ρ) steps (``GaussianNoise(correlation=...)``)
    noise_correlation: float = 0.0
    #: what the stored episodes condition on when they train: "relabeled" (their actual
    #: returns-to-go, TorchRL's ``Reward2GoTransform``: the paper's, after ODT) or "collected"
    #: (the returns-to-go they were rolled out with: the demo's return less the rewards so far,
    #: so the selected episodes are imitated under the conditioning the rollouts see)
    returns_to_go: Literal[RETURNS_TO_GO] = "relabeled"
    #: regress on the random actions of ε-greedy steps too: True (the paper's literal reading),
    #: False (they stay in the context but are no targets), "selected" (only in the episodes
    #: ``train_on`` selected) or "successful" (only in episodes that succeeded); see
    #: ``torchrl_hdt.train.selection.imitation_mask``
    imitate_exploration: Literal[IMITATE] = False
    #: which collected episodes the adapters learn from: "all" (the paper's), "top" (the best
    #: ``top_fraction`` by return, at least as good as the greedy policy: reward-only),
    #: "successful" (episodes that met the success criterion) or "improving" (successful ones at
    #: least as good as the greedy policy); see ``torchrl_hdt.train.selection.select_episodes``
    train_on: Literal[TRAIN_ON] = "all"
    top_fraction: float = 0.2
    #: of every iteration's episodes, this many are collected greedily (ε = 0), measuring the
    #: current policy's own return (needed by ``train_on="improving"``); they count as online
    #: episodes like the others
    greedy_episodes: int = 0
    #: end on the adapters of the iteration whose greedy episodes had the highest mean return
    #: (the generated ones included), not on the last update's: updates that lose a task are
    #: undone (reads returns only; needs ``greedy_episodes >= 1``; the state after the last
    #: iteration's updates is never measured, so never kept; the DT methods only):
    #: :class:`~torchrl_hdt.train.keep_best.BestParameters`
    keep_best: bool = False
    #: with ``keep_best``, which adapters a tie of greedy returns keeps: "earlier" (a policy is
    #: replaced only by a strictly better one) or "later" (the latest measured; on a sparse reward
    #: whose greedy episodes all return 0 the updates are then kept, not thrown away)
    keep_best_ties: Literal[KEEP_BEST_TIES] = "earlier"
    #: processes stepping the online episodes of the DT methods (TorchRL's ``MultiSyncCollector``,
    #: each a slice of the batch; 1: ``Collector`` in this process). The same seeds give the same
    #: episodes with any number (tested), so it is part of no result's key
    collector_workers: int = 1

    def _rules(self):
        self._at_least(1, "episodes_per_iteration", "batch_size", "collector_workers")
        self._at_least(0, "iterations", "updates_per_iteration")
        self._positive("lr")
        n, g = self.episodes_per_iteration, self.greedy_episodes
        if not 0 <= g < n or (g == 0 and (self.train_on == "improving" or self.keep_best)):
            raise ValueError(f"lfo.greedy_episodes={g} must be in [0, {n}) (lfo.episodes_per_iteration), "
                             "and >= 1 for lfo.train_on='improving' and lfo.keep_best")
        if self.keep_best_ties != "earlier" and not self.keep_best:
            raise ValueError(f"lfo.keep_best_ties={self.keep_best_ties!r} breaks the ties of lfo.keep_best, "
                             "which is off: set lfo.keep_best=true too")
        if not 0 < self.top_fraction <= 1:
            raise ValueError(f"lfo.top_fraction must be in (0, 1], got {self.top_fraction}")
        if not 0 <= self.eps <= 1:
            raise ValueError(f"lfo.eps must be a rate in [0, 1], got {self.eps}")
        if not self.noise_std >= 0:
            raise ValueError(f"lfo.noise_std must be >= 0, got {self.noise_std}")
        if not 0 <= self.noise_correlation < 1:
            raise ValueError(f"lfo.noise_correlation must be in [0, 1), got {self.noise_correlation}")
        if self.noise_correlation and self.exploration != "gaussian":
            raise ValueError(f"lfo.noise_correlation={self.noise_correlation} correlates the Gaussian noise, but "
                             f"lfo.exploration={self.exploration!r}: set lfo.exploration=gaussian too")


@dataclass(frozen=True)
class EvalConfig(_Group):
    """The greedy evaluations of every setting (before and after adaptation, the Train column)."""

    _name = "eval"
    episodes: int = 10  #: greedy episodes per evaluation, each with its own seed

    def _rules(self):
        self._at_least(1, "episodes")


@dataclass(frozen=True)
class LogConfig(_Group):
    """Where metrics go and what is recorded."""

    _name = "log"
    logger: Literal[LOGGERS] = "csv"  #: the TorchRL logger of the run's metrics
    videos: int = 0  #: test episodes recorded before and after adaptation (0: none)

    def _rules(self):
        self._at_least(0, "videos")


_GROUPS = {"data": DataConfig, "offline": OfflineConfig, "il": ILConfig, "lfo": LfOConfig, "eval": EvalConfig,
           "log": LogConfig}


@dataclass(frozen=True)
class PipelineConfig(_Group):
    """Every knob of the four algorithms (defaults: the paper's), grouped by the stage that reads it."""

    model: Union[str, HDTSpec] = "hdt"  #: a model preset name (``torchrl_hdt.presets``) or a spec
    context: int = 20  #: K
    #: bf16 autocast: True, False or "auto" (on where bf16 is fast: AMX, AVX512-BF16, bf16 GPUs)
    autocast: Autocast = "auto"
    #: where the models run: "auto" (CUDA when torch sees a GPU), "cpu", "cuda" or "cuda:N"; the
    #: data and the envs stay on the CPU (see ``torchrl_hdt.device``)
    device: str = "auto"
    weight_decay: float = 1e-4  #: of every stage's optimizer
    grad_clip: float = 0.25  #: of every stage's updates (0: none)
    checkpoint_interval: int = 50  #: iterations between checkpoints of every stage
    data: DataConfig = field(default_factory=DataConfig)
    offline: OfflineConfig = field(default_factory=OfflineConfig)
    il: ILConfig = field(default_factory=ILConfig)
    lfo: LfOConfig = field(default_factory=LfOConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def _rules(self):
        self._at_least(1, "context", "checkpoint_interval")
        self._at_least(0, "weight_decay", "grad_clip")
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")

    @property
    def model_name(self) -> str:
        """The model's label in directory names and tables."""
        return self.model if isinstance(self.model, str) else self.model.name or "custom"

    @classmethod
    def from_dict(cls, values: Mapping) -> "PipelineConfig":
        """From plain (nested) values, e.g. a composed Hydra config; a ``model`` mapping is an
        :class:`~torchrl_hdt.modules.HDTSpec`'s fields."""
        _refuse_unknown(cls, values)
        values = dict(values)
        for name, group in _GROUPS.items():
            if name in values and isinstance(values[name], Mapping):
                values[name] = group.from_dict(values[name])
        if isinstance(values.get("model"), Mapping):
            values["model"] = HDTSpec.from_dict(values["model"])
        return cls(**values)

    def replace(self, **changes) -> "PipelineConfig":
        """A copy with ``changes``; a group's value may be a mapping of its changed fields
        (``cfg.replace(lfo={"lr": 1e-3})``)."""
        for name, value in changes.items():
            if name in _GROUPS and isinstance(value, Mapping):
                changes[name] = _GROUPS[name].from_dict({**asdict(getattr(self, name)), **value})
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


TRAINING_PRESETS: dict[str, PipelineConfig] = {
    "paper": PipelineConfig(),
    # about 16 minutes end to end on a 2-core CPU for PointMaze (see README for the measured time)
    "small": PipelineConfig(
        model="hdt-small", checkpoint_interval=10,
        data=DataConfig(episodes_per_task=10, demos_per_task=1),
        offline=OfflineConfig(pretrain_iterations=40, hypernet_iterations=15, updates_per_iteration=10,
                              batch_per_task=4, lr=1e-3, warmup_steps=50),
        il=ILConfig(iterations=50, lr=1e-3),
        # the reward-only rule, chosen on the validation split (README)
        lfo=LfOConfig(iterations=5, episodes_per_iteration=10, updates_per_iteration=20, batch_size=64, lr=1e-3,
                      imitate_exploration="selected", train_on="top", greedy_episodes=2),
        eval=EvalConfig(episodes=10)),
    # seconds, for tests
    "tiny": PipelineConfig(
        model="hdt-small", checkpoint_interval=1, autocast=False,
        data=DataConfig(episodes_per_task=2, demos_per_task=1),
        offline=OfflineConfig(pretrain_iterations=2, hypernet_iterations=2, updates_per_iteration=2,
                              batch_per_task=2, lr=1e-3, warmup_steps=1),
        il=ILConfig(iterations=2, batch_size=4),
        lfo=LfOConfig(iterations=2, episodes_per_iteration=2, updates_per_iteration=2, batch_size=4),
        eval=EvalConfig(episodes=2)),
}
# Meta-World ML45 on a 2-core CPU: the small preset with 10x its DT updates (the scaling study's
# choice), 4x its meta-IL updates (ML45 validation: 0.22 after 50, 0.66 after 200) and a gentler
# meta-LfO (100 episodes, 400 updates at lr 1e-4, the reward rule as in the small preset:
# validation no-FT 0.14 -> 0.14, where the small preset's first 40 updates cut drawer-close's greedy
# return 415 -> 72); README, "Meta-World ML45 on a CPU"; about 45 minutes of pre-training on one core
TRAINING_PRESETS["ml45-cpu"] = TRAINING_PRESETS["small"].replace(
    offline={"pretrain_iterations": 400}, il={"iterations": 200},
    lfo={"iterations": 10, "updates_per_iteration": 40, "lr": 1e-4})


def get_training_preset(name: str) -> PipelineConfig:
    """A training preset by name: ``paper``, ``small`` (2-core CPU), ``ml45-cpu`` (Meta-World ML45
    on a 2-core CPU) or ``tiny`` (seconds, tests)."""
    if name not in TRAINING_PRESETS:
        raise ValueError(f"unknown training preset {name!r}; available: {', '.join(TRAINING_PRESETS)}")
    return TRAINING_PRESETS[name]
