import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule

from torchrl_hdt.collectors import GaussianNoise


def actions(n, value=0.0, dim=2):
    return TensorDict(action=torch.full((n, dim), value), batch_size=[n])


def test_gaussian_noise_has_its_std_and_stays_in_the_bounds():
    noise = GaussianNoise(0.3, low=torch.tensor([-1.0, -0.1]), high=torch.tensor([1.0, 0.1]), seed=0)
    out = noise(actions(20000))
    assert isinstance(noise, AdditiveGaussianModule)
    assert abs(out["action"][:, 0].std().item() - 0.3) < 0.01 and abs(out["action"][:, 0].mean().item()) < 0.01
    assert out["action"][:, 1].abs().max().item() == pytest.approx(0.1)  # clipped: most draws leave [-0.1, 0.1]
    assert (out["action"][:, 1].abs() == 0.1).float().mean().item() > 0.6
    assert out["explored"].all() and out["explored"].shape == (20000, 1)


def test_gaussian_noise_per_env_scales_leave_greedy_envs_alone_and_flag_the_others():
    noise = GaussianNoise([0.0, 0.1, 0.5], seed=0)
    out = torch.stack([noise(actions(3))["action"] for _ in range(3000)])
    assert torch.equal(out[:, 0], torch.zeros(3000, 2))
    assert abs(out[:, 1].std().item() - 0.1) < 0.01 and abs(out[:, 2].std().item() - 0.5) < 0.03
    assert noise(actions(3))["explored"].squeeze(-1).tolist() == [False, True, True]
    with pytest.raises(ValueError, match="per-env"):
        noise(actions(4))
    for bad in (-0.1, [0.1, -0.1], [[0.1]]):
        with pytest.raises(ValueError, match="std must be"):
            GaussianNoise(bad)


def test_gaussian_noise_is_seeded_and_honours_the_exploration_type():
    a, b = (GaussianNoise(0.2, seed=4)(actions(50))["action"] for _ in range(2))
    assert torch.equal(a, b) and not torch.equal(a, GaussianNoise(0.2, seed=5)(actions(50))["action"])
    noise = GaussianNoise(0.2, seed=0)
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        with set_exploration_type(kind):
            out = noise(actions(3, 0.25))
        assert torch.equal(out["action"], actions(3, 0.25)["action"]) and not out["explored"].any(), kind
    noise.set_seed(4)
    assert torch.equal(noise(actions(50))["action"], a)
    assert not GaussianNoise(0.0)(actions(5, 0.25))["explored"].any()


def test_gaussian_noise_follows_the_actions_dtype_and_reads_a_specs_bounds():
    from torchrl.data import Bounded

    low = torch.tensor([[-1.0, 0.0], [2.0, 3.0]])
    out = GaussianNoise(5.0, spec=Bounded(low, low + 0.5, shape=(2, 2)), seed=0)(
        TensorDict(action=torch.zeros(2, 2, dtype=torch.float64), batch_size=[2]))
    assert out["action"].dtype == torch.float64 and ((out["action"] >= low) & (out["action"] <= low + 0.5)).all()
    with pytest.raises(ValueError, match="spec must be a bounded"):
        GaussianNoise(0.1, spec=object())


def steps(n, t, value=0.0, dim=2):
    return TensorDict(action=torch.full((n, dim), value), step_count=torch.full((n, 1), t), batch_size=[n])


def test_correlated_noise_keeps_its_std_drifts_and_restarts_with_each_episode():
    noise = GaussianNoise([0.0, 0.2], correlation=0.95, seed=0)
    episode = lambda length: torch.stack([noise(steps(2, t))["action"] for t in range(length)])  # [T, env, dim]
    first, second = episode(4000), episode(3)
    assert torch.equal(first[:, 0], torch.zeros(4000, 2))  # a greedy env stays greedy
    n = first[:, 1]
    lag1 = torch.corrcoef(torch.stack([n[1:, 0], n[:-1, 0]]))[0, 1].item()
    assert abs(n.std().item() - 0.2) < 0.03 and abs(lag1 - 0.95) < 0.02
    assert (n[1:] - n[:-1]).abs().mean() < 0.3 * (n[1:] - n[:-1].roll(997, 0)).abs().mean()  # steps move little
    # step_count 0 starts afresh: the new episode does not carry on from the last step's noise
    carried = 0.95 * first[-1, 1]
    assert (second[0, 1] - carried).abs().max() > (second[1, 1] - 0.95 * second[0, 1]).abs().max()
    again = GaussianNoise([0.0, 0.2], correlation=0.95, seed=0)
    assert torch.equal(torch.stack([again(steps(2, t))["action"] for t in range(4000)]), first)  # seeded


def test_uncorrelated_noise_is_the_same_draws_and_correlated_noise_refuses_what_it_cannot_follow():
    a, b = GaussianNoise(0.2, seed=3)(actions(3)), GaussianNoise(0.2, correlation=0.0, seed=3)(steps(3, 5))
    assert torch.equal(a["action"], b["action"])  # correlation 0 neither reads step_count nor changes a draw
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="correlation must be in"):
            GaussianNoise(0.2, correlation=bad)
    with pytest.raises(KeyError, match="step_count"):
        GaussianNoise(0.2, correlation=0.5)(actions(3))
    with pytest.raises(ValueError, match="mid-episode"):
        GaussianNoise(0.2, correlation=0.5)(steps(3, 7))
    noise = GaussianNoise(0.2, correlation=0.5)
    noise(steps(3, 0))
    with pytest.raises(ValueError, match="changed shape"):
        noise(steps(4, 1))
