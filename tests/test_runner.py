"""run_adaptation: every setting end to end (tiny), resume, distinct seeds, the reward-only rule."""
import dataclasses
import json
import sys

import pytest
import torch
from torchrl.envs.transforms import ExcludeTransform

from torchrl_hdt.collectors.online import make_rollout_env
from torchrl_hdt.envs import suite as suite_module
from torchrl_hdt.train import adapt, demo_without_actions, get_training_preset, meta_lfo, prepare_adaptation
from torchrl_hdt.train.pipeline import run_offline
from torchrl_hdt.train.runner import TaskResult, adaptation_dir, run_adaptation
from torchrl_hdt.train.selection import rule_settings

T = 20
TASK = "s3_2-g1_1"
CFG = get_training_preset("tiny").replace(lfo=dict(episodes_per_iteration=2), eval=dict(episodes=2))


@pytest.fixture(scope="module")
def offline(tmp_path_factory):
    root = tmp_path_factory.mktemp("offline")
    return run_offline("pointmaze", CFG, root, root / "data", workers=1, progress=False,
                       suite_kwargs={"max_episode_steps": T})


@pytest.mark.parametrize("setting", ["no-ft", "meta-il", "meta-lfo"])
def test_every_setting_runs_and_resumes(offline, tmp_path, setting):
    kwargs = dict(il_curve=[1]) if setting == "meta-il" else {}
    results = run_adaptation(offline, CFG, setting, [TASK], [0, 1], tmp_path, progress=False, **kwargs)
    assert [(r.task, r.seed, r.setting) for r in results] == [(TASK, 0, setting), (TASK, 1, setting)]
    for r in results:
        assert 0 <= r.before <= 1 and 0 <= r.after <= 1
        stored = json.loads((tmp_path / TASK / f"seed{r.seed}" / "result.json").read_text())
        assert TaskResult(**stored) == r
    if setting == "meta-lfo":
        assert [c[0] for c in results[0].curve] == [2, 4]  # online episodes after each iteration
        assert [p["episodes"] for p in results[0].online] == [2, 4]
        assert all({"return", "updates", "loss", "selected"} <= set(p) for p in results[0].online)
    else:
        assert results[0].online == []
    if setting == "meta-il":
        assert [c[0] for c in results[0].curve] == [0, 1, CFG.il.iterations]
    if setting == "no-ft":
        assert all(r.before == r.after for r in results)
    again = run_adaptation(offline, CFG, setting, [TASK], [0, 1], tmp_path, progress=False, **kwargs)
    assert again == results  # finished (task, seed)s are read back, not rerun


def test_no_two_episodes_of_a_run_share_a_seed(offline, tmp_path, monkeypatch):
    seeds = []
    seed_episodes = suite_module.seed_episodes

    def recording(env, values):
        seeds.extend(values)
        seed_episodes(env, values)

    monkeypatch.setattr(adapt, "seed_episodes", recording)
    monkeypatch.setattr(sys.modules["torchrl_hdt.train.evaluate"], "seed_episodes", recording)
    for setting in ("meta-il", "meta-lfo"):
        run_adaptation(offline, CFG, setting, [TASK, "s3_4-g4_6"], [0, 1, 2], tmp_path / setting, progress=False)
    # per (task, seed): meta-IL 2 evaluations; meta-LfO 2 evaluations and 2 iterations; 2 envs each
    assert len(seeds) == 2 * 3 * 2 * (2 + 4)
    lfo = seeds[2 * 3 * 2 * 2:]
    assert len(set(lfo)) == len(lfo)  # within one setting's run every episode is new
    il = seeds[:2 * 3 * 2 * 2]
    assert len(set(il)) == len(il)


def test_bad_arguments_fail_before_any_work(offline, tmp_path):
    for kwargs, match in [(dict(setting="meta-rl"), "setting"), (dict(seeds=[0, 0]), "seeds"),
                          (dict(seeds=[-1]), "seeds"), (dict(init="zeros"), "init"),
                          (dict(tasks=[TASK, TASK]), "repeat"), (dict(tasks=["s9_9-g9_9"]), "unknown task")]:
        args = dict(setting="meta-lfo", tasks=[TASK], seeds=[0], init="hypernet") | kwargs
        with pytest.raises(ValueError, match=match):
            run_adaptation(offline, CFG, args["setting"], args["tasks"], args["seeds"], tmp_path, init=args["init"])
    assert not any(tmp_path.iterdir())


def test_settings_added_later_are_left_out_of_the_keys_at_the_value_earlier_results_ran(offline, tmp_path,
                                                                                        monkeypatch):
    import torchrl_hdt.train.runner as runner
    from torchrl_hdt.train.protocol import settings_key

    hashed = []
    monkeypatch.setattr(runner, "settings_key", lambda *parts: (hashed.append(parts[1]), settings_key(*parts))[1])
    adaptation_dir(tmp_path, offline, CFG, "meta-lfo")
    adaptation_dir(tmp_path, offline, CFG.replace(lfo=dict(returns_to_go="collected")), "meta-lfo")
    assert not set(runner.LFO_ADDED) & set(hashed[0]["lfo"])
    assert hashed[1]["lfo"]["returns_to_go"] == "collected" and "exploration" not in hashed[1]["lfo"]
    # offline settings keyed by the offline key (where they are off the paper's) are not hashed twice
    assert not {"hypernet_demos", "hypernet_demo_crop", "lr_schedule"} & set(hashed[0]["offline"])
    assert set(runner.LFO_ADDED) <= {f.name for f in dataclasses.fields(CFG.lfo)}
    assert all(getattr(CFG.lfo, k) == v for k, v in runner.LFO_ADDED.items())  # the defaults


def test_adaptation_dir_names_the_settings(offline, tmp_path):
    a = adaptation_dir(tmp_path, offline, CFG, "meta-lfo")
    assert a == adaptation_dir(tmp_path, offline, CFG.replace(), "meta-lfo")
    assert a != adaptation_dir(tmp_path, offline, CFG.replace(lfo=dict(eps=0.5)), "meta-lfo")
    assert a != adaptation_dir(tmp_path, offline, CFG, "meta-lfo", init="random")
    # how many processes step the episodes changes no result
    assert a == adaptation_dir(tmp_path, offline, CFG.replace(lfo=dict(collector_workers=2)), "meta-lfo")
    # the hypernetwork's demonstrations are in the offline key (test_methods), not named twice
    assert a == adaptation_dir(tmp_path, offline, CFG.replace(offline=dict(hypernet_demos="demos+episodes")), "meta-lfo")
    assert a == adaptation_dir(tmp_path, offline, CFG.replace(offline=dict(hypernet_demo_crop=0.5)), "meta-lfo")
    assert a == adaptation_dir(tmp_path, offline, CFG.replace(offline=dict(lr_schedule="cosine")), "meta-lfo")
    assert a != adaptation_dir(tmp_path, offline, CFG.replace(offline=dict(batch_per_task=3)), "meta-lfo")
    # settings added later leave the keys of the results made before them (at their defaults)
    for changed in (dict(exploration="gaussian"), dict(noise_std=0.5), dict(returns_to_go="collected"),
                    dict(exploration="gaussian", noise_correlation=0.9)):
        assert a != adaptation_dir(tmp_path, offline, CFG.replace(lfo=changed), "meta-lfo"), changed
    # a setting's key leaves out the other setting's group: sweeps reuse what they do not change
    il = CFG.replace(il=dict(iterations=7))
    assert a == adaptation_dir(tmp_path, offline, il, "meta-lfo")
    assert adaptation_dir(tmp_path, offline, CFG, "meta-il") != adaptation_dir(tmp_path, offline, il, "meta-il")
    assert adaptation_dir(tmp_path, offline, CFG, "no-ft") == adaptation_dir(tmp_path, offline, il.replace(lfo=dict(eps=0.5)), "no-ft")
    assert adaptation_dir(tmp_path, offline, CFG, "no-ft") != adaptation_dir(tmp_path, offline, CFG.replace(eval=dict(episodes=3)), "no-ft")


def test_collector_workers_setting_reaches_meta_lfo(offline, tmp_path, monkeypatch):
    """lfo.collector_workers=2 runs the online episodes over TorchRL's MultiSyncCollector (the
    runner's own env batch is not passed down) and collects the single-process episodes."""
    cfg = CFG.replace(lfo=dict(episodes_per_iteration=3, greedy_episodes=1))
    one = run_adaptation(offline, cfg, "meta-lfo", [TASK], [0], tmp_path / "1", progress=False)
    made, make = [], adapt.make_multi_collector
    monkeypatch.setattr(adapt, "make_multi_collector", lambda envs, *a, **k: made.append(len(envs)) or make(envs, *a, **k))
    two = run_adaptation(offline, cfg.replace(lfo=dict(collector_workers=2)), "meta-lfo", [TASK], [0],
                         tmp_path / "2", progress=False)
    assert made == [2]  # one MultiSyncCollector of 2 workers for the whole run
    assert [c[0] for c in two[0].curve] == [3, 6]
    assert one[0].curve == two[0].curve and one[0].first_success == two[0].first_success
    with pytest.raises(ValueError, match="collector_workers"):
        CFG.replace(lfo=dict(collector_workers=0))


def test_reward_only_rule_never_reads_success(offline, tmp_path, monkeypatch):
    """The default rule trains on an env whose episodes carry no ("next", "success") at all, under a
    success criterion that, like Meta-World's, needs that signal."""
    monkeypatch.setattr(type(offline.suite), "episode_success",
                        lambda self, reward, success: success.squeeze(-1).sum(-1) > 5)
    cfg = CFG.replace(lfo=dict(rule_settings("reward", CFG.lfo.episodes_per_iteration), iterations=3))
    demo = demo_without_actions(offline.dataset.demos(TASK)[0])
    env = make_rollout_env(offline.suite, TASK, cfg.lfo.episodes_per_iteration, float(demo["return_to_go"][0]))
    env.append_transform(ExcludeTransform("success"))
    adaptation = prepare_adaptation(offline.spec, offline.backbone, offline.hypernet, demo)
    psi = [p.detach().clone() for p in adaptation.parameters()]
    out = meta_lfo(adaptation, offline.suite, TASK, demo, cfg, tmp_path, env=env, progress=False)
    assert len(out["history"]) == 3
    assert all(h["success_rate"] is None for h in out["history"])  # not even for bookkeeping
    assert sum(h["updates"] for h in out["history"]) > 0 or all(h["selected"] == 0 for h in out["history"])
    if any(h["updates"] for h in out["history"]):
        assert any(not torch.equal(a, b) for a, b in zip(psi, adaptation.parameters()))
    # a privileged rule on the same env needs the signal the reward-only rule never read
    with pytest.raises(ValueError, match="success"):
        meta_lfo(prepare_adaptation(offline.spec, offline.backbone, offline.hypernet, demo), offline.suite,
                 TASK, demo, cfg.replace(lfo=rule_settings("success", 2)), tmp_path / "s", env=env, progress=False)
    env.close()


def test_videos_and_key_frames_before_and_after_adaptation(offline, tmp_path):
    (r,) = run_adaptation(offline, CFG, "meta-il", [TASK], [0], tmp_path, progress=False, videos=1)
    videos = sorted(p.stem for p in (tmp_path / "logs" / "videos").iterdir())
    assert videos == [f"meta-il-{TASK}-seed0-after_0", f"meta-il-{TASK}-seed0-before_0"]
    frames = {w: torch.load(tmp_path / TASK / "seed0" / f"frames-{w}.pt") for w in ("before", "after")}
    assert all(f.shape[:2] == (1, 6) and f.shape[-1] == 3 and f.dtype == torch.uint8 for f in frames.values())
    assert list((tmp_path / "logs" / "scalars").rglob("*.csv"))  # the default CSV logger got the stage's metrics
    with pytest.raises(ValueError, match="videos must be an integer >= 0"):
        run_adaptation(offline, CFG, "no-ft", [TASK], [0], tmp_path / "bad", videos=-1)


def test_videos_are_for_the_dt_methods_only(tmp_path):
    with pytest.raises(ValueError, match="videos are recorded for the DT-based methods only, not object"):
        run_adaptation(object(), CFG, "no-ft", [], [0], tmp_path, videos=1)


def test_a_stored_result_of_other_models_under_the_same_key_is_refused(offline, tmp_path):
    """A checkpoint retrained under its key (another machine, thread count or precision) is another
    model: results measured on the old one are not read back as the new one's."""
    from torchrl_hdt.train.provenance import models_digest

    first = run_adaptation(offline, CFG, "no-ft", [TASK], [0], tmp_path, progress=False)
    assert first[0].models == models_digest(offline.provenance) != ""
    assert set(offline.provenance) == set(offline.seconds)  # the DT's and the hypernetwork's stages
    path = tmp_path / TASK / "seed0" / "result.json"
    stored = json.loads(path.read_text())
    path.write_text(json.dumps({**stored, "models": "0123456789ab"}))
    with pytest.raises(ValueError, match="measured on other models"):
        run_adaptation(offline, CFG, "no-ft", [TASK], [0], tmp_path, progress=False)
    path.write_text(json.dumps({**stored, "models": ""}))  # stored before the digest was kept: read back
    assert run_adaptation(offline, CFG, "no-ft", [TASK], [0], tmp_path, progress=False)[0].before == first[0].before
