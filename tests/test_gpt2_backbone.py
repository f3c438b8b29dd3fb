"""The worked backbone swap: TorchRL's GPT2 DecisionTransformer, pre-trained and adapted through the
same pipeline as our DT (tiny training preset, short episodes: seconds)."""
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")

from torchrl_hdt.modules import AdapterSpec, BackboneSpec, make_dt_actor, make_hdt_actor  # noqa: E402
from torchrl_hdt.modules.gpt2_backbone import GPT2Backbone  # noqa: E402
from torchrl_hdt.modules.specs import HDTSpec, HyperNetworkSpec  # noqa: E402
from conftest import make_demo, make_window  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "examples" / "configs"
TASK = "s3_2-g1_1"


def small(kind="adapter"):
    return HDTSpec(BackboneSpec(name="torchrl_gpt2", embed_dim=32, n_layers=2, n_heads=2), AdapterSpec(kind, 4),
                   HyperNetworkSpec(embed_dim=8, z_dim=8))


def predict(backbone, td, **kw):
    return backbone(td["observation"], td["action"], td["return_to_go"], td["timestep"], **kw)


def test_it_wraps_torchrls_decision_transformer():
    from torchrl.modules import DecisionTransformer

    backbone, hypernet = small().build(6, 2)
    assert isinstance(backbone, GPT2Backbone) and isinstance(backbone.dt, DecisionTransformer)
    assert (backbone.hidden_dim, backbone.n_layers, len(backbone.blocks)) == (32, 2, 2)
    td = make_window(3).set("demo", make_demo(3))
    out = make_hdt_actor(backbone, hypernet)(td)
    assert out["action_pred"].shape == (3, 20, 2) and out["adapter", "down"].shape == (3, 2, 32, 4)


@pytest.mark.parametrize("kind, param", [("adapter", "gamma"), ("ia3", "l_v")])
def test_adapter_slots_start_as_identity_and_then_act(kind, param):
    backbone, _ = small(kind).build(6, 2)
    backbone.eval()
    td = make_window(3)
    base = predict(backbone, td)
    modules = AdapterSpec(kind, 4).build(backbone)
    assert torch.allclose(predict(backbone, td), base, atol=1e-6)  # zero adapters / unit IA3: the base model
    with torch.no_grad():
        getattr(modules[-1], param).add_(0.5)
    changed = predict(backbone, td)
    assert not torch.allclose(changed, base, atol=1e-4)
    generated = {k: torch.stack([getattr(m, k) for m in modules]).expand(3, 2, *getattr(modules[0], k).shape)
                 for k in dict(modules[0].named_parameters())}
    assert torch.allclose(predict(backbone, td, **{kind: generated}), changed, atol=1e-6)  # per sample = injected


def test_only_the_adapters_get_gradients():
    backbone, _ = small().build(6, 2)
    from torchrl_hdt.modules import freeze_all_but_adapters

    AdapterSpec("adapter", 4).build(backbone)
    psi = freeze_all_but_adapters(backbone)
    make_dt_actor(backbone)(make_window(2))["action_pred"].sum().backward()
    assert all(p.grad is not None for p in psi)
    assert all(p.grad is None for p in backbone.parameters() if not p.requires_grad)


def test_prompt_is_refused():
    with pytest.raises(ValueError, match="takes no prompt"):
        BackboneSpec(name="torchrl_gpt2", prompt_length=5).build(6, 2)


def test_swap_by_config_through_a_tiny_pipeline(tmp_path):
    from torchrl_hdt.presets import get_model
    from torchrl_hdt.train.pipeline import example_config, offline_keys, run_offline
    from torchrl_hdt.train.runner import adaptation_dir, run_adaptation

    cfg, args, choices = example_config(CONFIGS, "meta_lfo", ["training=tiny", "model/backbone=torchrl_gpt2",
                                                              "lfo.episodes_per_iteration=2", "eval.episodes=2"])
    assert choices["model/backbone"] == "torchrl_gpt2" and cfg.model_name == "hdt-small+torchrl_gpt2"
    assert cfg.model.backbone.name == "torchrl_gpt2" and cfg.model.backbone.embed_dim == 128  # hdt-small's sizes
    off = run_offline("pointmaze", cfg, tmp_path, tmp_path / "data", workers=1, progress=False,
                      suite_kwargs={"max_episode_steps": 20})
    assert isinstance(off.backbone, GPT2Backbone) and off.hypernet is not None
    assert (tmp_path / "checkpoints" / f"hypernet-{off.key}" / "hypernet.pt").is_file()
    dt = example_config(CONFIGS, "meta_lfo", ["training=tiny"])[0]
    assert dt.model == "hdt-small"  # the preset unchanged keeps its name (and its checkpoint keys)
    meta = {k: v for k, v in off.dataset.meta.items() if k != "task_names"}
    assert offline_keys(cfg, cfg.model, meta, off.splits["train"], 0) != \
        offline_keys(dt, get_model(dt.model), meta, off.splits["train"], 0)
    out = adaptation_dir(tmp_path / "adapt", off, cfg, "meta-lfo")
    assert "hdt-small+torchrl_gpt2" in out.name
    (result,) = run_adaptation(off, cfg, "meta-lfo", [TASK], [0], out, progress=False)
    assert len(result.curve) == cfg.lfo.iterations and 0.0 <= result.after <= 1.0
    assert (out / TASK / "seed0" / f"meta_lfo-{TASK}-seed0.pt").is_file()
