import pytest

from torchrl_hdt.train.config import PIPELINE_PRESETS, PipelineConfig, get_pipeline_preset


def test_paper_preset_is_the_papers_budget():
    cfg = get_pipeline_preset("paper")
    assert cfg.lfo_iterations * cfg.lfo_episodes_per_iteration == 4000
    assert (cfg.context, cfg.batch_per_task, cfg.eps) == (20, 16, 0.2)


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown pipeline preset"):
        get_pipeline_preset("huge")


def test_override_parses_by_field_type():
    lr = PIPELINE_PRESETS["small"].lfo_lr
    cfg = PIPELINE_PRESETS["small"].override(
        ["lfo_lr=3e-3", "lfo_updates_per_iteration=40", "eps=0", "model=hdt", "autocast=false",
         "imitate_exploration=successful"])
    assert cfg.lfo_lr == 3e-3 and isinstance(cfg.lfo_lr, float)
    assert cfg.lfo_updates_per_iteration == 40
    assert cfg.eps == 0.0 and isinstance(cfg.eps, float)
    assert cfg.model == "hdt" and cfg.autocast is False and cfg.imitate_exploration == "successful"
    assert PIPELINE_PRESETS["small"].lfo_lr == lr != 3e-3  # the preset itself is not changed


@pytest.mark.parametrize("item, match", [
    ("nope=1", "unknown setting 'nope'"),
    ("lfo_lr", "expected key=value"),
    ("lfo_iterations=1.5", "lfo_iterations takes a int"),
    ("lfo_lr=fast", "lfo_lr takes a float"),
])
def test_override_refuses_bad_assignments(item, match):
    with pytest.raises(ValueError, match=match):
        PipelineConfig().override([item])

