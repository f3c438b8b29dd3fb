import pytest
import torch

from torchrl_hdt.modules import (IA3, Adapter, DecisionTransformer, adapter_parameters,
                                 freeze_all_but_adapters, inject_adapters)
from torchrl_hdt.modules.adapters import adapter_delta


def test_adapter_formula():
    a = Adapter(8, 3, init="random")
    y = torch.randn(2, 5, 8)
    expected = (torch.nn.functional.gelu(y @ a.down) @ a.up) * a.gamma + a.beta
    torch.testing.assert_close(a(y), expected)


def test_adapter_has_no_biases_in_d_and_u():
    a = Adapter(8, 3)
    assert sorted(n for n, _ in a.named_parameters()) == ["beta", "down", "gamma", "up"]
    assert a.down.shape == (8, 3) and a.up.shape == (3, 8)


def test_per_sample_weights_match_shared_ones_row_by_row():
    y = torch.randn(4, 5, 8)
    w = {"down": torch.randn(4, 8, 3), "up": torch.randn(4, 3, 8), "gamma": torch.randn(4, 8),
         "beta": torch.randn(4, 8)}
    out = adapter_delta(y, **w)
    for i in range(4):
        torch.testing.assert_close(out[i], adapter_delta(y[i:i + 1], **{k: v[i] for k, v in w.items()})[0])


def test_inject_counts_and_placement():
    dt = DecisionTransformer(6, 2, embed_dim=32, n_layers=3)
    mods = inject_adapters(dt, "adapter", bottleneck=4)
    assert len(mods) == 3 and all(b.adapter is m for b, m in zip(dt.blocks, mods))
    assert sum(p.numel() for p in adapter_parameters(dt)) == 3 * (2 * 32 * 4 + 2 * 32)
    inject_adapters(dt, "ia3")
    assert all(isinstance(b.ia3, IA3) for b in dt.blocks)
    with pytest.raises(ValueError):
        inject_adapters(dt, "lora")


def test_inject_loads_generated_weights():
    dt = DecisionTransformer(6, 2, embed_dim=32, n_layers=2)
    w = {"down": torch.randn(1, 2, 32, 4), "up": torch.randn(1, 2, 4, 32), "gamma": torch.randn(1, 2, 32),
         "beta": torch.randn(1, 2, 32)}
    inject_adapters(dt, "adapter", 4, weights=w)
    assert torch.equal(dt.blocks[1].adapter.up, w["up"][0, 1])


def test_adapter_only_optimisation_leaves_the_dt_bit_identical():
    dt = DecisionTransformer(6, 2, embed_dim=32, n_layers=2)
    inject_adapters(dt, "adapter", 4)
    frozen = {k: v.clone() for k, v in dt.state_dict().items() if ".adapter." not in k}
    psi = freeze_all_but_adapters(dt)
    before = [p.clone() for p in psi]
    opt = torch.optim.Adam(psi, lr=1e-2)
    for _ in range(3):
        obs, act = torch.randn(4, 20, 6), torch.rand(4, 20, 2)
        loss = (dt(obs, act, torch.rand(4, 20, 1), torch.arange(20).expand(4, 20)) - act).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    for k, v in dt.state_dict().items():
        if k in frozen:
            assert torch.equal(v, frozen[k]), k
    assert all(not torch.equal(a, b) for a, b in zip(before, psi))
    assert all(p.grad is None for n, p in dt.named_parameters() if ".adapter." not in n)


def test_bad_init():
    with pytest.raises(ValueError):
        Adapter(8, 2, init="ones")
    with pytest.raises(ValueError):
        IA3(8, init="zeros")


@pytest.mark.parametrize("kind", ["adapter", "ia3"])
def test_one_definition_of_the_weights_names_and_shapes(kind):
    from torchrl_hdt.modules import HyperNetwork
    from torchrl_hdt.modules.adapters import WEIGHT_DIMS, weight_shapes

    shapes = weight_shapes(kind, 32, 4)
    module = Adapter(32, 4) if kind == "adapter" else IA3(32)
    assert {n: tuple(p.shape) for n, p in module.named_parameters()} == shapes
    assert list(module.as_mapping()) == list(shapes)
    hyper = HyperNetwork(6, 32, 2, bottleneck=4, kind=kind, embed_dim=8, z_dim=8)
    out = hyper(torch.randn(3, 10, 6), torch.rand(3, 10, 1), torch.arange(10).expand(3, 10))
    assert hyper.out_names == tuple(shapes)
    assert [tuple(o.shape) for o in out] == [(3, 2, *s) for s in shapes.values()]
    assert all(WEIGHT_DIMS[n] == len(s) for n, s in shapes.items())
    with pytest.raises(ValueError, match="kind must be one of"):
        weight_shapes("lora", 32, 4)
