"""The offline-RL baselines' settings: one preset per algorithm, d3rlpy's defaults.

The paper's appendix runs BC, TD3+BC, CQL and IQL with d3rlpy; its defaults are two hidden layers
of 256 units for every network, batches of 256 transitions, γ = 0.99, τ = 0.005, and these
learning rates and loss settings. How long each trains comes from the pipeline preset
(:mod:`torchrl_hdt.train.config`): ``offline.pretrain_iterations`` offline iterations and
``il.iterations`` meta-IL updates and ``lfo.iterations`` x ``lfo.episodes_per_iteration`` online
episodes with ``lfo.updates_per_iteration`` updates after each iteration, as HDT gets;
:attr:`BaselineSpec.updates_per_iteration` sets the updates of an offline iteration.

Examples:
    >>> spec = get_baseline_preset("iql")
    >>> spec.algorithm, spec.hidden, spec.loss_kwargs["expectile"], spec.online
    ('iql', (256, 256), 0.7, True)
    >>> get_baseline_preset("td3bc").online  # the appendix runs TD3+BC offline only
    False
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from torchrl_hdt.baselines.networks import ACTORS

__all__ = ["ALGORITHMS", "BaselineSpec", "BASELINE_PRESETS", "get_baseline_preset"]

#: the algorithms, and whether the paper's appendix fine-tunes them online (meta-LfO): BC and
#: TD3+BC have no meta-LfO entry there ("-"), CQL and IQL are "trained in an online manner"
ALGORITHMS = {"bc": False, "td3bc": False, "cql": True, "iql": True}


@dataclass(frozen=True)
class BaselineSpec:
    """One baseline's networks and optimisation.

    Args:
        algorithm: ``"bc"`` (action MSE), ``"td3bc"``, ``"cql"`` or ``"iql"`` (TorchRL's
            ``TD3BCLoss``, ``CQLLoss``, ``IQLLoss``).
        hidden: hidden layer sizes of every network (actor, Q-values, state value).
        batch_size: transitions per update.
        updates_per_iteration: gradient updates per offline iteration.
        actor_lr, critic_lr: Adam learning rates of the actor and of everything else (critics,
            CQL's entropy coefficient).
        gamma: discount.
        tau: soft target-update rate (TD3+BC, CQL, IQL's Q targets).
        loss_kwargs: keyword arguments of the TorchRL loss.
        actor: the actor's distribution (:data:`~torchrl_hdt.baselines.networks.ACTORS`):
            ``"deterministic"`` (BC, TD3+BC), ``"tanh-normal"`` (CQL, SAC's) or ``"normal"``
            (IQL's own: a ``tanh`` mean and a state-independent scale, no squashing).
        bc_warmup: CQL only: the first ``bc_warmup`` updates train the actor on TorchRL's
            ``loss_actor_bc`` (the data actions' log-likelihood, the warm-up of TorchRL's CQL
            recipe) instead of ``loss_actor`` (through Q); 0, d3rlpy's CQL, has none.
    """

    algorithm: str
    hidden: tuple = (256, 256)
    batch_size: int = 256
    updates_per_iteration: int = 100
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    loss_kwargs: dict = field(default_factory=dict, hash=False)
    actor: str = "deterministic"
    bc_warmup: int = 0

    def __post_init__(self):
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise ValueError(f"hidden must be positive layer sizes, got {self.hidden}")
        if self.actor not in ACTORS:
            raise ValueError(f"actor must be one of {', '.join(ACTORS)}, got {self.actor!r}")
        if self.algorithm in ("cql", "iql") and self.actor == "deterministic":
            raise ValueError(f"{self.algorithm} needs a probabilistic actor (tanh-normal or normal)")
        if self.bc_warmup < 0 or (self.bc_warmup and self.algorithm != "cql"):
            raise ValueError(f"bc_warmup is CQL's actor warm-up (>= 0 updates), got {self.bc_warmup} for {self.algorithm}")
        if self.batch_size < 1 or self.updates_per_iteration < 1:
            raise ValueError("batch_size and updates_per_iteration must be >= 1")
        if not (self.actor_lr > 0 and self.critic_lr > 0 and 0 <= self.gamma <= 1 and 0 < self.tau <= 1):
            raise ValueError("learning rates must be > 0, gamma in [0, 1] and tau in (0, 1]")

    @property
    def online(self) -> bool:
        """Whether the method has a meta-LfO (online fine-tuning) row."""
        return ALGORITHMS[self.algorithm]


BASELINE_PRESETS: dict[str, BaselineSpec] = {
    "bc": BaselineSpec("bc", actor_lr=1e-3),
    "td3bc": BaselineSpec("td3bc", loss_kwargs={"alpha": 2.5, "policy_noise": 0.2, "noise_clip": 0.5}),
    "cql": BaselineSpec("cql", actor_lr=1e-4, loss_kwargs={"min_q_weight": 5.0, "num_random": 10}, actor="tanh-normal"),
    "iql": BaselineSpec("iql", loss_kwargs={"expectile": 0.7, "temperature": 3.0}, actor="normal"),
}
#: a named variant outside the paper's d3rlpy settings: CQL whose actor first clones the data's
#: actions for 1,000 updates (TorchRL's CQL recipe's warm-up; a quarter of the ``small`` preset's 4,000)
BASELINE_PRESETS["cql-bc"] = replace(BASELINE_PRESETS["cql"], bc_warmup=1000)


def get_baseline_preset(name: str) -> BaselineSpec:
    if name not in BASELINE_PRESETS:
        raise ValueError(f"unknown baseline preset {name!r}; available: {', '.join(BASELINE_PRESETS)}")
    return BASELINE_PRESETS[name]
