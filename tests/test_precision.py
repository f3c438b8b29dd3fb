import pytest
import torch

from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
from torchrl_hdt.objectives import make_dt_loss
from torchrl_hdt.precision import _cpu_flags, bf16_is_fast, resolve_autocast
from torchrl_hdt.train.config import get_training_preset
from torchrl_hdt.train.learner import Learner


def test_resolve_passes_bools_and_refuses_junk():
    assert resolve_autocast(True) is True and resolve_autocast(False) is False
    assert resolve_autocast("auto") is bf16_is_fast("cpu")
    with pytest.raises(ValueError, match="autocast must be"):
        resolve_autocast("yes")


@pytest.mark.skipif(not _cpu_flags(), reason="no /proc/cpuinfo flags to compare with")
def test_cpu_probe_agrees_with_cpuinfo_flags():
    assert bf16_is_fast("cpu") == bool(_cpu_flags() & {"amx_bf16", "avx512_bf16"})


def test_unknown_device_types_are_not_fast():
    assert bf16_is_fast("meta") is False
    if not torch.cuda.is_available():
        assert bf16_is_fast("cuda") is False


def test_presets_default_to_auto_and_learner_resolves_it():
    assert get_training_preset("paper").autocast == "auto"
    assert get_training_preset("small").autocast == "auto"
    dt = DecisionTransformer(6, 2, embed_dim=32)
    learner = Learner(make_dt_loss(make_dt_actor(dt)), dt.parameters(), autocast="auto")
    assert learner.autocast is bf16_is_fast("cpu")
    with pytest.raises(ValueError):
        Learner(make_dt_loss(make_dt_actor(dt)), dt.parameters(), autocast="sometimes")


def test_rollout_context_takes_auto_and_refuses_junk():
    from tensordict import TensorDict

    from torchrl_hdt.modules import RolloutContext

    actor = make_dt_actor(DecisionTransformer(6, 2, embed_dim=32))
    td = TensorDict(observation=torch.randn(3, 6), return_to_go=torch.ones(3, 1),
                    step_count=torch.zeros(3, 1, dtype=torch.long), batch_size=[3])
    assert RolloutContext(actor, 20, 6, 2, autocast="auto")(td)["action"].shape == (3, 2)
    with pytest.raises(ValueError, match="autocast must be"):
        RolloutContext(actor, 20, 6, 2, autocast="bf16")


def test_checkpoint_keys_hold_the_precision_auto_resolves_to(monkeypatch):
    """``"auto"`` trains in bf16 where the CPU has native bf16 (AMX, AVX512-BF16) and in fp32
    elsewhere: the two models must not share a checkpoint key."""
    from torchrl_hdt import precision
    from torchrl_hdt.presets import get_model
    from torchrl_hdt.train.pipeline import offline_keys

    cfg = get_training_preset("small")
    assert cfg.autocast == "auto"
    spec = get_model(cfg.model)
    keys, forced = {}, {}
    for fast in (False, True):
        monkeypatch.setattr(precision, "bf16_is_fast", lambda device="cpu", fast=fast: fast)
        assert precision.precision_key("auto") == ("auto-bf16" if fast else "auto")
        assert precision.precision_key(False) is False and precision.precision_key(True) is True
        keys[fast] = offline_keys(cfg, spec, {}, [], 0)
        forced[fast] = offline_keys(cfg.replace(autocast=True), spec, {}, [], 0)
        assert f"auto precision {'bf16' if fast else 'fp32'}" in precision.machine_summary()
    assert keys[False][0] != keys[True][0] and keys[False][1] != keys[True][1]
    assert forced[False] == forced[True] != keys[False]  # a forced precision is the same model on any CPU
