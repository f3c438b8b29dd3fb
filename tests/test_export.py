"""Exported policies: one safetensors file that reloads into the same actions."""
import json

import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.export import export_policy, load_metadata, load_policy, main
from torchrl_hdt.modules import inject_adapters, make_dt_actor
from torchrl_hdt.modules.specs import AdapterSpec, BackboneSpec, HDTSpec
from torchrl_hdt.presets import build_model
from tests.conftest import make_window

BACKBONE = BackboneSpec(embed_dim=32, n_layers=2, n_heads=2, context=5)
SPECS = {"adapter": HDTSpec(BACKBONE, AdapterSpec("adapter", 4)),
         "ia3": HDTSpec(BACKBONE, AdapterSpec("ia3")),
         "full": HDTSpec(BACKBONE, AdapterSpec("none"), None, "full")}


def adapted(spec: HDTSpec):
    """A tiny DT as adaptation leaves it: random weights, normalisation set, random adapters."""
    dt, _ = build_model(spec, obs_dim=6, act_dim=2)
    dt.normalizer.set(torch.randn(6), torch.rand(6) + 0.5, 7.0)
    if spec.finetune == "adapter":
        inject_adapters(dt, spec.adapter.kind, spec.adapter.bottleneck, init="random")
    return make_dt_actor(dt).eval()


@pytest.mark.parametrize("kind", SPECS)
def test_reloaded_policy_gives_the_same_actions(kind, tmp_path):
    actor = adapted(SPECS[kind])
    path = export_policy(actor, SPECS[kind], 6, 2, tmp_path / "p.safetensors", target_return=3.5,
                         notes={"task": "s3_2-g1_1"})
    loaded = load_policy(path)
    window = make_window(n=3, k=5)
    with torch.no_grad():
        want, got = actor(window.clone())["action_pred"], loaded(window.clone())["action_pred"]
    assert torch.equal(want, got)
    fresh = adapted(SPECS[kind])  # another draw of the weights gives other actions: the file matters
    with torch.no_grad():
        assert not torch.allclose(fresh(window.clone())["action_pred"], got)
    assert torch.equal(loaded.module.normalizer.obs_scale, actor.module.normalizer.obs_scale)
    meta = load_metadata(path)
    assert (meta["obs_dim"], meta["act_dim"], meta["context"], meta["target_return"]) == (6, 2, 5, 3.5)
    assert meta["notes"] == {"task": "s3_2-g1_1"}


def test_rollout_policy_acts_in_an_env_step(tmp_path):
    spec = SPECS["adapter"]
    actor = adapted(spec)
    policy = load_policy(export_policy(actor, spec, 6, 2, tmp_path / "p.safetensors"), rollout=True)
    step = TensorDict(observation=torch.randn(4, 6), return_to_go=torch.ones(4, 1),
                      step_count=torch.zeros(4, 1, dtype=torch.long), batch_size=[4])
    action = policy(step.clone())["action"]
    window = TensorDict(observation=step["observation"][:, None], action=torch.zeros(4, 1, 2),
                        return_to_go=torch.ones(4, 1, 1), timestep=torch.zeros(4, 1, dtype=torch.long),
                        mask=torch.ones(4, 1, dtype=torch.bool), batch_size=[4])
    with torch.no_grad():
        assert torch.allclose(action, actor(window)["action_pred"][:, -1], atol=1e-6)
    assert policy.context == 5


def test_bad_exports_and_files_are_refused(tmp_path):
    actor = adapted(SPECS["adapter"])
    with pytest.raises(ValueError, match=r"the DT holds adapters \['adapter'\] but spec fine-tunes \['ia3'\]"):
        export_policy(actor, SPECS["ia3"], 6, 2, tmp_path / "a.safetensors")
    with pytest.raises(ValueError, match="needs a DT window actor"):
        export_policy(torch.nn.Linear(2, 2), SPECS["full"], 6, 2, tmp_path / "a.safetensors")
    with pytest.raises(FileNotFoundError, match="no exported policy"):
        load_policy(tmp_path / "missing.safetensors")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(1)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ValueError, match="is not a policy written by torchrl_hdt.export"):
        load_policy(tmp_path / "other.safetensors")


def test_cli_prints_the_metadata(tmp_path, capsys):
    path = export_policy(adapted(SPECS["ia3"]), SPECS["ia3"], 6, 2, tmp_path / "p.safetensors")
    main([str(path)])
    meta = json.loads(capsys.readouterr().out)
    assert {k: v for k, v in meta.items() if k != "parameters"} == load_metadata(path)
    assert meta["spec"]["adapter"]["kind"] == "ia3"
    assert meta["parameters"] == sum(p.numel() for p in load_policy(path).parameters())
