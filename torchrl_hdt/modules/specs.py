"""Module specs: small dataclasses that name a backbone, its adapters and its hypernetwork.

They are plain dataclasses (the library runs without Hydra) shaped like TorchRL's Hydra configs
(``torchrl/trainers/algorithms/configs``): each carries a ``_target_`` naming the function that
builds it, so ``hydra.utils.instantiate(BackboneSpec(...), obs_dim=39, act_dim=4)`` and
``BackboneSpec(...).build(39, 4)`` give the same module, and a YAML file can swap a backbone the way
it configures any TorchRL model.

Swapping the backbone: register a factory ``(obs_dim, act_dim, **sizes) -> nn.Module`` with
:func:`register_backbone`. The adapter and hypernetwork machinery only relies on this contract:

* ``hidden_dim`` and ``n_layers`` attributes, and ``blocks``: an iterable of modules with an
  ``adapter`` and an ``ia3`` slot that the block uses when set;
* ``forward(observation, action, return_to_go, timestep, mask=None, adapter=None, ia3=None,
  prompt=None) -> action predictions`` (see :class:`~torchrl_hdt.modules.DecisionTransformer`);
* a ``normalizer`` (:class:`~torchrl_hdt.modules.StateNormalizer`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from torch import nn

__all__ = ["BackboneSpec", "AdapterSpec", "HyperNetworkSpec", "HDTSpec", "register_backbone",
           "build_backbone", "build_hypernetwork", "available_backbones"]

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


def build_hypernetwork(obs_dim: int, backbone: nn.Module, adapter: "AdapterSpec",
                       embed_dim: int = 128, z_dim: int = 128, kernel_size: int = 3,
                       max_timestep: int = 1000) -> nn.Module:
    """Builds the hypernetwork that writes ``adapter``-kind weights for every block of ``backbone``."""
    from torchrl_hdt.modules.hypernetwork import HyperNetwork

    return HyperNetwork(obs_dim, backbone.hidden_dim, backbone.n_layers, adapter.bottleneck,
                        kind=adapter.kind, embed_dim=embed_dim, z_dim=z_dim,
                        kernel_size=kernel_size, max_timestep=max_timestep)


@dataclass
class BackboneSpec:
    """Names a backbone and its sizes: embedding, blocks, heads, context K, max episode length.

    Examples:
        >>> spec = BackboneSpec(embed_dim=128, n_layers=3, n_heads=1)
        >>> dt = spec.build(obs_dim=39, act_dim=4)
        >>> dt.n_layers, dt.hidden_dim
        (3, 128)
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

    def build(self, obs_dim: int, act_dim: int) -> nn.Module:
        sizes = {k: v for k, v in self.__dict__.items() if k not in ("name", "_target_")}
        return build_backbone(self.name, obs_dim=obs_dim, act_dim=act_dim, **sizes)


@dataclass
class AdapterSpec:
    """What is fine-tuned inside the blocks: ``kind`` is ``"adapter"`` (HDT), ``"ia3"``
    (HDT-IA3) or ``"none"`` (DT, PDT); ``bottleneck`` is the adapter's ``d_h``."""

    kind: str = "adapter"
    bottleneck: int = 16

    def __post_init__(self):
        if self.kind not in ("adapter", "ia3", "none"):
            raise ValueError(f"adapter kind must be 'adapter', 'ia3' or 'none', got {self.kind!r}")


@dataclass
class HyperNetworkSpec:
    """Sizes of the hypernetwork (see :class:`~torchrl_hdt.modules.HyperNetwork`)."""

    embed_dim: int = 128
    z_dim: int = 128
    kernel_size: int = 3

    def build(self, obs_dim: int, backbone: nn.Module, adapter: AdapterSpec) -> nn.Module:
        return build_hypernetwork(obs_dim, backbone, adapter, self.embed_dim, self.z_dim,
                                  self.kernel_size, getattr(backbone, "max_timestep", 1000))


@dataclass
class HDTSpec:
    """A whole model of the paper's tables: backbone + what is fine-tuned + hypernetwork.

    ``finetune`` says which parameters adaptation updates: ``"adapter"`` (HDT, HDT-IA3, HDT-Rand),
    ``"prompt"`` (PDT prompt-tuning) or ``"full"`` (DT fine-tuning).
    """

    backbone: BackboneSpec = field(default_factory=BackboneSpec)
    adapter: AdapterSpec = field(default_factory=AdapterSpec)
    hypernet: HyperNetworkSpec | None = field(default_factory=HyperNetworkSpec)
    finetune: str = "adapter"

    def __post_init__(self):
        if self.finetune not in ("adapter", "prompt", "full"):
            raise ValueError(f"finetune must be 'adapter', 'prompt' or 'full', got {self.finetune!r}")
        if self.finetune == "prompt" and self.backbone.prompt_length <= 0:
            raise ValueError("prompt-tuning needs backbone.prompt_length > 0")
        if self.hypernet is not None and self.adapter.kind == "none":
            raise ValueError("a hypernetwork needs adapter kind 'adapter' or 'ia3'")


def _decision_transformer(obs_dim: int, act_dim: int, **sizes) -> nn.Module:
    from torchrl_hdt.modules.decision_transformer import DecisionTransformer

    return DecisionTransformer(obs_dim, act_dim, **sizes)


register_backbone("decision_transformer", _decision_transformer)
