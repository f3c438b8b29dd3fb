import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from conftest import make_demo, make_window
from torchrl_hdt.modules import DecisionTransformer, PromptTuner, make_pdt_actor
from torchrl_hdt.modules.prompt import subsample_indices


def test_subsample_indices():
    assert subsample_indices(10, 20).tolist() == list(range(10))
    idx = subsample_indices(200, 5)
    assert idx.tolist() == [0, 50, 100, 149, 199]


def pdt():
    return DecisionTransformer(6, 2, embed_dim=32, n_layers=2, dropout=0.0, prompt_length=10).eval()


def test_prompt_changes_predictions_and_ignores_actions():
    actor = make_pdt_actor(pdt())
    td = make_window(3)
    td["demo"] = make_demo(3)
    a = actor(td.clone())["action_pred"]
    td["demo", "action"] = torch.rand(3, 30, 2)
    assert torch.equal(actor(td.clone())["action_pred"], a)
    td["demo", "observation"] = td["demo", "observation"] + 1
    assert not torch.allclose(actor(td.clone())["action_pred"], a)


def test_prompt_tuning_updates_only_the_prompt():
    dt = pdt()
    dt.train()
    demo = make_demo(1)[0]
    tuner = PromptTuner(demo, prompt_length=10)
    assert sum(p.numel() for p in tuner.parameters()) == 10 * 7
    actor = TensorDictSequential(tuner, make_pdt_actor(dt))
    base = {k: v.clone() for k, v in dt.state_dict().items()}
    before = tuner.observation.detach().clone()
    for p in dt.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(tuner.parameters(), lr=1e-2)
    td = make_window(4)
    loss = (actor(td)["action_pred"] - td["action"]).pow(2).mean()
    loss.backward()
    opt.step()
    assert not torch.equal(before, tuner.observation)
    for k, v in dt.state_dict().items():
        assert torch.equal(v, base[k]), k


def test_tuner_output_shapes():
    demo = TensorDict(observation=torch.randn(50, 6), return_to_go=torch.rand(50, 1),
                      timestep=torch.arange(50), batch_size=[50])
    out = PromptTuner(demo, 10)(TensorDict(batch_size=[2, 3]))
    assert out["demo", "observation"].shape == (2, 3, 10, 6)
    assert out["demo", "mask"].all()
