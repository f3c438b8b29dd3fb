"""The compared methods: one backbone size per scale, shared pre-training where the specs agree."""
import pytest

from torchrl_hdt.presets import get_model
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.methods import ABLATIONS, METHODS, SCALES, get_method
from torchrl_hdt.train.pipeline import offline_keys
from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.train.protocol import task_splits


@pytest.mark.parametrize("scale", SCALES)
def test_one_backbone_size_per_scale(scale):
    sizes = {(s.embed_dim, s.n_layers, s.n_heads) for s in (get_model(m.model(scale)).backbone for m in METHODS.values())}
    assert len(sizes) == 1


def test_methods_share_pretraining_unless_the_backbone_differs():
    cfg, suite = get_training_preset("small"), get_suite("pointmaze")
    train = suite.tasks_in("train")

    def keys(name):
        return offline_keys(cfg, get_model(get_method(name).model("small")), {"suite": "pointmaze"}, train, 0)

    pretrain = {name: keys(name)[0] for name in (*METHODS, *ABLATIONS)}
    assert pretrain["hdt"] == pretrain["hdt-rand"] == pretrain["hdt-ia3"] == pretrain["dt"] == pretrain["hdt-hidden-4"]
    assert pretrain["pdt"] != pretrain["hdt"] and pretrain["hdt-medium"] != pretrain["hdt"]
    assert keys("hdt")[1] != keys("hdt-ia3")[1] != keys("hdt-hidden-4")[1]  # own hypernetworks
    assert get_method("hdt-rand").init == "random"
    with pytest.raises(ValueError, match="unknown method"):
        get_method("sac")
    with pytest.raises(ValueError, match="unknown scale"):
        get_method("hdt").model("huge")


def test_the_hypernetworks_demonstrations_key_its_checkpoint_only():
    cfg, train = get_training_preset("small"), get_suite("pointmaze").tasks_in("train")
    spec = get_model("hdt-small")
    paper = offline_keys(cfg, spec, {}, train, 0)
    more = offline_keys(cfg.replace(offline={"hypernet_demos": "demos+episodes"}), spec, {}, train, 0)
    assert paper[0] == more[0] and paper[1] != more[1]  # the DT is shared, the hypernetwork is not
    cropped = offline_keys(cfg.replace(offline={"hypernet_demo_crop": 0.5}), spec, {}, train, 0)
    assert cropped[0] == paper[0] and cropped[1] not in (paper[1], more[1])
    with pytest.raises(ValueError, match="hypernet_demo_crop must be in"):
        cfg.replace(offline={"hypernet_demo_crop": 1.0})


def test_the_cosine_schedule_keys_the_iteration_counts_the_constant_one_does_not():
    cfg, train = get_training_preset("small"), get_suite("pointmaze").tasks_in("train")
    spec = get_model("hdt-small")

    def keys(schedule, pretrain, hypernet):
        return offline_keys(cfg.replace(offline=dict(lr_schedule=schedule, pretrain_iterations=pretrain,
                                                     hypernet_iterations=hypernet)), spec, {}, train, 0)

    assert keys("constant", 40, 15) == keys("constant", 80, 30) == offline_keys(cfg, spec, {}, train, 0)
    cosine = keys("cosine", 40, 15)
    assert cosine[0] != keys("constant", 40, 15)[0]
    longer_dt, longer_hypernet = keys("cosine", 80, 15), keys("cosine", 40, 30)
    assert longer_dt[0] != cosine[0] and longer_dt[1] != cosine[1]  # a new DT, so a new hypernetwork
    assert longer_hypernet[0] == cosine[0] and longer_hypernet[1] != cosine[1]  # the DT is shared


def test_the_few_training_tasks_ablation_pretrains_on_ten():
    method, suite = get_method("hdt-train-10"), get_suite("pointmaze")
    cfg = get_training_preset("small").replace(model=method.model("small"), **method.settings)
    few = task_splits(suite, cfg.data.validation_tasks, n_train=cfg.data.offline_tasks)["train"]
    full = task_splits(suite, cfg.data.validation_tasks)["train"]
    assert len(few) == 10 and len(full) == 40
    spec = get_model(cfg.model)
    assert offline_keys(cfg, spec, {}, few, 0)[0] != offline_keys(cfg, spec, {}, full, 0)[0]
    assert get_method("hdt").settings == {}


def test_the_offline_rl_baselines_are_methods_of_their_own_kind():
    from torchrl_hdt.baselines.simpl_specs import SIMPL_PRESETS
    from torchrl_hdt.baselines.specs import BASELINE_PRESETS
    from torchrl_hdt.train.methods import BASELINES, Method

    assert [m.label for m in BASELINES.values()] == ["BC", "TD3+BC", "CQL", "IQL", "CQL, BC warm-up", "SiMPL"]
    presets = {"baseline": BASELINE_PRESETS, "simpl": SIMPL_PRESETS}
    assert all(m.model(s) in presets[m.kind] for m in BASELINES.values() for s in SCALES)
    assert [m.kind for m in BASELINES.values()] == ["baseline"] * 5 + ["simpl"]
    assert {n: m.adapts for n, m in BASELINES.items()} == {  # as the paper: BC, TD3+BC offline, SiMPL online
        "bc": ("meta-il",), "td3bc": ("meta-il",), "cql": ("meta-il", "meta-lfo"), "iql": ("meta-il", "meta-lfo"),
        "cql-bc": ("meta-il", "meta-lfo"), "simpl": ("meta-lfo",)}
    with pytest.raises(ValueError, match="adapts must be some of"):
        Method("x", "X", {"small": "bc"}, adapts=("meta-rl",))
    assert not set(BASELINES) & set(METHODS)  # not run by default
    assert all(m.kind == "dt" for m in (*METHODS.values(), *ABLATIONS.values()))
    with pytest.raises(ValueError, match="kind must be one of"):
        Method("x", "X", {"small": "bc"}, kind="rl")
