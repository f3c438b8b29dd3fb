"""The baselines' networks: normalised inputs, bounded actions, the greedy policy."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hdt.baselines.networks import ACTORS, GreedyPolicy, NormalizedMLP, make_actor, make_qvalue, make_value


def td(n=16, obs_dim=4, act_dim=2):
    return TensorDict(observation=torch.randn(n, obs_dim) * 5, action=torch.rand(n, act_dim) * 2 - 1, batch_size=[n])


def test_normalisation_is_applied_before_the_mlp():
    net = NormalizedMLP(3, 0, 2, hidden=(8,))
    x = torch.randn(5, 3)
    before = net(x)
    net.set_stats(obs_loc=[1.0, 2.0, 3.0], obs_scale=[2.0, 2.0, 2.0])
    assert torch.allclose(net(x * 2 + torch.tensor([1.0, 2.0, 3.0])), before, atol=1e-6)
    with pytest.raises(ValueError, match="obs_scale must be"):
        net.set_stats(obs_loc=[0.0] * 3, obs_scale=[1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="obs_scale must be"):
        net.set_stats(obs_loc=[0.0] * 2, obs_scale=[1.0, 1.0])


@pytest.mark.parametrize("kind", ACTORS)
def test_actions_are_bounded(kind):
    actor = make_actor(4, 2, (16,), kind)
    if kind == "normal":  # samples spread well past the bounds before they are clamped
        actor.module[0].module.head.log_scale.data.fill_(1.0)
    with set_exploration_type(ExplorationType.RANDOM):
        action = actor(td(512))["action"]
    assert action.shape == (512, 2) and bool((action.abs() <= 1).all())
    with pytest.raises(ValueError, match="actor must be one of"):
        make_actor(4, 2, (16,), "beta")


def test_iqls_actor_learns_from_actions_at_the_bound():
    """Expert actions clipped at ±1 (9.5% of PointMaze's): a TanhNormal's log-likelihood there is
    -28 with a gradient ~80x any other's; IQL's own Gaussian keeps both finite and small."""
    data = td(64)
    data["action"][:8] = 1.0
    grads = {}
    for kind in ("tanh-normal", "normal"):
        torch.manual_seed(0)
        actor = make_actor(4, 2, (16,), kind)
        log_prob = actor.get_dist(data).log_prob(data["action"])
        log_prob.mean().backward()
        grads[kind] = max(p.grad.abs().max() for p in actor.parameters() if p.grad is not None)
        assert bool(torch.isfinite(log_prob).all())
        if kind == "normal":
            assert log_prob.min() > -10
    assert grads["normal"] < grads["tanh-normal"] / 3, grads


@pytest.mark.parametrize("kind", ["tanh-normal", "normal"])
def test_greedy_policy_ignores_the_callers_exploration_type(kind):
    actor = make_actor(4, 2, (16,), kind)
    policy, data = GreedyPolicy(actor), td()
    with set_exploration_type(ExplorationType.RANDOM):
        a, b = policy(data.clone())["action"], policy(data.clone())["action"]
        sampled = actor(data.clone())["action"]
    assert torch.equal(a, b) and not torch.equal(a, sampled)


def test_value_networks_read_their_keys():
    out = make_value(4, (16,))(make_qvalue(4, 2, (16,))(td()))
    assert out["state_action_value"].shape == (16, 1) and out["state_value"].shape == (16, 1)
