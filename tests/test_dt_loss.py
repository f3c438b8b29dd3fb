import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import DTLoss

from torchrl_hdt.modules import (DecisionTransformer, HyperNetwork, freeze_all_but_adapters, inject_adapters,
                                 make_dt_actor, make_hdt_actor)
from torchrl_hdt.objectives import make_dt_loss
from torchrl_hdt.train.learner import Learner

OBS, ACT, K = 6, 2, 10


def padded_windows(n=5, seed=0):
    """Left-padded windows as the samplers draw them: window i has i + 1 padded steps."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(n, K, dtype=torch.bool)
    for i in range(n):
        mask[i, : i + 1] = False
    td = TensorDict(observation=torch.randn(n, K, OBS, generator=g), action=torch.rand(n, K, ACT, generator=g) * 2 - 1,
                    return_to_go=torch.rand(n, K, 1, generator=g), timestep=torch.arange(K).expand(n, K),
                    mask=mask, batch_size=[n])
    td["demo"] = TensorDict(observation=torch.randn(n, 30, OBS, generator=g), return_to_go=torch.rand(n, 30, 1),
                            timestep=torch.arange(30).expand(n, 30), batch_size=[n])
    return td


def old_loss(pred, target, mask):
    """The project's former ActionMSELoss: the mean over valid steps of the mean over action dims."""
    err = (pred.float() - target.float()).pow(2).mean(-1)
    if mask is None:
        return err.mean()
    mask = mask.to(err.dtype)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


def models():
    torch.manual_seed(0)
    dt = DecisionTransformer(OBS, ACT, embed_dim=32, n_layers=2, dropout=0.0)
    return dt, HyperNetwork(OBS, 32, 2, bottleneck=4, embed_dim=16, z_dim=16)


@pytest.mark.parametrize("hdt", [False, True])
def test_same_value_as_the_old_loss_on_padded_windows(hdt):
    dt, hn = models()
    actor = make_hdt_actor(dt, hn) if hdt else make_dt_actor(dt)
    td = padded_windows()
    loss = make_dt_loss(actor)
    assert isinstance(loss, DTLoss) and loss.loss_mask_key == "mask"
    pred = actor(td.clone())["action_pred"]
    value = loss(td)["loss"]
    torch.testing.assert_close(value, old_loss(pred, td["action"], td["mask"]), rtol=1e-6, atol=0)
    unmasked = old_loss(pred, td["action"], None)
    assert not torch.isclose(value, unmasked)  # the padding is really left out
    del td["mask"]  # no mask in the batch (nor for the DT): every step counts
    pred = actor(td.clone())["action_pred"]
    torch.testing.assert_close(loss(td)["loss"], old_loss(pred, td["action"], None), rtol=1e-6, atol=0)


def test_mask_key_is_configurable():
    dt, _ = models()
    actor = make_dt_actor(dt)
    td = padded_windows()
    td["target_mask"] = torch.rand(td.shape + (K,)) > 0.5
    pred = actor(td.clone())["action_pred"]
    value = make_dt_loss(actor, mask="target_mask")(td)["loss"]
    torch.testing.assert_close(value, old_loss(pred, td["action"], td["target_mask"]), rtol=1e-6, atol=0)


def test_adapter_only_training_through_the_loss_leaves_the_dt_bit_identical():
    dt, _ = models()
    inject_adapters(dt, "adapter", 4)
    psi = freeze_all_but_adapters(dt)
    frozen = {k: v.clone() for k, v in dt.state_dict().items() if ".adapter." not in k}
    before = [p.clone() for p in psi]
    learner = Learner(make_dt_loss(make_dt_actor(dt)), psi, lr=1e-2)
    for seed in range(3):
        learner.update(padded_windows(seed=seed))
    assert all(torch.equal(v, frozen[k]) for k, v in dt.state_dict().items() if k in frozen)
    assert all(not torch.equal(a, b) for a, b in zip(before, psi))
    assert all(p.grad is None for n, p in dt.named_parameters() if ".adapter." not in n)


def test_hypernetwork_only_training_through_the_loss():
    dt, hn = models()
    for p in dt.parameters():
        p.requires_grad_(False)
    frozen = {k: v.clone() for k, v in dt.state_dict().items()}
    loss = make_dt_loss(make_hdt_actor(dt, hn))
    loss(padded_windows())["loss"].backward()
    for name, p in hn.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in dt.parameters())
    Learner(loss, hn.parameters(), lr=1e-2).update(padded_windows(seed=1))
    assert all(torch.equal(v, frozen[k]) for k, v in dt.state_dict().items())


def test_learner_counts_the_loss_mask():
    dt, _ = models()
    td = padded_windows()
    learner = Learner(make_dt_loss(make_dt_actor(dt)), dt.parameters())
    assert learner._count(td).item() == td["mask"].sum().item()
    learner = Learner(make_dt_loss(make_dt_actor(dt), mask=None), dt.parameters())
    assert learner._count(td).item() == 5 * K
