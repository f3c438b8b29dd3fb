import pytest

from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.train.config import (LOGGERS, TRAINING_PRESETS, LfOConfig, PipelineConfig, get_training_preset)
from torchrl_hdt.train.selection import LFO_RULES

#: the flat settings before the groups, and where each lives now (meta-IL read lfo_lr: il.lr)
FLAT = {"model": "model", "validation_tasks": "data.validation_tasks", "offline_tasks": "data.offline_tasks",
        "episodes_per_task": "data.episodes_per_task", "demos_per_task": "data.demos_per_task",
        "expert_noise": "data.expert_noise", "context": "context", "batch_per_task": "offline.batch_per_task",
        "lr": "offline.lr", "weight_decay": "weight_decay", "warmup_steps": "offline.warmup_steps",
        "grad_clip": "grad_clip", "autocast": "autocast", "device": "device",
        "pretrain_iterations": "offline.pretrain_iterations", "hypernet_iterations": "offline.hypernet_iterations",
        "updates_per_iteration": "offline.updates_per_iteration", "il_iterations": "il.iterations",
        "il_batch_size": "il.batch_size", "lfo_iterations": "lfo.iterations",
        "lfo_episodes_per_iteration": "lfo.episodes_per_iteration",
        "lfo_updates_per_iteration": "lfo.updates_per_iteration", "lfo_batch_size": "lfo.batch_size",
        "lfo_lr": "lfo.lr", "eps": "lfo.eps", "imitate_exploration": "lfo.imitate_exploration",
        "lfo_train_on": "lfo.train_on", "lfo_top_fraction": "lfo.top_fraction",
        "lfo_greedy_episodes": "lfo.greedy_episodes", "eval_episodes": "eval.episodes",
        "checkpoint_interval": "checkpoint_interval"}
#: the flat presets as they were (commit 37a2072), field by field
OLD = {
    "small": dict(model="hdt-small", episodes_per_task=10, demos_per_task=1, batch_per_task=4, lr=1e-3,
                  warmup_steps=50, pretrain_iterations=40, hypernet_iterations=15, updates_per_iteration=10,
                  il_iterations=50, lfo_iterations=5, lfo_episodes_per_iteration=10, lfo_updates_per_iteration=20,
                  lfo_batch_size=64, lfo_lr=1e-3, eval_episodes=10, checkpoint_interval=10,
                  imitate_exploration="selected", lfo_train_on="top", lfo_greedy_episodes=2),
    "tiny": dict(model="hdt-small", episodes_per_task=2, demos_per_task=1, batch_per_task=2, lr=1e-3, warmup_steps=1,
                 pretrain_iterations=2, hypernet_iterations=2, updates_per_iteration=2, il_iterations=2,
                 il_batch_size=4, lfo_iterations=2, lfo_episodes_per_iteration=2, lfo_updates_per_iteration=2,
                 lfo_batch_size=4, eval_episodes=2, checkpoint_interval=1, autocast=False),
    "paper": {},
}
#: the flat defaults (the paper's), as they were
DEFAULTS = dict(model="hdt", validation_tasks=-1, offline_tasks=0, episodes_per_task=1000, demos_per_task=1,
                expert_noise=0.1, context=20, batch_per_task=16, lr=1e-4, weight_decay=1e-4, warmup_steps=1000,
                grad_clip=0.25, autocast="auto", device="auto", pretrain_iterations=4000, hypernet_iterations=4000,
                updates_per_iteration=10, il_iterations=200, il_batch_size=16, lfo_iterations=200,
                lfo_episodes_per_iteration=20, lfo_updates_per_iteration=10, lfo_batch_size=16, lfo_lr=1e-4, eps=0.2,
                imitate_exploration=False, lfo_train_on="all", lfo_top_fraction=0.2, lfo_greedy_episodes=0,
                eval_episodes=10, checkpoint_interval=50)


def get(cfg, path):
    for part in path.split("."):
        cfg = getattr(cfg, part)
    return cfg


@pytest.mark.parametrize("name", ["paper", "small", "tiny"])
def test_nested_presets_equal_the_flat_ones_field_by_field(name):
    cfg, old = get_training_preset(name), {**DEFAULTS, **OLD[name]}
    assert set(old) == set(FLAT)
    for flat, path in FLAT.items():
        value = get(cfg, path)
        assert value == old[flat] and type(value) is type(old[flat]), (flat, path, value, old[flat])
    assert cfg.il.lr == old["lfo_lr"]  # meta-IL fine-tuned at the adapters' lfo_lr before it had its own
    assert (cfg.log.logger, cfg.log.videos) == ("csv", 0)


def test_every_nested_field_is_accounted_for():
    leaves = {f"{k}.{kk}" if isinstance(v, dict) else k for k, v in PipelineConfig().to_dict().items()
              for kk in (v if isinstance(v, dict) else [None])}
    assert leaves - set(FLAT.values()) == {"il.lr", "log.logger", "log.videos", "lfo.collector_workers",
                                           "offline.hypernet_demos", "offline.hypernet_demo_crop",
                                           "offline.lr_schedule",
                                           "data.episode_starts", "data.validation_set", "lfo.exploration",
                                           "lfo.noise_std", "lfo.returns_to_go", "lfo.keep_best",
                                           "lfo.keep_best_ties", "lfo.noise_correlation"}


def test_paper_preset_is_the_papers_budget():
    cfg = get_training_preset("paper")
    assert cfg.lfo.iterations * cfg.lfo.episodes_per_iteration == 4000
    assert (cfg.context, cfg.offline.batch_per_task, cfg.lfo.eps) == (20, 16, 0.2)


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown training preset 'huge'"):
        get_training_preset("huge")


def test_replace_merges_a_group_and_leaves_the_preset_alone():
    small = TRAINING_PRESETS["small"]
    cfg = small.replace(lfo={"lr": 3, "updates_per_iteration": 40}, il={"lr": 5e-4})
    assert cfg.lfo.lr == 3.0 and isinstance(cfg.lfo.lr, float) and cfg.lfo.updates_per_iteration == 40
    assert cfg.lfo.batch_size == small.lfo.batch_size and cfg.il.lr == 5e-4 and cfg.il.iterations == 50
    assert small.lfo.lr == 1e-3  # frozen: the preset itself is not changed
    assert cfg.replace(lfo=LfOConfig()).lfo == LfOConfig()


@pytest.mark.parametrize("values, match", [
    ({"nope": 1}, "unknown setting 'nope'"), ({"lfo": {"lrr": 1}}, "unknown setting 'lfo.lrr'; available: lfo.iterations"),
    ({"lfo": {"train_on": "best"}}, r"lfo.train_on must be one of \['all', 'top', 'successful', 'improving'\]"),
    ({"lfo": {"iterations": 1.5}}, "lfo.iterations takes a int, got 1.5"),
    ({"lfo": {"iterations": True}}, "lfo.iterations takes a int, got True"),
    ({"lfo": {"lr": "fast"}}, "lfo.lr takes a float, got 'fast'"),
    ({"lfo": {"episodes_per_iteration": 4, "greedy_episodes": 4}}, r"lfo.greedy_episodes=4 must be in \[0, 4\)"),
    ({"lfo": {"train_on": "improving"}}, "and >= 1 for lfo.train_on='improving'"),
    ({"lfo": {"keep_best_ties": "later"}}, "set lfo.keep_best=true too"),
    ({"lfo": {"keep_best": True, "keep_best_ties": "last"}}, "lfo.keep_best_ties must be one of"),
    ({"autocast": "yes"}, "autocast must be one of"), ({"device": "tpu"}, "device must be"),
    ({"log": {"logger": "visdom"}}, "log.logger must be one of"), ({"log": {"videos": -1}}, "log.videos must be >= 0"),
    ({"lfo": {"lr": float("nan")}}, "lfo.lr takes a finite float, got nan"), ({"il": {"lr": 0}}, "il.lr must be > 0"),
    ({"offline": {"lr": -1e-4}}, "offline.lr must be > 0"), ({"weight_decay": -0.1}, "weight_decay must be >= 0"),
    ({"grad_clip": -1}, "grad_clip must be >= 0"), ({"data": {"expert_noise": -0.1}}, "data.expert_noise must be >= 0"),
    ({"lfo": {"noise_std": float("inf")}}, "lfo.noise_std takes a finite float, got inf"),
    ({"lfo": {"exploration": "gaussian", "noise_correlation": 1.0}}, r"lfo.noise_correlation must be in \[0, 1\)"),
    ({"lfo": {"noise_correlation": 0.5}}, "set lfo.exploration=gaussian too"),
    ({"model": 3}, "model takes str or HDTSpec"), ({"model": {"backbone": {"size": 3}}}, "unknown BackboneSpec field 'size'"),
])
def test_bad_settings_name_the_key(values, match):
    with pytest.raises(ValueError, match=match):
        PipelineConfig.from_dict(values)


def test_from_dict_round_trips_and_builds_a_spec():
    cfg = get_training_preset("small").replace(model=HDTSpec(name="mine"))
    again = PipelineConfig.from_dict(cfg.to_dict())
    assert again == cfg and isinstance(again.model, HDTSpec) and again.model_name == "mine"
    assert get_training_preset("small").model_name == "hdt-small"
    assert set(LOGGERS) == {"csv", "tensorboard", "wandb", "mlflow"}


def test_ml45_cpu_preset_is_the_small_one_with_more_dt_and_meta_il_updates():
    small, ml45 = TRAINING_PRESETS["small"], get_training_preset("ml45-cpu")
    assert ml45.offline.pretrain_iterations == 10 * small.offline.pretrain_iterations
    assert ml45.il.iterations == 4 * small.il.iterations == 200  # the paper's count, chosen on validation
    assert (ml45.lfo.iterations * ml45.lfo.episodes_per_iteration, ml45.lfo.lr) == (100, 1e-4)
    # the reward rule, which the reproduction's meta-LfO rows of this preset ran (its --rules set it)
    assert {k: getattr(ml45.lfo, k) for k in LFO_RULES["reward"]} == LFO_RULES["reward"]
    back = {k: getattr(small.lfo, k) for k in ("iterations", "updates_per_iteration", "lr")}
    assert ml45.replace(offline={"pretrain_iterations": small.offline.pretrain_iterations},
                        il={"iterations": small.il.iterations}, lfo=back) == small


def test_data_settings_are_collects_arguments():
    import inspect

    from torchrl_hdt.data.collect import collect

    data = PipelineConfig().replace(data=dict(episodes_per_task=7, expert_noise=0.3, episode_starts="any")).data
    kwargs = data.collect_kwargs()
    assert set(kwargs) <= set(inspect.signature(collect).parameters)
    assert kwargs == dict(episodes=7, demos=1, noise=0.3, episode_starts="any")
