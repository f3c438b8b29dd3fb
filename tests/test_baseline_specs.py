"""The baselines' presets: d3rlpy's defaults, the appendix's online flags, bad settings refused."""
import pytest

from torchrl_hdt.baselines.specs import ALGORITHMS, BASELINE_PRESETS, BaselineSpec, get_baseline_preset


def test_one_preset_per_algorithm_with_d3rlpy_defaults():
    assert set(BASELINE_PRESETS) == {*ALGORITHMS, "cql-bc"} and set(ALGORITHMS) == {"bc", "td3bc", "cql", "iql"}
    for name, spec in BASELINE_PRESETS.items():
        assert spec.algorithm == name.removesuffix("-bc") and spec.hidden == (256, 256) and spec.batch_size == 256
        assert spec.bc_warmup == (1000 if name == "cql-bc" else 0)  # the named variant's warm-up only
        assert spec.gamma == 0.99 and spec.tau == 0.005
    assert get_baseline_preset("td3bc").loss_kwargs["alpha"] == 2.5
    assert get_baseline_preset("cql").loss_kwargs["min_q_weight"] == 5.0
    assert get_baseline_preset("iql").loss_kwargs == {"expectile": 0.7, "temperature": 3.0}


def test_only_cql_and_iql_are_fine_tuned_online():
    assert {n for n, s in BASELINE_PRESETS.items() if s.online} == {"cql", "iql", "cql-bc"}


@pytest.mark.parametrize("kwargs, match", [
    (dict(algorithm="sac"), "algorithm must be one of"), (dict(hidden=()), "hidden"),
    (dict(hidden=(0,)), "hidden"), (dict(batch_size=0), "batch_size"),
    (dict(actor_lr=0.0), "learning rates"), (dict(tau=0.0), "tau"), (dict(bc_warmup=10), "CQL's actor warm-up"),
    (dict(algorithm="cql", actor="tanh-normal", bc_warmup=-1), "CQL's actor warm-up")])
def test_bad_settings_fail(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BaselineSpec(**({"algorithm": "bc"} | kwargs))


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(ValueError, match="unknown baseline preset 'sac'; available: bc, td3bc, cql, iql, cql-bc"):
        get_baseline_preset("sac")
