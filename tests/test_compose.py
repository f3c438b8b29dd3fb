"""Hydra configuration: overrides of the examples' YAML configs and of the training presets."""
import os
from pathlib import Path

import pytest

pytest.importorskip("hydra")

from torchrl_hdt.modules.specs import HDTSpec  # noqa: E402
from torchrl_hdt.presets import MODEL_PRESETS  # noqa: E402
from torchrl_hdt.train.compose import compose_config, compose_pipeline  # noqa: E402
from torchrl_hdt.train.config import TRAINING_PRESETS  # noqa: E402
from torchrl_hdt.train.pipeline import example_config  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "examples" / "configs"


def example(*overrides, name="meta_lfo"):
    return example_config(CONFIGS, name, list(overrides))


@pytest.mark.parametrize("name", ["meta_lfo", "meta_il"])
def test_no_override_is_the_embedded_default(name):
    cfg, args, choices = example(name=name)
    assert cfg == TRAINING_PRESETS["small"] and cfg.model == "hdt-small"
    assert choices == {"training": "small", "model": "hdt-small", "model/backbone": "decision_transformer"}
    assert (args.suite, args.init, args.seeds, args.tasks, args.run_dir) == ("pointmaze", "hypernet", [0], [],
                                                                             "runs/meta_lfo")


def test_the_issues_example_override():
    cfg, args, choices = example("lfo.lr=1e-3", "model=hdt-medium", "suite=metaworld-ml45", "training=tiny",
                                 "seeds=[0,1]", "tasks=[s3_2-g1_1]", "il.lr=3e-4", "log.logger=tensorboard")
    assert cfg.lfo.lr == 1e-3 and cfg.il.lr == 3e-4 and cfg.model == "hdt-medium" and cfg.log.logger == "tensorboard"
    assert cfg.offline == TRAINING_PRESETS["tiny"].offline and choices["training"] == "tiny"
    assert (args.suite, args.seeds, args.tasks) == ("metaworld-ml45", [0, 1], ["s3_2-g1_1"])


def test_a_changed_model_is_a_spec():
    cfg, _, _ = example("model.adapter.bottleneck=8")
    assert isinstance(cfg.model, HDTSpec) and cfg.model.adapter.bottleneck == 8
    assert cfg.model.backbone == MODEL_PRESETS["hdt-small"].backbone and cfg.model_name == "hdt-small"
    swapped, _, _ = example("model=dt", "model/backbone=torchrl_gpt2")
    assert swapped.model.backbone.name == "torchrl_gpt2" and swapped.model.finetune == "full"
    assert swapped.model_name == "dt+torchrl_gpt2"


@pytest.mark.parametrize("overrides, match", [
    (["lfo.lrr=1e-3"], "Could not override 'lfo.lrr'"),            # unknown key
    (["lfo.exploraton=gaussian"], r"\(did you mean lfo.exploration\?\)"),  # ... a close one named
    (["+lfo.lrr=1e-3"], "unknown setting 'lfo.lrr'"),              # an added unknown key
    (["nope=1"], r"Could not override 'nope'\. To append to your config use \+nope=1$"),  # none close
    (["lfo.train_on=best"], "lfo.train_on must be one of"),        # bad Literal
    (["log.logger=visdom"], "log.logger must be one of"),
    (["autocast=maybe"], "autocast must be one of"),
    (["lfo.greedy_episodes=10"], r"lfo.greedy_episodes=10 must be in \[0, 10\)"),  # cross-field rule
    (["lfo.train_on=improving", "lfo.greedy_episodes=0"], "lfo.train_on='improving'"),
    (["lfo.lr=fast"], "lfo.lr takes a float, got 'fast'"),         # wrong type
    (["offline.pretrain_iterations=1.5"], "offline.pretrain_iterations takes a int"),
    (["eval.episodes=0"], "eval.episodes must be >= 1"),
    (["model=hdt-huge"], "Could not find 'model/hdt-huge'"),       # missing group option
    (["model/backbone=gpt5"], "Could not find 'model/backbone/gpt5'"),
    (["lfo.lr="], "lfo.lr takes a float"), (["lfo.lr=[1"], r"bad override 'lfo.lr=\[1': no viable alternative"),
])
def test_bad_overrides_name_the_key(overrides, match):
    with pytest.raises(ValueError, match=match):
        example(*overrides)


def test_the_check_takes_no_time():
    import time

    from torchrl_hdt.train.config import PipelineConfig

    values = TRAINING_PRESETS["small"].to_dict()
    values["lfo"]["train_on"] = "best"
    tic = time.perf_counter()
    with pytest.raises(ValueError, match="lfo.train_on"):
        PipelineConfig.from_dict(values)
    assert time.perf_counter() - tic < 1.0  # the check itself; composing (Hydra) took 2-3 s on a loaded 2-core machine


def test_compose_pipeline_is_the_preset_with_overrides():
    assert compose_pipeline("tiny") == TRAINING_PRESETS["tiny"]
    assert compose_pipeline("paper") == TRAINING_PRESETS["paper"]
    assert compose_pipeline("small", ["lfo.eps=0", "data.offline_tasks=10"]) == \
        TRAINING_PRESETS["small"].replace(lfo={"eps": 0.0}, data={"offline_tasks": 10})
    with pytest.raises(ValueError, match="Could not override 'model'"):
        compose_pipeline("small", ["model=hdt"])


def test_composing_writes_nothing_and_stays_put(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg, _ = compose_config("meta_lfo", ["run_dir=here"], CONFIGS)
    assert os.getcwd() == str(tmp_path) and list(tmp_path.iterdir()) == []
    assert cfg.run_dir == "here"
