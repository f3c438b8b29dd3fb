import pytest
import torch
from torch import nn

from torchrl_hdt.modules import (AdapterSpec, BackboneSpec, HDTSpec, HyperNetworkSpec,
                                 DecisionTransformerBlock, inject_adapters, make_hdt_actor,
                                 register_backbone, StateNormalizer)
from torchrl_hdt.presets import MODEL_PRESETS
from conftest import make_demo, make_window


class TinyBackbone(nn.Module):
    """A different backbone: an MLP over each step plus the standard blocks' adapter slots."""

    def __init__(self, obs_dim, act_dim, embed_dim=16, n_layers=2, **_):
        super().__init__()
        self.hidden_dim, self.n_layers = embed_dim, n_layers
        self.normalizer = StateNormalizer(obs_dim)
        self.inp = nn.Linear(obs_dim + 1, embed_dim)
        self.blocks = nn.ModuleList(DecisionTransformerBlock(embed_dim, 1, 0.0) for _ in range(n_layers))
        self.out = nn.Linear(embed_dim, act_dim)

    def forward(self, observation, action, return_to_go, timestep, mask=None, adapter=None, ia3=None, prompt=None):
        obs, rtg = self.normalizer(observation, return_to_go)
        x = self.inp(torch.cat([obs, rtg], -1))
        for l, block in enumerate(self.blocks):
            w = None if adapter is None else {k: v[:, l] for k, v in adapter.items()}
            x = block(x, None, adapter=w)
        return torch.tanh(self.out(x))


def test_swap_backbone_through_spec():
    register_backbone("tiny", TinyBackbone)
    spec = HDTSpec(BackboneSpec(name="tiny", embed_dim=16, n_layers=2), AdapterSpec("adapter", 4),
                   HyperNetworkSpec(embed_dim=8, z_dim=8))
    backbone = spec.backbone.build(6, 2)
    assert isinstance(backbone, TinyBackbone)
    hypernet = spec.hypernet.build(6, backbone, spec.adapter)
    td = make_window(3)
    td["demo"] = make_demo(3)
    out = make_hdt_actor(backbone, hypernet)(td)
    assert out["action_pred"].shape == (3, 20, 2)
    assert out["adapter", "down"].shape == (3, 2, 16, 4)
    assert len(inject_adapters(backbone, "adapter", 4)) == 2


def test_unknown_backbone_and_bad_specs():
    with pytest.raises(ValueError, match="unknown backbone"):
        BackboneSpec(name="gpt5").build(6, 2)
    with pytest.raises(ValueError):
        AdapterSpec(kind="lora")
    with pytest.raises(ValueError):
        HDTSpec(BackboneSpec(), AdapterSpec("none"), None, finetune="prompt")


@pytest.mark.parametrize("build, match", [
    (lambda: BackboneSpec(embed_dim=0), r"BackboneSpec.embed_dim must be an integer >= 1, got 0"),
    (lambda: BackboneSpec(n_layers=2.5), r"BackboneSpec.n_layers must be an integer >= 1, got 2.5"),
    (lambda: BackboneSpec(embed_dim=128, n_heads=3), r"embed_dim \(128\) must be a multiple of n_heads \(3\)"),
    (lambda: BackboneSpec(dropout=1.0), r"BackboneSpec.dropout must be in \[0, 1\), got 1.0"),
    (lambda: BackboneSpec(dropout=float("nan")), r"dropout must be in \[0, 1\), got nan"),
    (lambda: BackboneSpec(prompt_length=-1), r"prompt_length must be an integer >= 0"),
    (lambda: AdapterSpec(bottleneck=0), r"AdapterSpec.bottleneck must be an integer >= 1"),
    (lambda: HyperNetworkSpec(kernel_size=0), r"HyperNetworkSpec.kernel_size must be an integer >= 1"),
    (lambda: HDTSpec.from_dict({"backbone": {"n_heads": 0}}), r"BackboneSpec.n_heads must be an integer >= 1"),
])
def test_bad_sizes_are_refused_when_the_spec_is_made_naming_the_field(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_spec_has_hydra_target():
    spec = BackboneSpec()
    assert spec._target_ == "torchrl_hdt.modules.specs.build_backbone"
    from torchrl_hdt.modules.specs import build_backbone
    kwargs = {k: v for k, v in spec.__dict__.items() if k != "_target_"}
    dt = build_backbone(obs_dim=6, act_dim=2, **kwargs)  # what hydra.utils.instantiate would call
    assert dt.n_layers == spec.n_layers


def test_hydra_instantiates_a_spec_from_yaml():
    pytest.importorskip("hydra")
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    register_backbone("tiny", TinyBackbone)
    yaml = OmegaConf.to_yaml(OmegaConf.structured(BackboneSpec(embed_dim=32)))
    swapped = OmegaConf.create(yaml.replace("name: decision_transformer", "name: tiny"))
    assert type(instantiate(OmegaConf.create(yaml), obs_dim=6, act_dim=2)).__name__ == "DecisionTransformer"
    backbone = instantiate(swapped, obs_dim=6, act_dim=2)
    assert isinstance(backbone, TinyBackbone) and backbone.hidden_dim == 32


def _same_modules(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return type(a) is type(b) and sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("name", list(MODEL_PRESETS))
def test_instantiate_builds_every_model_preset_as_build_does(name):
    pytest.importorskip("hydra")
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    spec = MODEL_PRESETS[name]
    built = []
    for make in (lambda: spec.build(6, 2), lambda: instantiate(spec, obs_dim=6, act_dim=2),
                 lambda: instantiate(OmegaConf.create(OmegaConf.to_yaml(OmegaConf.structured(spec))),
                                     obs_dim=6, act_dim=2)):  # through YAML text too
        torch.manual_seed(0)
        built.append(make())
    for backbone, hypernet in built[1:]:
        assert _same_modules(backbone, built[0][0])
        assert (hypernet is None) == (spec.hypernet is None)
        assert hypernet is None or _same_modules(hypernet, built[0][1])
    assert HDTSpec.from_dict(OmegaConf.to_container(OmegaConf.structured(spec))) == spec


def test_instantiate_builds_each_part():
    pytest.importorskip("hydra")
    from hydra.utils import instantiate

    backbone = instantiate(BackboneSpec(embed_dim=16, n_layers=2, n_heads=2), obs_dim=6, act_dim=2)
    assert (backbone.hidden_dim, backbone.n_layers) == (16, 2)
    hypernet = instantiate(HyperNetworkSpec(embed_dim=8, z_dim=8), obs_dim=6, backbone=backbone,
                           adapter=AdapterSpec("ia3"))
    assert hypernet.kind == "ia3" and hypernet.n_layers == 2
    modules = instantiate(AdapterSpec("adapter", 4), backbone=backbone)
    assert len(modules) == 2 and all(block.adapter is m for block, m in zip(backbone.blocks, modules))
    assert instantiate(AdapterSpec("none"), backbone=backbone) == []


def test_build_honours_the_target():
    calls = []

    def mine(obs_dim, act_dim, **fields):
        calls.append((obs_dim, act_dim, fields["name"], fields["embed_dim"]))
        return TinyBackbone(obs_dim, act_dim, **fields)

    import sys
    sys.modules[__name__].mine = mine  # importable as tests' module attribute
    spec = BackboneSpec(embed_dim=16, n_layers=2, _target_=f"{__name__}.mine")
    assert isinstance(spec.build(6, 2), TinyBackbone) and calls == [(6, 2, "decision_transformer", 16)]
    model, hypernet = HDTSpec(spec, AdapterSpec("adapter", 4), HyperNetworkSpec(embed_dim=8, z_dim=8)).build(6, 2)
    assert isinstance(model, TinyBackbone) and hypernet.n_layers == 2 and len(calls) == 2


@pytest.mark.parametrize("spec, build", [
    (BackboneSpec(_target_="torchrl_hdt.nowhere.build"), lambda s: s.build(6, 2)),
    (BackboneSpec(_target_="torchrl_hdt.modules.specs.no_such_builder"), lambda s: s.build(6, 2)),
    (AdapterSpec(_target_="nowhere.build"), lambda s: s.build(nn.Linear(1, 1))),
    (HDTSpec(_target_="torchrl_hdt.modules.specs.__doc__"), lambda s: s.build(6, 2))])
def test_a_bogus_target_is_a_clear_error(spec, build):
    with pytest.raises(ValueError, match=rf"{type(spec).__name__}._target_ '{spec._target_}' (cannot be imported|is not callable)"):
        build(spec)


def test_from_dict_refuses_unknown_fields():
    with pytest.raises(ValueError, match="unknown AdapterSpec field 'size'"):
        HDTSpec.from_dict({"adapter": {"kind": "adapter", "size": 3}})
