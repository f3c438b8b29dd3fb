import pytest
import torch

from hdt_benchmarks.levers import per_layer_encode
from conftest import make_demo, make_window
from torchrl_hdt.modules import DecisionTransformer, HyperNetwork, make_hdt_actor


def hyper(kind="adapter", **kw):
    return HyperNetwork(6, 32, 2, bottleneck=4, kind=kind, embed_dim=16, z_dim=16, **kw)


@pytest.mark.parametrize("batch", [(), (3,), (2, 4)])
def test_shapes(batch):
    h = 30
    outs = hyper()(torch.randn(*batch, h, 6), torch.rand(*batch, h, 1), torch.arange(h).expand(*batch, h))
    assert [o.shape for o in outs] == [(*batch, 2, 32, 4), (*batch, 2, 4, 32), (*batch, 2, 32), (*batch, 2, 32)]


def test_ia3_kind_starts_near_ones():
    l_k, l_v, l_ff = hyper("ia3")(torch.randn(3, 30, 6), torch.rand(3, 30, 1), torch.arange(30).expand(3, 30))
    assert l_k.shape == (3, 2, 32)
    assert (l_ff - 1).abs().max() < 0.5


def test_layers_get_different_weights():
    down = hyper()(torch.randn(2, 30, 6), torch.rand(2, 30, 1), torch.arange(30).expand(2, 30))[0]
    assert not torch.allclose(down[:, 0], down[:, 1])


def test_demos_get_different_weights():
    demo = make_demo(2)
    down = hyper()(demo["observation"], demo["return_to_go"], demo["timestep"])[0]
    assert not torch.allclose(down[0], down[1])


@pytest.mark.parametrize("kind", ["adapter", "ia3"])
def test_every_hypernetwork_parameter_gets_a_gradient(kind):
    dt = DecisionTransformer(6, 2, embed_dim=32, n_layers=2, dropout=0.0)
    hn = hyper(kind)
    actor = make_hdt_actor(dt, hn)
    td = make_window(4)
    td["demo"] = make_demo(4)
    out = actor(td)
    (out["action_pred"] - td["action"]).pow(2).mean().backward()
    for name, p in hn.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_output_ignores_demo_actions():
    dt = DecisionTransformer(6, 2, embed_dim=32, n_layers=2)
    actor = make_hdt_actor(dt, hyper())
    td = make_window(3)
    td["demo"] = make_demo(3)
    without = actor(td.clone())["adapter"]
    td["demo", "action"] = torch.rand(3, 30, 2)
    with_a = actor(td.clone())["adapter"]
    td["demo", "action"] = -td["demo", "action"]
    with_b = actor(td.clone())["adapter"]
    for k in without.keys():
        assert torch.equal(without[k], with_a[k]) and torch.equal(with_a[k], with_b[k])


def test_padding_mask_ignores_padded_steps():
    hn = hyper()
    demo = make_demo(2, h=30)
    demo["mask"][:, :10] = False
    a = hn(demo["observation"], demo["return_to_go"], demo["timestep"], demo["mask"])
    demo["observation"][:, :10] = 1e3
    b = hn(demo["observation"], demo["return_to_go"], demo["timestep"], demo["mask"])
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y)


def test_demo_id_shares_encodings_exactly():
    dt = DecisionTransformer(6, 2, embed_dim=32, n_layers=2, dropout=0.0)
    actor = make_hdt_actor(dt, hyper())
    demo = make_demo(2)
    td = make_window(6)
    td["demo"] = demo[torch.tensor([0, 0, 1, 1, 0, 1])]
    ref = actor(td.clone())
    td["demo", "id"] = torch.tensor([7, 7, 3, 3, 7, 3])
    shared = actor(td.clone())
    torch.testing.assert_close(shared["adapter", "down"], ref["adapter", "down"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(shared["action_pred"], ref["action_pred"], rtol=1e-5, atol=1e-6)


def test_bad_demos():
    hn = hyper()
    h = 30
    obs, rtg, t = torch.randn(2, h, 6), torch.rand(2, h, 1), torch.arange(h).expand(2, h)
    with pytest.raises(ValueError, match="empty"):
        hn(obs[:, :0], rtg[:, :0], t[:, :0])
    bad = obs.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        hn(bad, rtg, t)
    with pytest.raises(ValueError, match="size"):
        hn(torch.randn(2, h, 5), rtg, t)
    with pytest.raises(ValueError, match="no valid step"):
        hn(obs, rtg, t, torch.zeros(2, h, dtype=torch.bool))
    with pytest.raises(ValueError, match="kind"):
        HyperNetwork(6, 32, 2, kind="lora")


def test_state_dict_round_trip():
    a, b = hyper(), hyper()
    a.normalizer.set(torch.randn(6), torch.rand(6) + 0.5, 3.0)
    b.load_state_dict(a.state_dict())
    demo = make_demo(2)
    for x, y in zip(a(demo["observation"], demo["return_to_go"], demo["timestep"]),
                    b(demo["observation"], demo["return_to_go"], demo["timestep"])):
        assert torch.equal(x, y)


def test_encoding_equals_the_literal_per_layer_convolution():
    torch.manual_seed(0)
    hn = HyperNetwork(6, 32, 3, bottleneck=4, embed_dim=16, z_dim=24, kernel_size=5)
    hn.normalizer.set(torch.randn(6), torch.rand(6) + 0.5, 50.0)
    obs, rtg, ts = torch.randn(4, 40, 6), torch.rand(4, 40, 1) * 50, torch.arange(40).expand(4, 40)
    mask = torch.ones(4, 40, dtype=torch.bool)
    mask[1, :7] = False  # left padding
    mask[2, 30:] = False
    ours = hn.encode(obs, rtg, ts, mask)
    literal = per_layer_encode(hn, obs, rtg, ts, mask)
    torch.testing.assert_close(ours, literal, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(hn.encode(obs, rtg, ts), per_layer_encode(hn, obs, rtg, ts),
                               rtol=1e-5, atol=1e-5)
