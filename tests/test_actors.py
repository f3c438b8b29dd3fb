import torch
from tensordict import TensorDict

from conftest import make_demo, make_window
from torchrl_hdt.modules import (ActorKeys, DecisionTransformer, HyperNetwork, RolloutContext,
                                 inject_adapters, make_dt_actor, make_hdt_actor)

OBS, ACT, K = 6, 2, 5


def model():
    return DecisionTransformer(OBS, ACT, embed_dim=32, n_layers=2, context=K, dropout=0.0).eval()


def step_td(obs, rtg, t):
    n = obs.shape[0]
    return TensorDict(observation=obs, return_to_go=rtg, step_count=torch.full((n, 1), t), batch_size=[n])


def test_custom_keys():
    keys = ActorKeys().set(observation="obs", action_pred="pred")
    actor = make_dt_actor(model(), keys)
    td = make_window(3, k=K, obs_dim=OBS, act_dim=ACT)
    td.rename_key_("observation", "obs")
    assert actor(td)["pred"].shape == (3, K, ACT)


def test_rollout_context_matches_explicit_windows():
    dt = model()
    policy = RolloutContext(make_dt_actor(dt), K, OBS, ACT)
    n, steps = 3, 8
    obs, rtg = torch.randn(steps, n, OBS), torch.rand(steps, n, 1)
    actions = []
    for t in range(steps):
        actions.append(policy(step_td(obs[t], rtg[t], t))["action"])
    actions = torch.stack(actions)
    for t in range(steps):  # recompute step t from an explicit left-padded window
        lo = max(0, t - K + 1)
        pad = K - (t + 1 - lo)
        def win(x):
            x = x[lo:t + 1].transpose(0, 1)
            return torch.cat([torch.zeros(n, pad, *x.shape[2:], dtype=x.dtype), x], 1)
        act_hist = win(torch.cat([actions[:t], torch.zeros(1, n, ACT)]))
        ts = win(torch.arange(steps)[:, None].expand(steps, n))
        mask = win(torch.ones(steps, n, dtype=torch.bool))
        ref = dt(win(obs), act_hist, win(rtg), ts, mask)[:, -1]
        torch.testing.assert_close(actions[t], ref, rtol=1e-5, atol=1e-5)


def test_rollout_context_resets_on_new_episode_and_records_explored_action():
    dt = model()
    taken = torch.tensor([0.5, -0.5])

    def explore(td):
        td["action"] = taken.expand_as(td["action"]).clone()
        return td

    policy = RolloutContext(make_dt_actor(dt), K, OBS, ACT, exploration=explore)
    o = torch.randn(2, OBS)
    first = policy(step_td(o, torch.ones(2, 1), 0))
    assert torch.equal(first["action"], taken.expand(2, ACT))
    policy(step_td(torch.randn(2, OBS), torch.ones(2, 1), 1))
    assert torch.equal(policy._history["action"][:, -2], taken.expand(2, ACT))
    # a new episode: same first observation gives the same window as the very first call
    fresh = RolloutContext(make_dt_actor(dt), K, OBS, ACT)
    a = fresh(step_td(o, torch.ones(2, 1), 0))["action"]
    policy.exploration = None
    b = policy(step_td(o, torch.ones(2, 1), 0))["action"]
    torch.testing.assert_close(a, b)
    assert policy._history["mask"].sum() == 2


def test_hdt_adapters_materialised_for_rollout_equal_per_sample_ones():
    dt = model()
    hn = HyperNetwork(OBS, 32, 2, bottleneck=4, embed_dim=16, z_dim=16)
    hn.heads["gamma"].weight.data.normal_()  # make the adapters matter
    demo = make_demo(1, obs_dim=OBS)
    td = make_window(1, k=K, obs_dim=OBS, act_dim=ACT)
    td["demo"] = demo
    per_sample = make_hdt_actor(dt, hn)(td.clone())
    inject_adapters(dt, "adapter", 4, weights=per_sample["adapter"].to_dict())
    materialised = make_dt_actor(dt)(td.clone())
    torch.testing.assert_close(materialised["action_pred"], per_sample["action_pred"], rtol=1e-5, atol=1e-5)
