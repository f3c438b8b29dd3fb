import pytest
import torch
from torch import nn

from torchrl_hdt.modules import (AdapterSpec, BackboneSpec, HDTSpec, HyperNetworkSpec,
                                 DecisionTransformerBlock, inject_adapters, make_hdt_actor,
                                 register_backbone, StateNormalizer)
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
