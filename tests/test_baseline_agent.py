"""The baselines' learner: TorchRL's losses learn on a fixed batch, targets follow, state round-trips."""
import dataclasses

import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.baselines.agent import Agent
from torchrl_hdt.baselines.specs import get_baseline_preset

N, OBS, ACT = 64, 4, 2
#: the terms that fall on a fixed batch (the actor terms of TD3+BC, CQL and IQL chase moving critics)
FALLING = {"bc": ("loss",), "td3bc": ("loss_qvalue",), "cql": ("loss_qvalue", "loss_cql"),
           "iql": ("loss_qvalue", "loss_value")}


def batch():
    g = torch.Generator().manual_seed(0)
    return TensorDict({"observation": torch.randn(N, OBS, generator=g), "action": torch.rand(N, ACT, generator=g) * 2 - 1,
                       ("next", "observation"): torch.randn(N, OBS, generator=g),
                       ("next", "reward"): torch.rand(N, 1, generator=g),
                       ("next", "done"): torch.zeros(N, 1, dtype=torch.bool),
                       ("next", "terminated"): torch.zeros(N, 1, dtype=torch.bool)}, [N])


def agent(algorithm, **stats):
    return Agent(dataclasses.replace(get_baseline_preset(algorithm), hidden=(32, 32)), OBS, ACT, stats or None)


@pytest.mark.parametrize("algorithm", list(FALLING))
def test_losses_fall_on_a_fixed_batch(algorithm):
    a, data = agent(algorithm), batch()
    first = a.update(data)
    for _ in range(60):
        last = a.update(data)
    for term in FALLING[algorithm]:
        assert last[term] < first[term], (term, first[term], last[term])


def test_bc_fits_the_batch_actions():
    a, data = agent("bc"), batch()
    for _ in range(300):
        a.update(data)
    assert torch.nn.functional.mse_loss(a.policy(data.clone())["action"], data["action"]) < 0.1


@pytest.mark.parametrize("algorithm", ["td3bc", "cql", "iql"])
def test_targets_follow_softly(algorithm):
    a = agent(algorithm)
    targets = {k: v.clone() for k, v in a.loss.state_dict().items() if k.startswith("target_") and v.is_floating_point()}
    a.update(batch())
    moved = [k for k, v in a.loss.state_dict().items() if k in targets and not torch.equal(v, targets[k])]
    assert moved and all("qvalue" in k or "actor" in k for k in moved)


def test_actor_and_critics_get_their_own_learning_rates():
    a = agent("cql")
    actor_lr, critic_lr = (g["lr"] for g in a.optimizer.param_groups)
    assert (actor_lr, critic_lr) == (1e-4, 3e-4)
    assert len(agent("bc").optimizer.param_groups) == 1
    assert agent("bc").num_parameters < agent("td3bc").num_parameters < agent("iql").num_parameters


@pytest.mark.parametrize("algorithm", list(FALLING))
def test_state_round_trips_with_the_statistics(algorithm):
    stats = {"obs_loc": [1.0, -1.0, 0.5, 0.0], "obs_scale": [2.0, 1.0, 3.0, 1.0]}
    a, data = agent(algorithm, **stats), batch()
    for _ in range(3):
        a.update(data)
    b = agent(algorithm)
    b.load_state_dict(a.state_dict())
    assert torch.equal(b.policy(data.clone())["action"], a.policy(data.clone())["action"])
    assert torch.equal(b.actor.module[0].obs_loc if algorithm in ("cql", "iql") else b.actor.module.obs_loc,
                       torch.tensor(stats["obs_loc"]))
    assert a.update(data).keys() == b.update(data).keys()


def test_cqls_warm_up_clones_the_data_actions_then_trains_the_actor_through_q():
    data = batch()
    data["action"] = 0.8 * data["observation"][:, :ACT].tanh()  # an expert the actor can clone
    warm = Agent(dataclasses.replace(get_baseline_preset("cql"), hidden=(32, 32), actor_lr=1e-3, bc_warmup=300), OBS, ACT)
    cold = Agent(dataclasses.replace(warm.spec, bc_warmup=0), OBS, ACT)
    terms = [warm.update(data) for _ in range(300)]
    for _ in range(300):
        cold.update(data)
    assert all("loss_actor_bc" in t and "loss_actor" not in t for t in terms)
    assert terms[-1]["loss_actor_bc"] < terms[0]["loss_actor_bc"]
    error = {name: torch.nn.functional.mse_loss(a.policy(data.clone())["action"], data["action"]).item()
             for name, a in (("warm", warm), ("cold", cold))}
    assert error["warm"] < 0.5 * error["cold"], error  # cloned: its greedy actions are the data's
    resumed = Agent(warm.spec, OBS, ACT)
    resumed.load_state_dict(warm.state_dict())  # the count travels: the warm-up is over
    assert resumed.updates == 300 and "loss_actor" in resumed.update(data) and "loss_actor_bc" not in warm.update(data)


def test_non_finite_losses_are_refused():
    data = batch()
    data["next", "reward"][0] = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite td3bc loss"):
        agent("td3bc").update(data)


@pytest.mark.parametrize("algorithm", list(FALLING))
def test_the_networks_and_targets_live_on_the_device(algorithm):
    a = Agent(dataclasses.replace(get_baseline_preset(algorithm), hidden=(8,)), OBS, ACT, device="cpu")
    tensors = list(a.loss.state_dict().values()) + list(a.actor.parameters()) + list(a.actor.buffers())
    assert a.device == torch.device("cpu") and all(t.device.type == "cpu" for t in tensors)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("algorithm", list(FALLING))
def test_cpu_batches_train_a_cuda_agent_and_its_policy_answers_on_the_cpu(algorithm):
    a = Agent(dataclasses.replace(get_baseline_preset(algorithm), hidden=(8,)), OBS, ACT, device="cuda")
    a.update(batch())
    assert a.policy(batch())["action"].device.type == "cpu"
