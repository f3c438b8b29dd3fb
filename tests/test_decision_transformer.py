import pytest
import torch

from torchrl_hdt.modules import DecisionTransformer, inject_adapters, predict_last_step

OBS, ACT = 6, 2


def dt(**kw):
    kw = {"embed_dim": 32, "n_layers": 2, "n_heads": 2, "dropout": 0.0, **kw}
    return DecisionTransformer(OBS, ACT, **kw).eval()


def inputs(batch, k=20):
    return (torch.randn(*batch, k, OBS), torch.rand(*batch, k, ACT) * 2 - 1,
            torch.rand(*batch, k, 1), torch.arange(k).expand(*batch, k).clone())


@pytest.mark.parametrize("batch", [(), (3,), (2, 5), (1, 2, 3)])
@pytest.mark.parametrize("k", [1, 7, 20])
def test_shapes(batch, k):
    out = dt()(*inputs(batch, k))
    assert out.shape == (*batch, k, ACT)
    assert out.dtype == torch.float32
    assert bool((out.abs() <= 1).all())


def test_batch_dims_are_independent():
    model = dt()
    x = inputs((2, 3))
    full = model(*x)
    flat = model(*(t.reshape(6, *t.shape[2:]) for t in x))
    torch.testing.assert_close(full.reshape(6, 20, ACT), flat)


def test_causality():
    model = dt()
    obs, act, rtg, t = inputs((4,))
    base = model(obs, act, rtg, t)
    for j in (5, 12, 19):
        obs2, act2, rtg2 = obs.clone(), act.clone(), rtg.clone()
        obs2[:, j:] += 3.0
        rtg2[:, j:] -= 1.0
        act2[:, j - 1:] = -act2[:, j - 1:]  # the action of step j-1 is seen from step j on only
        out = model(obs2, act2, rtg2, t)
        torch.testing.assert_close(out[:, :j - 1], base[:, :j - 1], rtol=0, atol=1e-6)
        assert not torch.allclose(out[:, j:], base[:, j:])


def test_action_at_t_does_not_see_action_t():
    model = dt()
    obs, act, rtg, t = inputs((2,))
    act2 = act.clone()
    act2[:, -1] = 0.0
    torch.testing.assert_close(model(obs, act, rtg, t)[:, -1], model(obs, act2, rtg, t)[:, -1])


@pytest.mark.parametrize("n_pad", [1, 5, 19])
def test_padding_invariance(n_pad):
    model = dt()
    k = 20
    obs, act, rtg, t = inputs((3,), k - n_pad)
    t = t + 40
    short = model(obs, act, rtg, t)
    pad = lambda x, v=0: torch.cat([torch.full((3, n_pad, *x.shape[2:]), v, dtype=x.dtype), x], 1)
    garbage = lambda x: torch.cat([torch.randn(3, n_pad, *x.shape[2:]).to(x.dtype) * 50, x], 1)
    mask = torch.cat([torch.zeros(3, n_pad, dtype=torch.bool), torch.ones(3, k - n_pad, dtype=torch.bool)], 1)
    for fill in (pad, garbage):
        out = model(fill(obs), fill(act), fill(rtg), pad(t), mask)
        torch.testing.assert_close(out[:, n_pad:], short, rtol=1e-5, atol=1e-5)
        assert torch.isfinite(out).all()


def test_zero_adapters_give_the_base_dt_exactly():
    model = dt()
    x = inputs((4,))
    base = model(*x)
    inject_adapters(model, "adapter", bottleneck=4)  # gamma = beta = 0
    assert torch.equal(model(*x), base)
    n, l, d, h = 4, model.n_layers, model.hidden_dim, 4
    generated = {"down": torch.randn(n, l, d, h), "up": torch.randn(n, l, h, d),
                 "gamma": torch.zeros(n, l, d), "beta": torch.zeros(n, l, d)}
    assert torch.equal(model(*x, adapter=generated), base)
    generated["beta"] = torch.randn(n, l, d)
    assert not torch.allclose(model(*x, adapter=generated), base)


def test_ones_ia3_give_the_base_dt():
    model = dt()
    x = inputs((4,))
    base = model(*x)
    inject_adapters(model, "ia3")
    torch.testing.assert_close(model(*x), base, rtol=0, atol=0)


def test_shared_weights_broadcast_over_trailing_batch_dims():
    model = dt()
    x = inputs((3, 5))
    l, d, h = model.n_layers, model.hidden_dim, 4
    w = {"down": torch.randn(3, l, d, h), "up": torch.randn(3, l, h, d),
         "gamma": torch.randn(3, l, d), "beta": torch.randn(3, l, d)}
    shared = model(*x, adapter=w)
    expanded = {k: v[:, None].expand(3, 5, *v.shape[1:]) for k, v in w.items()}
    torch.testing.assert_close(model(*x, adapter=expanded), shared, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="prefix"):
        model(*x, adapter={k: v[:2] for k, v in w.items()})


def test_normalization_is_applied():
    model = dt()
    obs, act, rtg, t = inputs((2,))
    base = model(obs, act, rtg, t)
    model.normalizer.set(obs_loc=torch.full((OBS,), 2.0), obs_scale=torch.full((OBS,), 3.0), return_scale=5.0)
    torch.testing.assert_close(model(obs * 3.0 + 2.0, act, rtg * 5.0, t), base, rtol=1e-4, atol=1e-5)


def test_bad_inputs():
    model = dt()
    obs, act, rtg, t = inputs((2,))
    with pytest.raises(ValueError, match="obs_dim"):
        model(torch.randn(2, 20, OBS + 1), act, rtg, t)
    with pytest.raises(ValueError, match="act_dim"):
        model(obs, torch.randn(2, 20, ACT + 1), rtg, t)
    with pytest.raises(ValueError, match="context"):
        model(*inputs((2,), k=21))
    with pytest.raises(ValueError, match="divisible"):
        DecisionTransformer(OBS, ACT, embed_dim=30, n_heads=4)


def test_state_dict_round_trip():
    a = dt()
    a.normalizer.set(torch.randn(OBS), torch.rand(OBS) + 0.5, 7.0)
    inject_adapters(a, "adapter", 4, init="random")
    b = dt()
    inject_adapters(b, "adapter", 4)
    b.load_state_dict(a.state_dict())
    x = inputs((3,))
    assert torch.equal(a(*x), b(*x))


def test_bf16_autocast_close_to_fp32():
    model = dt(embed_dim=64)
    x = inputs((8,))
    ref = model(*x)
    with torch.autocast("cpu", torch.bfloat16):
        out = model(*x)
    assert out.dtype == torch.float32
    assert (out - ref).abs().max() < 0.05


def test_gradients_reach_every_parameter():
    model = dt()
    model.train()
    model(*inputs((4,))).pow(2).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("n_layers", [0, 1, 3])
@pytest.mark.parametrize("extra", ["none", "adapter", "ia3", "prompt"])
def test_predict_last_step_is_the_last_row_of_the_full_output(n_layers, extra):
    torch.manual_seed(0)
    model = dt(n_layers=n_layers, prompt_length=5 if extra == "prompt" else 0)
    if extra in ("adapter", "ia3") and n_layers:
        inject_adapters(model, extra, 4, init="random")
    obs, act, rtg, t = inputs((3,), k=9)
    mask = torch.ones(3, 9, dtype=torch.bool)
    mask[1, :4] = False  # a left-padded window
    kw = {}
    if extra == "prompt":
        kw["prompt"] = {"observation": torch.randn(3, 5, OBS), "return_to_go": torch.rand(3, 5, 1),
                        "timestep": torch.arange(5).expand(3, 5), "mask": torch.ones(3, 5, dtype=torch.bool)}
    full = model(obs, act, rtg, t, mask, **kw)
    with predict_last_step(model):
        last = model(obs, act, rtg, t, mask, **kw)
    assert not model.last_step_only  # restored
    assert last.shape == (3, 1, ACT)
    torch.testing.assert_close(last[:, 0], full[:, -1], rtol=1e-5, atol=1e-6)
