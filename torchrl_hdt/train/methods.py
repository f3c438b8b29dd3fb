"""The methods of the paper's comparison, each a model preset per scale and an adapter init.

At one scale every method has the same backbone size (the small scale: 128/3/1, ``hdt-small``),
so their rows compare like with like; HDT and HDT-Rand share one model, and every method but PDT
shares one pre-trained DT (same backbone spec and settings: the offline checkpoints are keyed by
what made them, see :func:`~torchrl_hdt.train.pipeline.offline_keys`).

The offline-RL baselines of the paper's appendix (BC, TD3+BC, CQL, IQL: :data:`BASELINES`, not
run by default) and SiMPL (the main text's skill-based meta-RL baseline, meta-LfO only) are
methods of other ``kind`` s: their offline stages and adaptation are :mod:`torchrl_hdt.baselines`'
(one preset per algorithm at every scale, d3rlpy's defaults, SiMPL's; the scale's pipeline preset
sets how long they train and the online budget).

Examples:
    >>> get_method("hdt-rand").model("small"), get_method("hdt-rand").init
    ('hdt-small', 'random')
    >>> get_method("iql").kind, get_method("iql").model("small")
    ('baseline', 'iql')
    >>> get_method("bc").adapts, get_method("simpl").adapts
    (('meta-il',), ('meta-lfo',))
    >>> get_method("pdt").model("paper")
    'pdt'
    >>> get_method("hdt").selects_episodes, get_method("iql").selects_episodes
    (True, False)
"""
from __future__ import annotations

from dataclasses import dataclass, field

from torchrl_hdt.baselines.specs import ALGORITHMS

__all__ = ["Method", "METHODS", "ONLINE_RL_RULE", "ABLATIONS", "BASELINES", "KINDS", "SCALES", "get_method"]

#: reproduction scales: the training preset of the same name, and the model size column below
SCALES = ("tiny", "small", "ml45-cpu", "paper")
#: how a method is trained and adapted: "dt" (a DT-based model: torchrl_hdt.train.pipeline.run_offline
#: and torchrl_hdt.train.adapt), "baseline" (an offline-RL agent: torchrl_hdt.baselines) or "simpl"
#: (SiMPL: torchrl_hdt.baselines.simpl)
KINDS = ("dt", "baseline", "simpl")
ADAPTATIONS = ("meta-il", "meta-lfo")
#: the "meta-LfO rule" of the rows of methods that select no episodes (:attr:`Method.selects_episodes`)
ONLINE_RL_RULE = "online RL"


@dataclass(frozen=True)
class Method:
    """A row of the comparison.

    Args:
        name: registry name (``--methods``).
        label: the row label of the tables.
        models: model preset per scale size (``"small"`` serves ``tiny`` too): a
            :data:`~torchrl_hdt.presets.MODEL_PRESETS` name, or for baselines a
            :data:`~torchrl_hdt.baselines.specs.BASELINE_PRESETS` one.
        init: adapter initialisation, ``"hypernet"`` or ``"random"``.
        settings: pipeline settings this row changes (``PipelineConfig.replace`` arguments), e.g.
            the ablation that pre-trains on 10 training tasks (``{"data": {"offline_tasks": 10}}``).
        kind: one of :data:`KINDS`.
        adapts: the adaptation settings the method has (the paper runs BC and TD3+BC offline
            only, SiMPL in meta-LfO only).
    """

    name: str
    label: str
    models: dict = field(hash=False)
    init: str = "hypernet"
    settings: dict = field(default_factory=dict, hash=False)
    kind: str = "dt"
    adapts: tuple = ADAPTATIONS

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if not self.adapts or not set(self.adapts) <= set(ADAPTATIONS):
            raise ValueError(f"adapts must be some of {ADAPTATIONS}, got {self.adapts!r}")

    @property
    def selects_episodes(self) -> bool:
        """Whether its meta-LfO learns from the episodes a named rule selects (the DT-based methods,
        :data:`~torchrl_hdt.train.selection.LFO_RULES`); the baselines' online RL updates on every
        transition it collected (a rule sets only how many of their episodes run greedily)."""
        return self.kind == "dt"

    def model(self, scale: str) -> str:
        if scale not in SCALES:
            raise ValueError(f"unknown scale {scale!r}; available: {', '.join(SCALES)}")
        return self.models["paper" if scale == "paper" else "small"]


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("hdt", "HDT", {"small": "hdt-small", "paper": "hdt"}),
    Method("hdt-rand", "HDT-Rand", {"small": "hdt-small", "paper": "hdt"}, init="random"),
    Method("hdt-ia3", "HDT-IA3", {"small": "hdt-ia3-small", "paper": "hdt-ia3"}),
    Method("pdt", "PDT (prompt-tuning)", {"small": "pdt-small", "paper": "pdt"}),
    Method("dt", "DT (full fine-tuning)", {"small": "dt-small", "paper": "dt"}),
)}
#: the paper's ablation rows (Table 4): fewer training tasks, DT size and adapter hidden size; not
#: run by default (``--methods hdt-train-10 hdt-medium hdt-hidden-8 ...``). The medium DT is
#: 128/6/4 at both scales.
ABLATIONS: dict[str, Method] = {m.name: m for m in (
    Method("hdt-train-10", "HDT, 10 training tasks", {"small": "hdt-small", "paper": "hdt"},
           settings={"data": {"offline_tasks": 10}}),
    Method("hdt-medium", "HDT, DT medium", {"small": "hdt-medium", "paper": "hdt-medium"}),
    *(Method(f"hdt-hidden-{h}", f"HDT, adapter hidden {h}",
             {"small": f"hdt-small-hidden-{h}", "paper": f"hdt-hidden-{h}"}) for h in (8, 4, 2)),
)}


#: the offline-RL baselines of the paper's appendix (``--methods bc td3bc cql iql``; meta-LfO
#: for CQL and IQL only, as there; ``cql-bc``: CQL with its actor's behaviour-cloning warm-up) and SiMPL (``--methods simpl``; meta-LfO only, as the paper)
BASELINES: dict[str, Method] = {m.name: m for m in (
    *(Method(name, label, {"small": name, "paper": name}, kind="baseline",
             adapts=ADAPTATIONS if ALGORITHMS[name] else ("meta-il",))
      for name, label in (("bc", "BC"), ("td3bc", "TD3+BC"), ("cql", "CQL"), ("iql", "IQL"))),
    Method("cql-bc", "CQL, BC warm-up", {"small": "cql-bc", "paper": "cql-bc"}, kind="baseline"),
    Method("simpl", "SiMPL", {"small": "simpl", "paper": "simpl"}, kind="simpl", adapts=("meta-lfo",)))}


def get_method(name: str) -> Method:
    known = METHODS | ABLATIONS | BASELINES
    if name not in known:
        raise ValueError(f"unknown method {name!r}; available: {', '.join(known)}")
    return known[name]
