"""The baselines' offline stage and its place in the runner: the DT's training split, resumable,
keyed by what made it; run_adaptation adapts a baseline like any method, with HDT's seeds."""
import dataclasses
import json

import pytest
import torch

from torchrl_hdt.baselines import adapt as baseline_adapt
from torchrl_hdt.baselines.offline import baseline_key, run_baseline_offline
from torchrl_hdt.baselines.specs import get_baseline_preset
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.protocol import episode_seeds, task_splits
from torchrl_hdt.train.runner import TaskResult, run_adaptation

T, TASK = 20, "s3_2-g1_1"
CFG = get_training_preset("tiny").replace(lfo=dict(episodes_per_iteration=2), eval=dict(episodes=2))


def spec(algorithm, **changes):
    return dataclasses.replace(get_baseline_preset(algorithm), hidden=(32,), batch_size=32, updates_per_iteration=3,
                               **changes)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("baselines")


def train(root, algorithm, **kwargs):
    return run_baseline_offline("pointmaze", CFG.replace(model=algorithm), root, root / "data", workers=1,
                                progress=False, suite_kwargs={"max_episode_steps": T},
                                spec=kwargs.pop("spec", spec(algorithm)), **kwargs)


@pytest.fixture(scope="module")
def iql(root):
    return train(root, "iql")


def test_trains_on_the_dts_training_split_with_its_statistics(iql):
    train_tasks = task_splits(iql.suite, CFG.data.validation_tasks)["train"]
    assert iql.splits["train"] == train_tasks and iql.stats["tasks"] == [t.name for t in train_tasks]
    assert torch.allclose(iql.agent.actor.module[0].obs_loc, torch.tensor(iql.stats["obs_loc"]))


def test_a_second_run_resumes_the_finished_stage(root, iql, caplog):
    with caplog.at_level("INFO", logger="torchrl_hdt"):
        again = train(root, "iql")
    assert "iterations in" not in caplog.text and again.key == iql.key
    assert all(torch.equal(a, b) for a, b in zip(again.agent.parameters(), iql.agent.parameters()))


def test_the_key_names_the_spec_and_the_seed(root, iql):
    other = train(root, "iql", spec=spec("iql", actor_lr=1e-3))
    assert other.key != iql.key and (root / "checkpoints" / f"iql-{other.key}" / "offline-iql.pt").is_file()
    train_tasks = iql.splits["train"]
    assert baseline_key(iql.spec, {}, train_tasks, 0) != baseline_key(iql.spec, {}, train_tasks, 1)
    assert baseline_key(iql.spec, {}, train_tasks, 0) != baseline_key(iql.spec, {}, train_tasks[1:], 0)


@pytest.mark.parametrize("setting", ["no-ft", "meta-il", "meta-lfo"])
def test_run_adaptation_adapts_a_baseline_and_resumes(iql, tmp_path, setting):
    results = run_adaptation(iql, CFG.replace(model="iql"), setting, [TASK], [0, 1], tmp_path, progress=False)
    assert [(r.task, r.seed, r.setting) for r in results] == [(TASK, 0, setting), (TASK, 1, setting)]
    for r in results:
        assert 0 <= r.before <= 1 and 0 <= r.after <= 1
        assert TaskResult(**json.loads((tmp_path / TASK / f"seed{r.seed}" / "result.json").read_text())) == r
    if setting == "meta-lfo":
        assert [c[0] for c in results[0].curve] == [2, 4]
    assert run_adaptation(iql, CFG.replace(model="iql"), setting, [TASK], [0, 1], tmp_path, progress=False) == results


def test_evaluation_uses_hdts_episode_seeds(root, tmp_path, monkeypatch):
    bc, seen = train(root, "bc"), []
    real = baseline_adapt.seed_episodes
    monkeypatch.setattr(baseline_adapt, "seed_episodes", lambda env, seeds: (seen.append(list(seeds)), real(env, seeds)))
    run_adaptation(bc, CFG.replace(model="bc"), "meta-il", [TASK], [0, 1], tmp_path, progress=False)
    tid = bc.suite.task(TASK).task_id
    assert seen == [episode_seeds(s, tid, stage, 0, CFG.eval.episodes) for s in (0, 1)
                    for stage in ("eval-before", "eval-after")]


def test_offline_only_baselines_refuse_meta_lfo_before_any_work(root, tmp_path):
    with pytest.raises(ValueError, match="td3bc has no meta-LfO"):
        run_adaptation(train(root, "td3bc"), CFG, "meta-lfo", [TASK], [0], tmp_path, progress=False)
    assert not any(tmp_path.iterdir())


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal of an absent GPU")
@pytest.mark.parametrize("fit", ["baseline", "simpl"])
def test_an_absent_gpu_is_refused_before_any_work(tmp_path, fit):
    from torchrl_hdt.baselines.simpl import run_simpl_offline

    run = run_baseline_offline if fit == "baseline" else run_simpl_offline
    with pytest.raises(ValueError, match="no CUDA device"):
        run("pointmaze", CFG.replace(model="iql" if fit == "baseline" else "simpl", device="cuda"), tmp_path,
            tmp_path / "data", workers=1, progress=False)
    assert not any(tmp_path.iterdir())


def test_the_offline_agent_is_its_seeds_whatever_drew_random_numbers_before(root, iql, tmp_path):
    """A second run directory on the same data, after other random draws, trains the same networks."""
    torch.rand(7)
    again = run_baseline_offline("pointmaze", CFG.replace(model="iql"), tmp_path, root / "data", workers=1,
                                 progress=False, suite_kwargs={"max_episode_steps": T}, spec=spec("iql"))
    assert again.key == iql.key
    assert all(torch.equal(a, b) for a, b in zip(iql.agent.parameters(), again.agent.parameters(), strict=True))


def test_the_agent_lives_on_the_configured_device(iql):
    assert iql.agent.device == torch.device("cpu") and iql.new_agent().device == iql.agent.device
    assert all(p.device.type == "cpu" for p in iql.new_agent().parameters())


def test_cqls_warm_up_may_end_inside_an_iteration(root):
    """3 updates an iteration, warm-up 4: the second iteration's metrics average each actor term
    over the updates that had it (they once raised a KeyError)."""
    assert CFG.offline.pretrain_iterations >= 2
    cql = train(root, "cql", spec=spec("cql", bc_warmup=4))
    assert cql.agent.updates == 3 * CFG.offline.pretrain_iterations and cql.key != train(root, "cql").key
