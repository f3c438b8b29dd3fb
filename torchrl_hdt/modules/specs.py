"""Module specs: small dataclasses that name a backbone, its adapters and its hypernetwork.

They are plain dataclasses (the library runs without Hydra) shaped like TorchRL's Hydra configs
(``torchrl/trainers/algorithms/configs``): each carries a ``_target_`` naming the function that
builds it, called with the spec's other fields and the build's arguments, so
``hydra.utils.instantiate(spec, **arguments)`` and ``spec.build(**arguments)`` give the same
thing, and a YAML file can swap a backbone the way it configures any TorchRL model:

* ``BackboneSpec(...).build(obs_dim, act_dim)``: the backbone;
* ``AdapterSpec(...).build(backbone)``: adapters injected into its blocks (none for ``"none"``);
* ``HyperNetworkSpec(...).build(obs_dim, backbone, adapter)``: the hypernetwork;
* ``HDTSpec(...).build(obs_dim, act_dim)``: the whole model, ``(backbone, hypernetwork or None)``.

Swapping the backbone: register a factory ``(obs_dim, act_dim, **sizes) -> nn.Module`` with
:func:`register_backbone` and name it in ``BackboneSpec.name`` (``"torchrl_gpt2"``, TorchRL's GPT2
``DecisionTransformer``, is registered: :mod:`torchrl_hdt.modules.gpt2_backbone`), or point
``_target_`` at your own builder. The adapter and hypernetwork machinery only relies on this contract:

* ``hidden_dim`` and ``n_layers`` attributes, and ``blocks``: an iterable of modules with an
  ``adapter`` and an ``ia3`` slot that the block uses when set;
* ``forward(observation, action, return_to_go, timestep, mask=None, adapter=None, ia3=None,
  prompt=None) -> action predictions`` (see :class:`~torchrl_hdt.modules.DecisionTransformer`);
* a ``normalizer`` (:class:`~torchrl_hdt.modules.StateNormalizer`).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Mapping

from torch import nn

__all__ = ["BackboneSpec", "AdapterSpec", "HyperNetworkSpec", "HDTSpec", "register_backbone",
           "build_backbone", "build_adapters", "build_hypernetwork", "build_hdt", "available_backbones"]

_BACKBONES: dict[str, Callable[..., nn.Module]] = {}


def register_backbone(name: str, factory: Callable[..., nn.Module]) -> None:
    """Makes ``BackboneSpec(name=name, ...)`` build ``factory(obs_dim, act_dim, **sizes)``."""
    _BACKBONES[name] = factory


def available_backbones() -> list[str]:
    return sorted(_BACKBONES)


def build_backbone(name: str = "decision_transformer", obs_dim: int | None = None,
                   act_dim: int | None = None, **sizes) -> nn.Module:
    """Builds a registered backbone (the ``_target_`` of :class:`BackboneSpec`)."""
    if name not in _BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; registered: {', '.join(available_backbones())}")
    if obs_dim is None or act_dim is None:
        raise ValueError("obs_dim and act_dim are required to build a backbone")
    return _BACKBONES[name](obs_dim=obs_dim, act_dim=act_dim, **sizes)


def build_adapters(backbone: nn.Module, kind: str = "adapter", bottleneck: int = 16, **kwargs) -> list[nn.Module]:
    """Injects ``kind`` adapters into every block of ``backbone`` (the ``_target_`` of
    :class:`AdapterSpec`; ``kwargs`` go to :func:`~torchrl_hdt.modules.inject_adapters`); ``"none"``
    injects nothing."""
    from torchrl_hdt.modules.adapters import inject_adapters

    return [] if kind == "none" else inject_adapters(backbone, kind, bottleneck, **kwargs)


def build_hypernetwork(obs_dim: int, backbone: nn.Module, adapter: "AdapterSpec | Mapping",
                       embed_dim: int = 128, z_dim: int = 128, kernel_size: int = 3,
                       max_timestep: int | None = None) -> nn.Module:
    """Builds the hypernetwork that writes ``adapter``-kind weights for every block of ``backbone``
    (timesteps scaled by ``max_timestep``, default: the backbone's)."""
    from torchrl_hdt.modules.hypernetwork import HyperNetwork

    adapter = _as_spec(AdapterSpec, adapter)
    max_timestep = getattr(backbone, "max_timestep", 1000) if max_timestep is None else max_timestep
    return HyperNetwork(obs_dim, backbone.hidden_dim, backbone.n_layers, adapter.bottleneck,
                        kind=adapter.kind, embed_dim=embed_dim, z_dim=z_dim,
                        kernel_size=kernel_size, max_timestep=max_timestep)


def build_hdt(backbone: "BackboneSpec | Mapping", adapter: "AdapterSpec | Mapping",
              hypernet: "HyperNetworkSpec | Mapping | None", finetune: str = "adapter", name: str = "", *,
              obs_dim: int, act_dim: int) -> tuple[nn.Module, nn.Module | None]:
    """``(backbone, hypernetwork or None)`` of a whole model (the ``_target_`` of :class:`HDTSpec`;
    the parts may be specs or their fields, as Hydra passes them; ``name`` is a label)."""
    spec = HDTSpec(backbone, adapter, hypernet, finetune, name)
    model = spec.backbone.build(obs_dim, act_dim)
    return model, None if spec.hypernet is None else spec.hypernet.build(obs_dim, model, spec.adapter)


def _as_spec(cls, value):
    """``value`` as a ``cls`` spec: a spec, ``None``, or a mapping of its fields (a dict, or an
    OmegaConf config as Hydra passes it)."""
    if value is None or isinstance(value, cls):
        return value
    if type(value).__module__.startswith("omegaconf"):
        from omegaconf import OmegaConf

        value = OmegaConf.to_container(value, resolve=True)
    if not isinstance(value, Mapping):
        raise ValueError(f"{cls.__name__} expected a spec or a mapping of its fields, got {value!r}")
    known = [f.name for f in fields(cls)]
    unknown = [k for k in value if k not in known]
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field {unknown[0]!r}; available: {', '.join(known)}")
    return cls(**value)


def _locate(path: str, owner: str) -> Callable:
    module, _, attr = str(path).rpartition(".")
    try:
        target = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError, ValueError) as e:
        raise ValueError(f"{owner}._target_ {path!r} cannot be imported ({type(e).__name__}: {e})") from None
    if not callable(target):
        raise ValueError(f"{owner}._target_ {path!r} is not callable")
    return target


def _at_least(spec, bound: int, *names: str) -> None:
    for name in names:
        value = getattr(spec, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < bound:
            raise ValueError(f"{type(spec).__name__}.{name} must be an integer >= {bound}, got {value!r}")


class _Spec:
    """``build(**arguments)`` calls ``_target_`` with the spec's fields (those not starting with
    ``_``) and ``arguments``, as ``hydra.utils.instantiate`` does."""

    def _call_target(self, **arguments) -> Any:
        target = _locate(self._target_, type(self).__name__)
        return target(**{f.name: getattr(self, f.name) for f in fields(self) if not f.name.startswith("_")},
                      **arguments)

    @classmethod
    def from_dict(cls, values: Mapping):
        """A spec from a mapping of its fields (nested specs too), e.g. a YAML node."""
        return _as_spec(cls, values)


@dataclass
class BackboneSpec(_Spec):
    """Names a backbone and its sizes: embedding, blocks, heads, context K, max episode length.

    Examples:
        >>> spec = BackboneSpec(embed_dim=128, n_layers=3, n_heads=1)
        >>> dt = spec.build(obs_dim=39, act_dim=4)
        >>> dt.n_layers, dt.hidden_dim
        (3, 128)
        >>> BackboneSpec(_target_="torchrl_hdt.nowhere.build").build(39, 4)
        Traceback (most recent call last):
        ...
        ValueError: BackboneSpec._target_ 'torchrl_hdt.nowhere.build' cannot be imported (ModuleNotFoundError: No module named 'torchrl_hdt.nowhere')
    """

    name: str = "decision_transformer"
    embed_dim: int = 128
    n_layers: int = 3
    n_heads: int = 1
    context: int = 20
    max_timestep: int = 1000
    dropout: float = 0.1
    prompt_length: int = 0
    _target_: str = "torchrl_hdt.modules.specs.build_backbone"

    def __post_init__(self):
        _at_least(self, 1, "embed_dim", "n_layers", "n_heads", "context", "max_timestep")
        _at_least(self, 0, "prompt_length")
        if self.embed_dim % self.n_heads:
            raise ValueError(f"BackboneSpec.embed_dim ({self.embed_dim}) must be a multiple of n_heads ({self.n_heads})")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"BackboneSpec.dropout must be in [0, 1), got {self.dropout}")

    def build(self, obs_dim: int, act_dim: int) -> nn.Module:
        return self._call_target(obs_dim=obs_dim, act_dim=act_dim)


@dataclass
class AdapterSpec(_Spec):
    """What is fine-tuned inside the blocks: ``kind`` is ``"adapter"`` (HDT), ``"ia3"``
    (HDT-IA3) or ``"none"`` (DT, PDT); ``bottleneck`` is the adapter's ``d_h``."""

    kind: str = "adapter"
    bottleneck: int = 16
    _target_: str = "torchrl_hdt.modules.specs.build_adapters"

    def __post_init__(self):
        if self.kind not in ("adapter", "ia3", "none"):
            raise ValueError(f"adapter kind must be 'adapter', 'ia3' or 'none', got {self.kind!r}")
        _at_least(self, 1, "bottleneck")

    def build(self, backbone: nn.Module, **kwargs) -> list[nn.Module]:
        """Injects the adapters into ``backbone``'s blocks; returns them."""
        return self._call_target(backbone=backbone, **kwargs)


@dataclass
class HyperNetworkSpec(_Spec):
    """Sizes of the hypernetwork (see :class:`~torchrl_hdt.modules.HyperNetwork`); ``_recursive_``
    is False: Hydra hands the ``adapter`` argument to :func:`build_hypernetwork` unbuilt."""

    embed_dim: int = 128
    z_dim: int = 128
    kernel_size: int = 3
    _target_: str = "torchrl_hdt.modules.specs.build_hypernetwork"
    _recursive_: bool = False

    def __post_init__(self):
        _at_least(self, 1, "embed_dim", "z_dim", "kernel_size")

    def build(self, obs_dim: int, backbone: nn.Module, adapter: AdapterSpec) -> nn.Module:
        return self._call_target(obs_dim=obs_dim, backbone=backbone, adapter=adapter)


@dataclass
class HDTSpec(_Spec):
    """A whole model of the paper's tables: backbone + what is fine-tuned + hypernetwork.

    ``finetune`` says which parameters adaptation updates: ``"adapter"`` (HDT, HDT-IA3, HDT-Rand),
    ``"prompt"`` (PDT prompt-tuning) or ``"full"`` (DT fine-tuning). ``name`` is a label (directory
    names, tables). ``_recursive_`` is False: Hydra hands the parts to :func:`build_hdt` unbuilt.

    Examples:
        >>> spec = HDTSpec(BackboneSpec(embed_dim=32, n_layers=2), AdapterSpec("adapter", 4),
        ...                HyperNetworkSpec(embed_dim=8, z_dim=8))
        >>> backbone, hypernet = spec.build(obs_dim=6, act_dim=2)
        >>> type(backbone).__name__, type(hypernet).__name__
        ('DecisionTransformer', 'HyperNetwork')
    """

    backbone: BackboneSpec = field(default_factory=BackboneSpec)
    adapter: AdapterSpec = field(default_factory=AdapterSpec)
    hypernet: HyperNetworkSpec | None = field(default_factory=HyperNetworkSpec)
    finetune: str = "adapter"
    name: str = ""
    _target_: str = "torchrl_hdt.modules.specs.build_hdt"
    _recursive_: bool = False

    def build(self, obs_dim: int, act_dim: int) -> tuple[nn.Module, nn.Module | None]:
        """``(backbone, hypernetwork or None)``."""
        return self._call_target(obs_dim=obs_dim, act_dim=act_dim)

    def __post_init__(self):
        self.backbone = _as_spec(BackboneSpec, self.backbone)
        self.adapter = _as_spec(AdapterSpec, self.adapter)
        self.hypernet = _as_spec(HyperNetworkSpec, self.hypernet)
        if self.finetune not in ("adapter", "prompt", "full"):
            raise ValueError(f"finetune must be 'adapter', 'prompt' or 'full', got {self.finetune!r}")
        if self.finetune == "prompt" and self.backbone.prompt_length <= 0:
            raise ValueError("prompt-tuning needs backbone.prompt_length > 0")
        if self.hypernet is not None and self.adapter.kind == "none":
            raise ValueError("a hypernetwork needs adapter kind 'adapter' or 'ia3'")


def _decision_transformer(obs_dim: int, act_dim: int, **sizes) -> nn.Module:
    from torchrl_hdt.modules.decision_transformer import DecisionTransformer

    return DecisionTransformer(obs_dim, act_dim, **sizes)


def _torchrl_gpt2(obs_dim: int, act_dim: int, **sizes) -> nn.Module:
    from torchrl_hdt.modules.gpt2_backbone import GPT2Backbone

    return GPT2Backbone(obs_dim, act_dim, **sizes)


register_backbone("decision_transformer", _decision_transformer)
register_backbone("torchrl_gpt2", _torchrl_gpt2)
