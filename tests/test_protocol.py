"""The evaluation protocol: splits, per-episode seeds, settings keys (and the offline stages' use of them)."""
import pytest
import torch

from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.protocol import STAGES, episode_seeds, evenly_spaced, settings_key, task_splits, validation_size
from torchrl_hdt.train.stage import Stage


@pytest.mark.parametrize("suite_name, sizes", [("pointmaze", (40, 10, 10, 10)), ("metaworld-ml45", (36, 9, 5, 0))])
def test_splits_are_disjoint_and_deterministic(suite_name, sizes):
    suite = get_suite(suite_name)
    splits = task_splits(suite)
    assert tuple(len(splits[k]) for k in ("train", "validation", "test", "new-starts")) == sizes
    names = [{t.name for t in splits[k]} for k in ("train", "validation", "test", "new-starts")]
    assert all(not (a & b) for i, a in enumerate(names) for b in names[i + 1:])
    assert names[1] <= {t.name for t in suite.tasks_in("train")}  # carved from the training tasks
    assert task_splits(suite) == splits and task_splits(suite, seed=1) != splits
    assert len(task_splits(suite, 0)["validation"]) == 0
    with pytest.raises(ValueError, match="n_validation"):
        task_splits(suite, len(suite.tasks_in("train")))


def test_fewer_training_tasks_spread_over_the_training_split():
    suite = get_suite("pointmaze")
    full, few = task_splits(suite), task_splits(suite, n_train=10)
    assert len(few["train"]) == 10 and set(few["train"]) < set(full["train"])
    assert few["validation"] == full["validation"] and few["test"] == full["test"]
    assert len({t.name.split("-")[0] for t in few["train"]}) == 2  # both start cells, not the first 10
    assert evenly_spaced(full["train"], 0) == full["train"] == evenly_spaced(full["train"], 99)
    with pytest.raises(ValueError, match="n_train"):
        task_splits(suite, n_train=-1)


def test_a_named_validation_set_replaces_the_draw():
    suite = get_suite("metaworld-ml45")
    drawn, named = task_splits(suite), task_splits(suite, validation_set="novel-objects")
    held = [t.name for t in named["validation"]]
    assert held == [n for n in (t.name for t in suite.tasks_in("train")) if n in suite.validation_sets["novel-objects"]]
    assert len(held) == 9 and held != [t.name for t in drawn["validation"]]
    assert {t.name for t in named["train"]} == {t.name for t in suite.tasks_in("train")} - set(held)
    assert named["test"] == drawn["test"]
    listed = task_splits(suite, validation_set="reach-v3,push-v3")  # or task names, comma-separated
    assert [t.name for t in listed["validation"]] == ["push-v3", "reach-v3"] and len(listed["train"]) == 43
    assert task_splits(suite, 9, validation_set="novel-objects") == named
    for bad, match in (("novel-object", "named sets: novel-objects"), ("reach-v3,reach-v3", "distinct"),
                       ("bin-picking-v3", "not training tasks: \\['bin-picking-v3'\\]")):
        with pytest.raises(ValueError, match=match):
            task_splits(suite, validation_set=bad)
    with pytest.raises(ValueError, match="leave n_validation at -1"):
        task_splits(suite, 3, validation_set="novel-objects")
    with pytest.raises(ValueError, match="fewer than all"):
        task_splits(suite, validation_set=",".join(t.name for t in suite.tasks_in("train")))


def test_validation_size():
    assert [validation_size(n) for n in (0, 1, 2, 10, 50)] == [0, 0, 1, 2, 10]


def test_no_two_episodes_of_a_run_share_a_seed():
    seeds = [s for seed in range(3) for task in range(50, 60) for stage in STAGES for it in range(5)
             for s in episode_seeds(seed, task, stage, it, 10)]
    assert len(seeds) == len(set(seeds)) == 3 * 10 * len(STAGES) * 5 * 10
    assert all(0 <= s < 2 ** 62 for s in seeds)
    for bad in (dict(stage="train"), dict(seed=-1)):
        kwargs = dict(seed=0, task_id=0, stage="online", iteration=0, n_envs=2) | bad
        with pytest.raises(ValueError):
            episode_seeds(**kwargs)


def test_settings_key_changes_with_any_setting():
    cfg = get_training_preset("tiny")
    assert settings_key(cfg) == settings_key(cfg.replace())
    assert len({settings_key(cfg), settings_key(cfg.replace(offline=dict(lr=0.5))), settings_key(cfg, "x")}) == 3


@pytest.mark.parametrize("validation_set", ["", "s3_3-g1_1,s3_3-g1_2"])
def test_offline_stages_never_see_validation_tasks(tmp_path, monkeypatch, validation_set):
    from torchrl_hdt.data import sampler as sampler_module
    from torchrl_hdt.train import pipeline

    seen = []
    init = sampler_module.MultiTaskSampler.__init__

    def recording_init(self, dataset, tasks=None, *args, **kwargs):
        init(self, dataset, tasks, *args, **kwargs)
        seen.append({t.name for t in self.tasks})

    monkeypatch.setattr(sampler_module.MultiTaskSampler, "__init__", recording_init)
    cfg = get_training_preset("tiny").replace(data={"validation_set": validation_set})
    suite = get_suite("pointmaze")
    splits = task_splits(suite, validation_set=validation_set)
    if validation_set:  # the named tasks are the held-out ones
        assert [t.name for t in splits["validation"]] == validation_set.split(",")
    off = pipeline.run_offline("pointmaze", cfg, tmp_path, tmp_path / "data", workers=1, progress=False,
                               suite_kwargs={"max_episode_steps": 20})
    validation = {t.name for t in splits["validation"] + splits["new-starts"]}
    assert len(seen) == 2 and all(s == {t.name for t in splits["train"]} for s in seen)
    assert all(not (s & validation) for s in seen)
    assert off.splits["validation"] == splits["validation"]
    stats = next((tmp_path / "checkpoints").glob("pretrain-*/stats.json")).read_text()
    assert not any(name in stats for name in validation)  # normalisation without them too


def test_a_longer_pre_training_never_reads_back_the_hypernetwork_of_the_shorter_one(tmp_path, caplog):
    """Iteration counts are not in the checkpoint keys (more iterations extend a stage), so the
    hypernetwork's directory is the same after the DT is pre-trained further: the stale
    hypernetwork and its logs are moved aside, whole, and a new one is trained."""
    from torchrl_hdt.train.pipeline import run_offline

    cfg = get_training_preset("tiny")
    common = dict(workers=1, progress=False, suite_kwargs={"max_episode_steps": 20})
    first = run_offline("pointmaze", cfg, tmp_path, tmp_path / "data", **common)
    (directory,) = (tmp_path / "checkpoints").glob("hypernet-*")
    stale = {p.relative_to(directory): p.read_bytes() for p in directory.rglob("*") if p.is_file()}
    n = cfg.offline.pretrain_iterations
    for extra in (1, 2):  # extended twice: each stale hypernetwork kept under its own name
        longer = cfg.replace(offline=dict(pretrain_iterations=n + extra))
        with caplog.at_level("WARNING", logger="torchrl_hdt"):
            off = run_offline("pointmaze", longer, tmp_path, tmp_path / "data", **common)
        assert (f"made from {{'pretrain_iterations': {n + extra - 1}}}, this run's from "
                f"{{'pretrain_iterations': {n + extra}}}: moved to") in caplog.text
        assert off.seconds[f"{directory.name}/hypernet"] > 0  # trained anew, in the same directory
    assert Stage("hypernet", directory, 0).record()["made_from"] == {"pretrain_iterations": n + 2}
    aside = directory / f"made-from-pretrain-{n}"
    assert {p: (aside / p).read_bytes() for p in stale} == stale  # the first one, byte for byte
    assert Stage("hypernet", directory / f"made-from-pretrain-{n + 1}", 0).record()["made_from"] == \
        {"pretrain_iterations": n + 1}
    assert any(not torch.equal(a, b) for a, b in zip(first.hypernet.parameters(), off.hypernet.parameters()))
    rows = (directory / "logs/scalars/hypernet/loss.csv").read_text().split()
    assert [r.split(",")[0] for r in rows] == [str(i) for i in range(cfg.offline.hypernet_iterations)]  # one curve
    caplog.clear()
    again = run_offline("pointmaze", longer, tmp_path, tmp_path / "data", **common)  # nothing stale: read back
    assert "moved to" not in caplog.text and len(list(directory.glob("made-from-pretrain-*"))) == 2
    assert all(torch.equal(a, b) for a, b in zip(off.hypernet.parameters(), again.hypernet.parameters()))


def test_a_changed_offline_setting_never_reuses_a_checkpoint(tmp_path):
    from torchrl_hdt.train.pipeline import run_offline

    cfg = get_training_preset("tiny")
    common = dict(workers=1, progress=False, suite_kwargs={"max_episode_steps": 20})
    run_offline("pointmaze", cfg, tmp_path, tmp_path / "data", **common)
    first = {p.name for p in (tmp_path / "checkpoints").iterdir()}
    again = run_offline("pointmaze", cfg, tmp_path, tmp_path / "data", **common)
    assert {p.name for p in (tmp_path / "checkpoints").iterdir()} == first  # same settings: reused
    changed = run_offline("pointmaze", cfg.replace(offline=dict(lr=3e-4)), tmp_path, tmp_path / "data", **common)
    dirs = {p.name for p in (tmp_path / "checkpoints").iterdir()}
    assert len(dirs) == 4 and first < dirs and changed.key != again.key
    other_data = run_offline("pointmaze", cfg, tmp_path, tmp_path / "data25", workers=1, progress=False,
                             suite_kwargs={"max_episode_steps": 25})
    assert other_data.key not in (again.key, changed.key)  # other episode lengths: other models
    for a, b in zip(again.backbone.parameters(), changed.backbone.parameters()):
        assert a.shape == b.shape
    assert any(not torch.equal(a, b) for a, b in zip(again.backbone.parameters(), changed.backbone.parameters()))
    # every model logs beside its checkpoint, each step once (the rerun that read it back logged nothing)
    assert not (tmp_path / "logs").exists()
    for stage, n in (("pretrain", cfg.offline.pretrain_iterations), ("hypernet", cfg.offline.hypernet_iterations)):
        curves = sorted((tmp_path / "checkpoints").glob(f"{stage}-*/logs/scalars/{stage}/loss.csv"))
        assert len(curves) == 3  # the first, the changed lr and the other episode length
        assert all([row.split(",")[0] for row in c.read_text().split()] == [str(i) for i in range(n)] for c in curves)


def test_the_offline_models_are_their_seeds_whatever_drew_random_numbers_before(tmp_path):
    """Two runs of one command once trained different models: the initial weights came from
    whatever state torch's global generator was left in (imports, collection) before the build."""
    from torchrl_hdt.train.pipeline import run_offline

    cfg = get_training_preset("tiny")
    common = dict(workers=1, progress=False, suite_kwargs={"max_episode_steps": 20})
    first = run_offline("pointmaze", cfg, tmp_path / "a", tmp_path / "data", **common)
    torch.rand(7)  # another history before the second run (its data is already collected)
    again = run_offline("pointmaze", cfg, tmp_path / "b", tmp_path / "data", **common)
    other = run_offline("pointmaze", cfg, tmp_path / "c", tmp_path / "data1", seed=1, **common)
    for module in ("backbone", "hypernet"):
        same = [torch.equal(a, b) for a, b in zip(getattr(first, module).parameters(),
                                                  getattr(again, module).parameters())]
        assert all(same), module
    assert not all(torch.equal(a, b) for a, b in zip(first.backbone.parameters(), other.backbone.parameters()))


def test_cropped_demos_train_their_own_hypernetwork_on_the_shared_dt(tmp_path, monkeypatch):
    from torchrl_hdt.data import sampler as sampler_module
    from torchrl_hdt.train.pipeline import run_offline

    crops = []
    init = sampler_module.MultiTaskSampler.__init__

    def recording_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        crops.append(self.demo_crop)

    monkeypatch.setattr(sampler_module.MultiTaskSampler, "__init__", recording_init)
    cfg = get_training_preset("tiny")
    common = dict(workers=1, progress=False, suite_kwargs={"max_episode_steps": 20})
    whole = run_offline("pointmaze", cfg, tmp_path, tmp_path / "data", **common)
    cropped = run_offline("pointmaze", cfg.replace(offline=dict(hypernet_demo_crop=0.5)), tmp_path, tmp_path / "data",
                          **common)
    assert crops == [0.0, 0.0, 0.0, 0.5]  # (DT, hypernetwork) twice: only the second hypernetwork's demos cropped
    names = sorted(p.name.split("-")[0] for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["hypernet", "hypernet", "pretrain"] and cropped.key != whole.key
    assert not all(torch.equal(a, b) for a, b in zip(whole.hypernet.parameters(), cropped.hypernet.parameters()))


def test_episodes_from_any_start_are_their_own_data_and_models(tmp_path):
    """``data.episode_starts="any"``: the data say so, the models are keyed apart, and the
    default's data directory refuses the other setting instead of mixing the two."""
    from torchrl_hdt.train.pipeline import run_offline

    cfg = get_training_preset("tiny")
    common = dict(workers=1, progress=False, suite_kwargs={"max_episode_steps": 20})
    task = run_offline("pointmaze", cfg, tmp_path, tmp_path / "data", **common)
    anywhere = cfg.replace(data=dict(episode_starts="any"))
    any_ = run_offline("pointmaze", anywhere, tmp_path, tmp_path / "data-any", **common)
    assert any_.key != task.key and any_.dataset.meta["episode_starts"] == "any"
    with pytest.raises(ValueError, match="other settings.*episode_starts"):
        run_offline("pointmaze", anywhere, tmp_path, tmp_path / "data", **common)
