"""meta-IL / meta-LfO on the real PointMaze suite with short episodes."""

import pytest
import torch

from torchrl_hdt.data.collect import collect
from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.collectors import OnlineEpisodeBuffer
from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.presets import build_model, get_model
from torchrl_hdt.train import (demo_without_actions, get_training_preset, meta_il, meta_lfo,
                               prepare_adaptation, set_normalization)
from torchrl_hdt.train.learner import Learner
from torchrl_hdt.train.stage import Stage

T = 30
TEST_TASK = "s3_2-g1_1"
CFG = get_training_preset("tiny").replace(lfo=dict(iterations=3, episodes_per_iteration=2, updates_per_iteration=2),
                                          checkpoint_interval=1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    collect("pointmaze", root, episodes=2, demos=1, tasks=["s3_3-g1_1", TEST_TASK],
            suite_kwargs={"max_episode_steps": T}, progress=False)
    dataset = ExpertDataset(root)
    suite = get_suite("pointmaze", max_episode_steps=T)
    spec = get_model("hdt-small")
    backbone, hypernet = build_model(spec, suite.obs_dim, suite.act_dim)
    set_normalization(dataset, backbone, hypernet)
    return suite, dataset, spec, backbone, hypernet


def snapshot(*modules):
    return [{k: v.clone() for k, v in m.state_dict().items()} for m in modules]


def assert_same(a, b):
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            assert torch.equal(x[k], y[k]), k


def test_meta_lfo_changes_only_the_adapters_and_never_reads_demo_actions(setup, tmp_path):
    suite, dataset, spec, backbone, hypernet = setup
    frozen = snapshot(backbone, hypernet)
    demo = dataset.demos(TEST_TASK)[0]
    with pytest.raises(ValueError, match="actions"):
        meta_lfo(prepare_adaptation(spec, backbone, hypernet, demo), suite, TEST_TASK, demo, CFG, tmp_path)
    lfo_demo = demo_without_actions(demo)
    assert "action" not in lfo_demo.keys()
    adaptation = prepare_adaptation(spec, backbone, hypernet, lfo_demo)
    dt = adaptation.actor.module
    base = {k: v.clone() for k, v in dt.state_dict().items() if ".adapter." not in k}
    psi = [p.clone() for p in adaptation.parameters()]
    out = meta_lfo(adaptation, suite, TEST_TASK, lfo_demo, CFG, tmp_path, progress=False)
    assert len(out["history"]) == 3 and all(len(h["success"]) == 2 for h in out["history"])
    for k, v in dt.state_dict().items():
        if k in base:
            assert torch.equal(v, base[k]), k
    assert any(not torch.equal(a, b) for a, b in zip(psi, adaptation.parameters()))
    assert_same(frozen, snapshot(backbone, hypernet))  # the pre-trained models are untouched


def test_meta_lfo_resume_equals_uninterrupted(setup, tmp_path, monkeypatch):
    suite, dataset, spec, backbone, hypernet = setup
    demo = demo_without_actions(dataset.demos(TEST_TASK)[0])

    def run(directory):
        adaptation = prepare_adaptation(spec, backbone, hypernet, demo)
        out = meta_lfo(adaptation, suite, TEST_TASK, demo, CFG, directory, seed=1, progress=False)
        return [p.detach().clone() for p in adaptation.parameters()], out["history"]

    ref, ref_hist = run(tmp_path / "a")
    calls = {"n": 0}
    update = Learner.update

    def dying_update(self, batch):
        calls["n"] += 1
        if calls["n"] == 4:  # in the second iteration
            raise KeyboardInterrupt
        return update(self, batch)

    monkeypatch.setattr(Learner, "update", dying_update)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b")
    monkeypatch.setattr(Learner, "update", update)
    resumed, hist = run(tmp_path / "b")
    for a, b in zip(ref, resumed):
        assert torch.equal(a, b)
    assert [h["success"] for h in hist] == [h["success"] for h in ref_hist]
    assert [h["loss"] for h in hist] == [h["loss"] for h in ref_hist]


def test_meta_lfo_over_two_collector_workers_collects_the_single_process_episodes(setup, tmp_path, monkeypatch):
    """3 envs (1 greedy) split 2 + 1 over TorchRL's MultiSyncCollector, interrupted in its second
    iteration and resumed: the env seeds and the ε-greedy draws are those of one process, so
    everything random is equal exactly; the DT's actions differ in the last bits only (its matmuls
    run on batches of 2 and 1 instead of 3)."""
    suite, dataset, spec, backbone, hypernet = setup
    demo = demo_without_actions(dataset.demos(TEST_TASK)[0])
    cfg = CFG.replace(lfo=dict(iterations=2, episodes_per_iteration=3, greedy_episodes=1))
    update, calls = Learner.update, {"n": 0}

    def dying_update(self, batch):
        calls["n"] += 1
        if calls["n"] == cfg.lfo.updates_per_iteration + 1:  # the second iteration, after its rollouts
            raise KeyboardInterrupt
        return update(self, batch)

    runs = []
    for workers in (1, 2):
        adaptation = prepare_adaptation(spec, backbone, hypernet, demo)
        if workers > 1:
            monkeypatch.setattr(Learner, "update", dying_update)
            with pytest.raises(KeyboardInterrupt):
                meta_lfo(adaptation, suite, TEST_TASK, demo, cfg, tmp_path / "2", seed=1, progress=False,
                         collector_workers=2)
            monkeypatch.setattr(Learner, "update", update)
            adaptation = prepare_adaptation(spec, backbone, hypernet, demo)
        out = meta_lfo(adaptation, suite, TEST_TASK, demo, cfg, tmp_path / str(workers), seed=1, progress=False,
                       collector_workers=workers)
        buffer = OnlineEpisodeBuffer(6, T)
        assert Stage("meta_lfo", tmp_path / str(workers), cfg.lfo.iterations).load({"buffer": buffer})["done"]
        runs.append((buffer.episodes, out["history"], [p.detach().clone() for p in adaptation.parameters()]))
    (one, hist1, psi1), (multi, hist2, psi2) = runs
    assert one.shape == multi.shape == (6, T)
    assert one["explored"].any() and not one["explored"][[0, 3]].any()  # env 0 of each iteration is greedy
    for key in ("explored", ("next", "reward"), ("next", "success"), ("next", "done")):
        assert torch.equal(one[key], multi[key]), key
    assert torch.equal(one["observation"][:, 0], multi["observation"][:, 0])  # the same episode starts
    for key in ("observation", "action", "return_to_go"):
        torch.testing.assert_close(multi[key], one[key], rtol=1e-4, atol=1e-5, msg=str(key))
    assert [h["success"] for h in hist1] == [h["success"] for h in hist2]
    for a, b in zip(psi1, psi2):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="collector_workers"):
        meta_lfo(adaptation, suite, TEST_TASK, demo, cfg, tmp_path / "x", collector_workers=2, env=object())


def test_meta_il_needs_actions_and_trains_only_psi(setup, tmp_path):
    suite, dataset, spec, backbone, hypernet = setup
    demo = dataset.demos(TEST_TASK)[0]
    adaptation = prepare_adaptation(spec, backbone, hypernet, demo)
    with pytest.raises(ValueError, match="actions"):
        meta_il(adaptation, demo_without_actions(demo), CFG, tmp_path)
    frozen = snapshot(backbone, hypernet)
    psi = [p.clone() for p in adaptation.parameters()]
    meta_il(adaptation, demo, CFG, tmp_path, progress=False)
    assert any(not torch.equal(a, b) for a, b in zip(psi, adaptation.parameters()))
    assert_same(frozen, snapshot(backbone, hypernet))


@pytest.mark.parametrize("preset,init,n_params", [
    ("hdt-small", "hypernet", 13_056), ("hdt-small", "random", 13_056), ("dt", None, None),
    ("hdt-ia3", "hypernet", 3 * 4 * 512), ("pdt", None, min(T, 150) * 7)])
def test_what_each_baseline_fine_tunes(setup, preset, init, n_params):
    suite, dataset, _, _, _ = setup
    spec = get_model(preset)
    backbone, hypernet = build_model(spec, suite.obs_dim, suite.act_dim)
    demo = dataset.demos(TEST_TASK)[0]
    adaptation = prepare_adaptation(spec, backbone, hypernet, demo, init=init or "hypernet")
    n = sum(p.numel() for p in adaptation.parameters())
    assert n == (n_params if n_params is not None else sum(p.numel() for p in backbone.parameters()))
    td = dataset.episodes("s3_3-g1_1")[:2, :CFG.context].to_tensordict()
    td["mask"] = torch.ones(2, CFG.context, dtype=torch.bool)
    assert adaptation.actor(td)["action_pred"].shape == (2, CFG.context, 2)


def test_meta_lfo_imitates_exploration_only_in_successful_episodes(setup, tmp_path, monkeypatch):
    from torchrl_hdt.collectors.online import OnlineEpisodeBuffer

    suite, dataset, spec, backbone, hypernet = setup
    demo = demo_without_actions(dataset.demos(TEST_TASK)[0])
    drawn = []
    sample = OnlineEpisodeBuffer.sample_windows
    monkeypatch.setattr(OnlineEpisodeBuffer, "sample_windows",
                        lambda self, *a: (drawn.append((self.episodes["explored"].clone(), a[-1].clone())),
                                          sample(self, *a))[1])
    # episode 0 of every iteration "succeeds", episode 1 does not
    monkeypatch.setattr(type(suite), "episode_success",
                        lambda self, r, s: torch.tensor([True, False]).repeat(r.shape[0] // 2))
    cfg = CFG.replace(lfo=dict(imitate_exploration="successful", eps=0.5))
    meta_lfo(prepare_adaptation(spec, backbone, hypernet, demo), suite, TEST_TASK, demo, cfg, tmp_path,
             progress=False)
    assert len(drawn) == CFG.lfo.iterations * CFG.lfo.updates_per_iteration
    for explored, targets in drawn:
        explored = explored.squeeze(-1)
        assert explored[1::2].any()
        assert targets[0::2].all()  # the successful episodes' random actions are targets
        assert torch.equal(targets[1::2], ~explored[1::2])  # the failed ones' are context only
    with pytest.raises(ValueError, match="lfo.imitate_exploration"):
        CFG.replace(lfo=dict(imitate_exploration="some"))


@pytest.mark.parametrize("succeeded, updates", [([False, False], 0),
                                                ([False, True], CFG.lfo.updates_per_iteration)])
def test_meta_lfo_trains_only_on_successful_episodes(setup, tmp_path, monkeypatch, succeeded, updates):
    from torchrl_hdt.collectors.online import OnlineEpisodeBuffer

    suite, dataset, spec, backbone, hypernet = setup
    demo = demo_without_actions(dataset.demos(TEST_TASK)[0])
    drawn = []
    sample = OnlineEpisodeBuffer.sample_windows
    monkeypatch.setattr(OnlineEpisodeBuffer, "sample_windows",
                        lambda self, *a: (drawn.append(a[-2].clone()), sample(self, *a))[1])
    monkeypatch.setattr(type(suite), "episode_success",
                        lambda self, r, s: torch.tensor(succeeded).repeat(r.shape[0] // 2))
    adaptation = prepare_adaptation(spec, backbone, hypernet, demo)
    before = snapshot(adaptation.trained)
    out = meta_lfo(adaptation, suite, TEST_TASK, demo, CFG.replace(lfo=dict(train_on="successful")), tmp_path,
                   progress=False)
    assert [h["updates"] for h in out["history"]] == [updates] * CFG.lfo.iterations
    assert len(drawn) == updates * CFG.lfo.iterations
    for where in drawn:  # only the episodes flagged successful, never a failed one
        assert torch.equal(where, torch.tensor(succeeded).repeat(where.numel() // 2))
    after = snapshot(adaptation.trained)[0]
    changed = any(not torch.equal(before[0][k], after[k]) for k in after)
    assert changed == (updates > 0)
    with pytest.raises(ValueError, match="lfo.train_on"):
        CFG.replace(lfo=dict(train_on="best"))


def test_meta_lfo_improving_trains_on_successes_at_least_as_good_as_the_greedy_policy(
        setup, tmp_path, monkeypatch):
    from torchrl_hdt.collectors.online import OnlineEpisodeBuffer

    suite, dataset, spec, backbone, hypernet = setup
    demo = demo_without_actions(dataset.demos(TEST_TASK)[0])
    returns = iter([[5.0, 3.0, 7.0], [2.0, 2.0, 1.0], [9.0, 4.0, 9.0]])  # env 0: greedy
    explored, drawn = [], []
    extend, sample = OnlineEpisodeBuffer.extend, OnlineEpisodeBuffer.sample_windows

    def fake_extend(self, episodes):  # episodes whose returns are known
        reward = torch.zeros_like(episodes["next", "reward"])
        reward[:, 0, 0] = torch.tensor(next(returns))
        episodes.set(("next", "reward"), reward)
        episodes.set(("next", "episode_reward"), reward.cumsum(-2))  # as the env's RewardSum sums them
        explored.append(episodes["explored"].reshape(3, -1).any(-1))
        extend(self, episodes)

    monkeypatch.setattr(OnlineEpisodeBuffer, "extend", fake_extend)
    monkeypatch.setattr(OnlineEpisodeBuffer, "sample_windows",
                        lambda self, *a: (drawn.append(a[-2].clone()), sample(self, *a))[1])
    monkeypatch.setattr(type(suite), "episode_success", lambda self, r, s: torch.ones(r.shape[0], dtype=torch.bool))
    cfg = CFG.replace(lfo=dict(train_on="improving", episodes_per_iteration=3, greedy_episodes=1))
    out = meta_lfo(prepare_adaptation(spec, backbone, hypernet, demo), suite, TEST_TASK, demo, cfg,
                   tmp_path, progress=False)
    assert [h["greedy_return"] for h in out["history"]] == [5.0, 2.0, 9.0]
    assert [e[0].item() for e in explored] == [False] * 3  # the greedy env never explores
    expected = [[1, 0, 1], [1, 1, 1, 1, 1, 0], [0, 0, 0, 0, 0, 0, 1, 0, 1]]
    n = cfg.lfo.updates_per_iteration
    assert [w.int().tolist() for w in drawn] == [e for e in expected for _ in range(n)]
    for bad in (dict(greedy_episodes=0), dict(greedy_episodes=3)):
        with pytest.raises(ValueError, match="lfo.greedy_episodes"):
            cfg.replace(lfo=bad)


def _lfo_scored(setup, monkeypatch, directory, config, greedy_returns, die_at=None):
    """meta-LfO on TEST_TASK whose greedy env 0 returns ``greedy_returns[i]`` in the i-th iteration
    collected; ``die_at``: the update call interrupted. Returns the output, the adapters each
    iteration's episodes ran (measured before its updates) and the final adapters."""
    suite, dataset, spec, backbone, hypernet = setup
    demo = demo_without_actions(dataset.demos(TEST_TASK)[0])
    extend, update = OnlineEpisodeBuffer.extend, Learner.update
    adaptation = prepare_adaptation(spec, backbone, hypernet, demo)
    measured, calls = [], {"n": 0}

    def fake_extend(self, episodes):  # env 0 (greedy) returns what the test says
        reward = torch.zeros_like(episodes["next", "reward"])
        reward[0, 0, 0] = greedy_returns[len(measured)]
        episodes.set(("next", "reward"), reward)
        episodes.set(("next", "episode_reward"), reward.cumsum(-2))
        measured.append([p.detach().clone() for p in adaptation.parameters()])
        extend(self, episodes)

    def dying_update(self, batch):
        calls["n"] += 1
        if calls["n"] == die_at:
            raise KeyboardInterrupt
        return update(self, batch)

    monkeypatch.setattr(OnlineEpisodeBuffer, "extend", fake_extend)
    monkeypatch.setattr(Learner, "update", dying_update)
    try:
        out = meta_lfo(adaptation, suite, TEST_TASK, demo, config, directory, seed=2, progress=False)
    finally:
        monkeypatch.setattr(OnlineEpisodeBuffer, "extend", extend)
        monkeypatch.setattr(Learner, "update", update)
    return out, measured, [p.detach().clone() for p in adaptation.parameters()]


def test_meta_lfo_keep_best_ends_on_the_adapters_whose_greedy_episodes_returned_most(setup, tmp_path, monkeypatch):
    """``lfo.keep_best``: every iteration's greedy episode scores the adapters it ran (before that
    iteration's updates); the stage ends on the best ones, also when it was interrupted and resumed."""
    greedy_returns = [5.0, 9.0, 2.0]  # iteration 1's adapters (after iteration 0's updates) are the best
    cfg = CFG.replace(lfo=dict(keep_best=True, episodes_per_iteration=3, greedy_episodes=1))

    def run(directory, config, die_at=None):
        return _lfo_scored(setup, monkeypatch, directory, config, greedy_returns, die_at)

    out, measured, final = run(tmp_path / "kept", cfg)
    assert [h["best_return"] for h in out["history"]] == [5.0, 9.0, 9.0]
    assert all(torch.equal(a, b) for a, b in zip(final, measured[1]))
    assert any(not torch.equal(a, b) for a, b in zip(measured[1], measured[2]))  # the updates moved them
    n = cfg.lfo.updates_per_iteration
    assert [h["updates"] for h in out["history"]] == [n, n, 0]  # no greedy episode would measure the last ones
    plain_out, plain_measured, plain = run(tmp_path / "plain", cfg.replace(lfo=dict(keep_best=False)))
    assert any(not torch.equal(a, b) for a, b in zip(plain, plain_measured[1]))  # without it: the last update's
    assert [h["updates"] for h in plain_out["history"]] == [n, n, n]
    with pytest.raises(KeyboardInterrupt):  # in the second iteration, after its greedy episode was measured
        run(tmp_path / "resumed", cfg, die_at=n + 1)
    del greedy_returns[:1]  # the resumed stage collects iterations 1 and 2
    resumed, _, final_resumed = run(tmp_path / "resumed", cfg)
    assert [h["best_return"] for h in resumed["history"]] == [5.0, 9.0, 9.0]
    assert all(torch.equal(a, b) for a, b in zip(final_resumed, final))
    with pytest.raises(ValueError, match="lfo.keep_best"):
        cfg.replace(lfo=dict(greedy_episodes=0))


def test_meta_lfo_keep_best_ties_later_keeps_updates_no_greedy_return_told_apart(setup, tmp_path, monkeypatch):
    """``lfo.keep_best_ties="later"``: on a sparse reward whose greedy episodes all return 0 the
    stage ends on the latest measured adapters (iteration 1's, after iteration 0's updates); the
    default ties keep the generated ones; a worse score is never kept either way."""
    cfg = CFG.replace(lfo=dict(keep_best=True, episodes_per_iteration=3, greedy_episodes=1))
    _, measured, final = _lfo_scored(setup, monkeypatch, tmp_path / "earlier", cfg, [0.0, 0.0, 0.0])
    assert all(torch.equal(a, b) for a, b in zip(final, measured[0]))
    later_cfg = cfg.replace(lfo=dict(keep_best_ties="later"))
    later, measured, final = _lfo_scored(setup, monkeypatch, tmp_path / "later", later_cfg, [0.0, 0.0, -1.0])
    assert all(torch.equal(a, b) for a, b in zip(final, measured[1]))
    assert any(not torch.equal(a, b) for a, b in zip(measured[0], measured[1]))  # iteration 0's updates ran
    assert [h["best_return"] for h in later["history"]] == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="lfo.keep_best_ties"):
        CFG.replace(lfo=dict(keep_best_ties="later"))  # without lfo.keep_best it would do nothing


def test_meta_lfo_gaussian_exploration_trains_on_the_collected_returns_to_go(setup, tmp_path, monkeypatch):
    """``lfo.exploration="gaussian"`` perturbs every step of the exploring envs (all flagged), and
    ``lfo.returns_to_go="collected"`` trains on the conditioning the rollouts saw (TorchRL's
    ``TargetReturn``: the demo's return less the rewards so far), not the relabeled returns."""
    from torchrl_hdt.collectors.online import OnlineEpisodeBuffer

    suite, dataset, spec, backbone, hypernet = setup
    demo = demo_without_actions(dataset.demos(TEST_TASK)[0])
    collected, stored = [], []
    extend, sample = OnlineEpisodeBuffer.extend, OnlineEpisodeBuffer.sample_windows

    def rewarded_extend(self, episodes):  # rewards on every step (the short episodes reach no goal)
        reward = torch.rand_like(episodes["next", "reward"])
        episodes.set(("next", "reward"), reward)
        episodes.set(("next", "episode_reward"), reward.cumsum(-2))  # as the env's RewardSum sums them
        collected.append(episodes["return_to_go"].clone())
        extend(self, episodes)

    monkeypatch.setattr(OnlineEpisodeBuffer, "extend", rewarded_extend)
    monkeypatch.setattr(OnlineEpisodeBuffer, "sample_windows",
                        lambda self, *a: (stored.append(self.episodes.clone()), sample(self, *a))[1])
    cfg = CFG.replace(lfo=dict(exploration="gaussian", noise_std=0.3, noise_correlation=0.5, returns_to_go="collected",
                               train_on="top", imitate_exploration="selected", episodes_per_iteration=3,
                               greedy_episodes=1))
    out = meta_lfo(prepare_adaptation(spec, backbone, hypernet, demo), suite, TEST_TASK, demo, cfg, tmp_path,
                   progress=False)
    assert sum(h["updates"] for h in out["history"]) > 0
    episodes = stored[-1]
    explored = episodes["explored"].squeeze(-1)
    assert not explored[0::3].any() and explored[1::3].all() and explored[2::3].all()
    rtg = episodes["return_to_go"]
    assert torch.equal(rtg, torch.cat(collected)) and (rtg[:, 0, 0] == float(demo["return_to_go"][0])).all()
    reward = episodes["next", "reward"]
    assert not torch.allclose(rtg, reward.flip(1).cumsum(1).flip(1))  # what relabeling would have written
    with pytest.raises(ValueError, match="lfo.exploration"):
        CFG.replace(lfo=dict(exploration="ou"))
    with pytest.raises(ValueError, match="lfo.noise_std"):
        CFG.replace(lfo=dict(noise_std=-1.0))
