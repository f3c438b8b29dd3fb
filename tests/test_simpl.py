"""SiMPL: its losses learn on a fixed batch, the hierarchical policy, both offline stages and the
online fine-tuning through the runner (PointMaze, seconds), which changes only the high-level
actor and critics, resumes (setting meta-training of shorter skills aside), and refuses meta-IL
and bad input."""
import shutil

import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.baselines.simpl import (HighLevelLearner, expert_transitions, high_level_transitions,
                                         run_simpl_offline, sample_windows, set_regulariser, with_task_embedding)
from torchrl_hdt.baselines.simpl_adapt import SimplAdaptation
from torchrl_hdt.baselines.simpl_networks import (RegularisedNormal, SkillModel, SkillPolicy, TaskEncoder,
                                                  make_high_level_actor, skill_params)
from torchrl_hdt.baselines.simpl_specs import SimplSpec, get_simpl_preset
from torchrl_hdt.collectors.online import make_rollout_env
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.methods import get_method
from torchrl_hdt.train.runner import run_adaptation
from torchrl_hdt.train.stage import Stage

T, TASK, OBS, ACT = 20, "s3_2-g1_1", 4, 2
CFG = get_training_preset("tiny").replace(model="simpl", lfo=dict(episodes_per_iteration=2, greedy_episodes=1),
                                          eval=dict(episodes=2), device="cpu")
SPEC = SimplSpec(horizon=4, skill_dim=3, task_dim=2, hidden=(32,), batch_size=32, batch_per_task=4,
                 context_size=4, updates_per_iteration=3)


def transitions(n=64, spec=SPEC, regulariser_loc=0.0):
    g = torch.Generator().manual_seed(0)
    data = TensorDict({"observation": torch.randn(n, OBS, generator=g),
                       "action": torch.randn(n, spec.skill_dim, generator=g),
                       ("next", "observation"): torch.randn(n, OBS, generator=g),
                       ("next", "reward"): torch.rand(n, 1, generator=g),
                       ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
                       ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
    return set_regulariser(data, lambda s: (torch.full((len(s), spec.skill_dim), regulariser_loc),
                                            torch.full((len(s), spec.skill_dim), 0.5)))


def test_the_preset_and_bad_settings():
    spec = get_simpl_preset("simpl")
    assert (spec.horizon, spec.skill_dim, spec.task_dim, spec.finetune_lr) == (10, 10, 5, 5e-5)
    assert (spec.target_kl, spec.finetune_target_kl) == (0.5, 1.0)  # SiMPL's maze settings
    with pytest.raises(ValueError, match="unknown SiMPL preset 'spirl'; available: simpl"):
        get_simpl_preset("spirl")
    for bad, match in ((dict(horizon=0), "horizon"), (dict(hidden=()), "hidden"), (dict(finetune_lr=0.0), "lr"),
                       (dict(tau=0.0), "tau"), (dict(target_kl=0.0), "target_kl")):
        with pytest.raises(ValueError, match=match):
            SimplSpec(**bad)
    with pytest.raises(ValueError, match="alpha > 0"):
        HighLevelLearner(SimplSpec(alpha=0.0, hidden=(8,)), OBS)


def _fit(skills, params, obs, act, steps=150):
    opt = torch.optim.Adam(params, lr=1e-3)
    first = {k: float(v.detach()) for k, v in skills.loss(obs, act, beta=5e-4).items()}
    for _ in range(steps):
        loss = sum(skills.loss(obs, act, beta=5e-4).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    return first, {k: float(v.detach()) for k, v in skills.loss(obs, act, beta=5e-4).items()}


def test_the_skill_losses_fall_on_a_fixed_batch():
    skills = SkillModel(OBS, ACT, horizon=4, skill_dim=3, hidden=(32,))
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(64, 4, OBS, generator=g), torch.rand(64, 4, ACT, generator=g) * 2 - 1
    first, last = _fit(skills, skills.parameters(), obs, act)
    assert last["loss_reconstruction"] < 0.8 * first["loss_reconstruction"]
    # the prior chases the moving posterior: with the VAE still, it falls
    first, last = _fit(skills, skills.prior.parameters(), obs, act)
    assert last["loss_prior"] < 0.8 * first["loss_prior"]


def test_the_high_level_critic_loss_falls_on_a_fixed_batch():
    learner = HighLevelLearner(SPEC, OBS, lr=1e-3)
    batch = with_task_embedding(transitions(), torch.zeros(SPEC.task_dim))
    first = learner.update(batch.clone())
    for _ in range(100):
        last = learner.update(batch.clone())
    assert last["loss_qvalue"] < first["loss_qvalue"]


def test_the_regularised_policy_scores_its_skills_against_the_regulariser():
    loc, scale, r_loc, r_scale = torch.randn(5, 3), torch.rand(5, 3) + 0.1, torch.randn(5, 3), torch.rand(5, 3) + 0.1
    pi, z = RegularisedNormal(loc, scale, r_loc, r_scale), torch.randn(5, 3)
    normal = torch.distributions.Normal
    expected = normal(loc, scale).log_prob(z) - normal(r_loc, r_scale).log_prob(z)
    assert torch.allclose(pi.log_prob(z), expected.sum(-1), atol=1e-5)
    # its mean over pi's samples is KL(pi || q), SACLoss's "entropy" term turned into SiMPL's penalty
    kl = torch.distributions.kl_divergence(normal(loc, scale), normal(r_loc, r_scale)).sum(-1)
    assert torch.allclose(pi.log_prob(pi.sample((20000,))).mean(0), kl, rtol=0.1, atol=0.1)


def test_the_kl_penalty_pulls_the_policy_to_the_regulariser_and_keeps_its_scale_bounded():
    """Without a reward to follow, SACLoss with the regulariser moves pi onto q (loc 2, scale 0.5),
    where the plain entropy bonus of an unbounded Gaussian would grow its scale without end: what
    made SiMPL's meta-training critic diverge (loss 1e18 in 4 iterations) before."""
    learner = HighLevelLearner(SimplSpec(hidden=(32,), skill_dim=3, task_dim=2, alpha=1.0, target_kl=None), OBS,
                               lr=3e-3)
    batch = with_task_embedding(transitions(regulariser_loc=2.0), torch.zeros(2))
    batch["next", "reward"].zero_()
    for _ in range(300):
        out = learner.update(batch.clone())
    loc, scale = skill_params(learner.actor, batch["observation"], torch.zeros(2))
    assert (loc.mean() - 2.0).abs() < 0.5 and (scale.mean() - 0.5).abs() < 0.25, (loc.mean(), scale.mean())
    assert abs(out["loss_qvalue"]) < 10 and out["alpha"] == pytest.approx(1.0)  # fixed


def test_alpha_is_tuned_to_the_target_kl():
    """SiMPL's auto-tuned regulariser weight, through SACLoss's temperature loss: far from the
    regulariser (KL above the target) alpha rises, and the KL falls towards the target."""
    learner = HighLevelLearner(SimplSpec(hidden=(32,), skill_dim=3, task_dim=2, target_kl=0.5), OBS, lr=3e-3)
    batch = with_task_embedding(transitions(regulariser_loc=3.0), torch.zeros(2))
    first = learner.update(batch.clone())
    for _ in range(200):
        last = learner.update(batch.clone())
    assert first["kl"] > 5 and last["alpha"] > 1.1 * first["alpha"] and last["kl"] < 0.3 * first["kl"], (first, last)


def test_the_task_encoder_learns_through_the_critic_only():
    encoder = TaskEncoder(OBS, SPEC.skill_dim, SPEC.task_dim, SPEC.hidden)
    learner = HighLevelLearner(SPEC, OBS, lr=1e-3, extra=(encoder,))
    data = transitions()
    loc, _ = encoder(data["observation"], data["action"], data["next", "reward"], data["next", "observation"])
    batch = with_task_embedding(data.clone(), loc)
    assert batch["task_embedding"].requires_grad and not batch["policy_task_embedding"].requires_grad
    before = [p.clone() for p in encoder.parameters()]
    learner.update(batch)
    assert any(not torch.equal(a, b) for a, b in zip(before, encoder.parameters()))
    assert {id(p) for p in learner.parameters()}.isdisjoint({id(p) for p in encoder.parameters()})


def test_the_policy_picks_a_skill_every_h_steps():
    skills = SkillModel(OBS, ACT, horizon=3, skill_dim=3, hidden=(16,))
    policy = SkillPolicy(make_high_level_actor(OBS, 2, 3, (16,)), skills.decoder, 3, torch.zeros(2),
                         explore=[False, True])
    chosen = []
    for t in range(7):
        td = TensorDict(observation=torch.randn(2, OBS), step_count=torch.full((2, 1), t), batch_size=[2])
        out = policy(td)
        chosen.append(out["skill"])
        assert (out["action"].abs() <= 1).all()
    for t in (1, 2, 4, 5):  # between decisions the skill stays
        assert torch.equal(chosen[t], chosen[t - 1])
    assert not torch.equal(chosen[3][1], chosen[2][1]) and not torch.equal(chosen[6][1], chosen[5][1])
    greedy = SkillPolicy(policy.actor, skills.decoder, 3, torch.zeros(2))
    td = TensorDict(observation=torch.randn(2, OBS), step_count=torch.zeros(2, 1, dtype=torch.long), batch_size=[2])
    assert torch.equal(greedy(td.clone())["skill"], greedy(td.clone())["skill"])
    with pytest.raises(ValueError, match="2 exploration flags for a batch of 3 envs"):
        policy(TensorDict(observation=torch.randn(3, OBS), step_count=torch.zeros(3, 1, dtype=torch.long),
                          batch_size=[3]))


def test_high_level_transitions_of_expert_episodes():
    skills = SkillModel(OBS, ACT, horizon=4, skill_dim=3, hidden=(16,))
    episodes = TensorDict({"observation": torch.randn(2, 10, OBS), "action": torch.rand(2, 10, ACT),
                           ("next", "reward"): torch.ones(2, 10, 1)}, [2, 10])
    out = expert_transitions(skills, episodes)
    assert out.shape == (2 * 6,) and torch.equal(out["next", "reward"], torch.full((12, 1), 4.0))
    assert torch.allclose(out["action"][0], skills.encode(episodes["action"][0, :4]), atol=1e-6)
    assert torch.equal(out["next", "observation"][1], episodes["observation"][0, 5])
    w = sample_windows(episodes, 4, 5)
    assert w.shape == (5, 4)
    with pytest.raises(ValueError, match="at least 11 steps"):
        sample_windows(episodes, 11, 5)
    with pytest.raises(ValueError, match="no high-level transition"):
        high_level_transitions(episodes["observation"], episodes["action"], episodes["next", "reward"], 10, 10)


def test_bad_input_is_refused():
    skills = SkillModel(OBS, ACT, horizon=4, skill_dim=3, hidden=(16,))
    with pytest.raises(ValueError, match=r"action must be \[\.\.\., 4, 2\]"):
        skills.encode(torch.zeros(5, 3, ACT))
    with pytest.raises(ValueError, match="windows differ"):
        skills.loss(torch.zeros(5, 4, OBS), torch.zeros(5, 3, ACT), beta=0.1)
    with pytest.raises(ValueError, match="non-empty set of transitions"):
        TaskEncoder(OBS, 3, 2, (16,))(torch.zeros(2, 0, OBS), torch.zeros(2, 0, 3), torch.zeros(2, 0, 1),
                                      torch.zeros(2, 0, OBS))
    data = transitions()
    data["next", "reward"][0] = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite SiMPL loss"):
        HighLevelLearner(SPEC, OBS).update(with_task_embedding(data, torch.zeros(SPEC.task_dim)))


@pytest.fixture(scope="module")
def simpl(tmp_path_factory):
    root = tmp_path_factory.mktemp("simpl")
    return root, run_simpl_offline("pointmaze", CFG, root, root / "data", workers=1, progress=False,
                                   suite_kwargs={"max_episode_steps": T}, spec=SPEC)


def state(off):
    modules = {"skills": off.skills, "encoder": off.encoder, "meta": off.learner.loss}
    return {f"{n}.{k}": v.clone() for n, m in modules.items() for k, v in m.state_dict().items()}


def test_the_offline_stages_run_on_the_device_and_resume(simpl, caplog):
    root, off = simpl
    assert (root / "checkpoints" / f"simpl-{off.key}" / "simpl-skills.pt").is_file()
    assert (root / "checkpoints" / f"simpl-{off.key}" / "simpl-meta.pt").is_file()
    assert all(p.device.type == "cpu" for p in off.learner.parameters())
    assert torch.allclose(off.skills.decoder.obs_loc, torch.tensor(off.stats["obs_loc"]))
    with caplog.at_level("INFO", logger="torchrl_hdt"):
        again = run_simpl_offline("pointmaze", CFG, root, root / "data", workers=1, progress=False,
                                  suite_kwargs={"max_episode_steps": T}, spec=SPEC)
    assert "iterations in" not in caplog.text and again.key == off.key
    assert all(torch.equal(v, state(again)[k]) for k, v in state(off).items())


def test_skills_trained_further_set_the_meta_training_aside_and_it_runs_anew(simpl, tmp_path, caplog):
    """The skills extend in place, so meta-training fit to the shorter ones is moved, with the
    directory's logs, never read back against the longer skills (nor refused)."""
    root, off = simpl
    shutil.copytree(root, tmp_path, dirs_exist_ok=True)  # the fixture's run stays as it is
    directory = tmp_path / "checkpoints" / f"simpl-{off.key}"
    stale = (directory / "simpl-meta.pt").read_bytes()
    (directory / "logs").mkdir()
    (directory / "logs" / "shorter-run.csv").write_text("0,1.0\n")  # what the shorter run logged
    n = CFG.offline.pretrain_iterations
    longer = CFG.replace(offline=dict(pretrain_iterations=n + 1))
    with caplog.at_level("INFO", logger="torchrl_hdt"):
        again = run_simpl_offline("pointmaze", longer, tmp_path, root / "data", workers=1, progress=False,
                                  suite_kwargs={"max_episode_steps": T}, spec=SPEC, logger="csv")
    aside = directory / f"made-from-skills-{n}"
    assert (aside / "simpl-meta.pt").read_bytes() == stale and "moved to" in caplog.text
    assert (aside / "logs" / "shorter-run.csv").is_file() and not (directory / "logs" / "shorter-run.csv").exists()
    assert f"simpl-skills: resuming from iteration {n}/{n + 1}" in caplog.text  # the skills extended
    assert again.seconds[f"{directory.name}/simpl-meta"] > 0  # meta-training ran anew
    assert Stage("simpl-meta", directory, 0).record()["made_from"] == {"skills_iterations": n + 1}
    rows = (directory / "logs/scalars/simpl-meta/loss_actor.csv").read_text().split()
    assert [r.split(",")[0] for r in rows] == [str(i) for i in range(CFG.offline.hypernet_iterations)]
    assert any(not torch.equal(v, state(again)[k]) for k, v in state(off).items() if k.startswith("meta."))


def test_the_offline_stages_are_their_seeds_whatever_drew_random_numbers_before(simpl, tmp_path):
    """Another run directory on the same data, after other random draws: the same skills, encoder
    and high-level networks (their initial weights once came from the global generator's state)."""
    root, off = simpl
    torch.rand(7)
    again = run_simpl_offline("pointmaze", CFG, tmp_path, root / "data", workers=1, progress=False,
                              suite_kwargs={"max_episode_steps": T}, spec=SPEC)
    assert all(torch.equal(v, state(again)[k]) for k, v in state(off).items())


def test_meta_lfo_fine_tunes_the_high_level_actor_and_critics_only_and_resumes(simpl, tmp_path):
    _, off = simpl
    frozen = state(off)
    adaptation = SimplAdaptation(off)
    fine_tuned = [p.clone() for p in adaptation.learner.parameters()]
    env = make_rollout_env(off.suite, TASK, CFG.lfo.episodes_per_iteration, 10.0)
    out = adaptation.meta_lfo(off.suite, TASK, None, CFG, tmp_path, seed=3, progress=False, env=env)
    assert [h["episodes"] for h in out["history"]] == [2, 4]
    assert all(not torch.equal(a, b) for a, b in zip(fine_tuned, adaptation.learner.parameters()))
    assert all(torch.equal(v, state(off)[k]) for k, v in frozen.items())  # skills, encoder, meta policy untouched
    assert not torch.equal(adaptation.learner.task_embedding, off.learner.task_embedding)  # inferred
    again = SimplAdaptation(off)
    resumed = again.meta_lfo(off.suite, TASK, None, CFG, tmp_path, seed=3, progress=False, env=env)
    env.close()
    assert resumed["resumed_from"] == CFG.lfo.iterations and resumed["history"] == out["history"]
    assert all(torch.equal(a, b) for a, b in zip(again.learner.parameters(), adaptation.learner.parameters()))
    with pytest.raises(ValueError, match="batch of 2 envs"):
        SimplAdaptation(off).meta_lfo(off.suite, TASK, None, CFG, tmp_path, env=None)


def test_the_runner_adapts_simpl_in_meta_lfo_only(simpl, tmp_path):
    _, off = simpl
    results = run_adaptation(off, CFG, "meta-lfo", [TASK], [0], tmp_path, progress=False)
    assert len(results) == 1 and 0 <= results[0].after <= 1 and [c[0] for c in results[0].curve] == [2, 4]
    with pytest.raises(ValueError, match="SiMPL has no meta-IL"):
        run_adaptation(off, CFG, "meta-il", [TASK], [0], tmp_path / "il", progress=False)
    assert get_method("simpl").adapts == ("meta-lfo",)


def test_meta_training_starts_the_policy_at_the_skill_prior():
    """SiMPL's meta-policy starts as the prior (zero KL): the policy's first skills are the prior's,
    whatever the task embedding, so the critic first meets the data's skills."""
    skills = SkillModel(OBS, ACT, horizon=4, skill_dim=SPEC.skill_dim, hidden=SPEC.hidden)
    learner = HighLevelLearner(SPEC, OBS, prior=skills.prior)
    s = torch.randn(16, OBS)
    for e in (torch.zeros(SPEC.task_dim), torch.randn(SPEC.task_dim) * 5):
        loc, scale = skill_params(learner.actor, s, e)
        prior = skills.prior_dist(s)
        assert torch.allclose(loc, prior.loc, atol=1e-6) and torch.allclose(scale, prior.scale, atol=1e-6)
    with pytest.raises(ValueError, match="differ in their layers"):
        HighLevelLearner(SPEC, OBS, prior=SkillModel(OBS, ACT, 4, SPEC.skill_dim, (16, 16)).prior)
