"""Model presets reproducing the paper's Tables 6-7, and their parameter counts (the training
presets, how long each stage runs, are :data:`~torchrl_hdt.train.config.TRAINING_PRESETS`).

``python -m torchrl_hdt.presets`` prints, for every model preset, the DT, hypernetwork and fine-tuned
parameter counts (Meta-World sizes by default: 39-dim observations, 4-dim actions);
``--json`` prints one machine-readable object.

Examples:
    >>> counts = count_parameters(MODEL_PRESETS["hdt"], obs_dim=39, act_dim=4)
    >>> counts["finetuned"]  # 4 blocks * (2 * 512 * 16 + 2 * 512)
    69632
"""
from __future__ import annotations

import argparse
import json

from dataclasses import replace

from torchrl_hdt.modules.adapters import adapter_parameters
from torchrl_hdt.modules.specs import AdapterSpec, BackboneSpec, HDTSpec

__all__ = ["MODEL_PRESETS", "get_model", "build_model", "count_parameters", "PAPER_SIZES"]

_LARGE = dict(embed_dim=512, n_layers=4, n_heads=8)
_SMALL = dict(embed_dim=128, n_layers=3, n_heads=1)

_MODELS: dict[str, HDTSpec] = {
    "hdt": HDTSpec(BackboneSpec(**_LARGE), AdapterSpec("adapter", 16)),
    "hdt-medium": HDTSpec(BackboneSpec(embed_dim=128, n_layers=6, n_heads=4), AdapterSpec("adapter", 16)),
    "hdt-small": HDTSpec(BackboneSpec(**_SMALL), AdapterSpec("adapter", 16)),
    "hdt-hidden-8": HDTSpec(BackboneSpec(**_LARGE), AdapterSpec("adapter", 8)),
    "hdt-hidden-4": HDTSpec(BackboneSpec(**_LARGE), AdapterSpec("adapter", 4)),
    "hdt-hidden-2": HDTSpec(BackboneSpec(**_LARGE), AdapterSpec("adapter", 2)),
    "hdt-ia3": HDTSpec(BackboneSpec(**_LARGE), AdapterSpec("ia3")),
    # PDT: prompt of 150 evenly spaced demo steps; prompt-tuning updates 150 * (obs_dim + 1) values
    "pdt": HDTSpec(BackboneSpec(**_LARGE, prompt_length=150), AdapterSpec("none"), None, "prompt"),
    "dt": HDTSpec(BackboneSpec(**_LARGE), AdapterSpec("none"), None, "full"),
    # the baselines at hdt-small's backbone (the reproduction's small scale compares equal sizes);
    # PDT's prompt is 50 demo steps here (150 at the paper size) to keep CPU attention affordable
    "hdt-ia3-small": HDTSpec(BackboneSpec(**_SMALL), AdapterSpec("ia3")),
    "pdt-small": HDTSpec(BackboneSpec(**_SMALL, prompt_length=50), AdapterSpec("none"), None, "prompt"),
    "dt-small": HDTSpec(BackboneSpec(**_SMALL), AdapterSpec("none"), None, "full"),
    # the paper's adapter-size ablation at hdt-small's backbone
    "hdt-small-hidden-8": HDTSpec(BackboneSpec(**_SMALL), AdapterSpec("adapter", 8)),
    "hdt-small-hidden-4": HDTSpec(BackboneSpec(**_SMALL), AdapterSpec("adapter", 4)),
    "hdt-small-hidden-2": HDTSpec(BackboneSpec(**_SMALL), AdapterSpec("adapter", 2)),
}

#: the model presets, each spec named after its key
MODEL_PRESETS: dict[str, HDTSpec] = {name: replace(spec, name=name) for name, spec in _MODELS.items()}

#: the paper's numbers (Tables 6-7): DT, hypernetwork, fine-tuned parameters
PAPER_SIZES = {
    "hdt": (13.1e6, 2.3e6, 69e3), "hdt-medium": (1.3e6, None, 26e3), "hdt-small": (0.7e6, None, 13e3),
    "hdt-hidden-8": (13.1e6, None, 37e3), "hdt-hidden-4": (13.1e6, None, 20e3),
    "hdt-hidden-2": (13.1e6, None, 12e3), "hdt-ia3": (13e6, 0.2e6, 6e3), "pdt": (13e6, None, 6e3),
    "dt": (13e6, None, 13e6), "hdt-ia3-small": (None, None, None), "pdt-small": (None, None, None),
    "dt-small": (0.7e6, None, 0.7e6), "hdt-small-hidden-8": (None, None, None),
    "hdt-small-hidden-4": (None, None, None), "hdt-small-hidden-2": (None, None, None),
}


def get_model(model: str | HDTSpec) -> HDTSpec:
    """The spec of a model preset by name (a spec is returned as it is)."""
    if isinstance(model, HDTSpec):
        return model
    if model not in MODEL_PRESETS:
        raise ValueError(f"unknown model preset {model!r}; available: {', '.join(MODEL_PRESETS)}")
    return MODEL_PRESETS[model]


def build_model(spec: HDTSpec | str, obs_dim: int, act_dim: int):
    """``(backbone, hypernet or None)`` for a spec or model preset name (``spec.build``, which
    calls its ``_target_``)."""
    return get_model(spec).build(obs_dim, act_dim)


def count_parameters(spec: HDTSpec | str, obs_dim: int = 39, act_dim: int = 4) -> dict[str, int]:
    """DT, hypernetwork and fine-tuned parameter counts of a model."""
    spec = get_model(spec)
    backbone, hypernet = build_model(spec, obs_dim, act_dim)
    n_dt = sum(p.numel() for p in backbone.parameters())
    n_hyper = 0 if hypernet is None else sum(p.numel() for p in hypernet.parameters())
    if spec.finetune == "adapter":
        spec.adapter.build(backbone)
        n_ft = sum(p.numel() for p in adapter_parameters(backbone))
    elif spec.finetune == "prompt":
        n_ft = spec.backbone.prompt_length * (obs_dim + 1)
    else:
        n_ft = n_dt
    return {"dt": n_dt, "hypernet": n_hyper, "finetuned": n_ft, "total": n_dt + n_hyper + (
        n_ft if spec.finetune == "adapter" else 0), "finetuned_percent": 100.0 * n_ft / n_dt}


def _fmt(n: float | None) -> str:
    if n is None:
        return "-"
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.1f}K"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--obs-dim", type=int, default=39, help="observation size (Meta-World: 39)")
    parser.add_argument("--act-dim", type=int, default=4, help="action size (Meta-World: 4)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.obs_dim < 1 or args.act_dim < 1:
        parser.error(f"--obs-dim and --act-dim must be >= 1, got {args.obs_dim} and {args.act_dim}")
    rows = {name: count_parameters(spec, args.obs_dim, args.act_dim) for name, spec in MODEL_PRESETS.items()}
    if args.json:
        print(json.dumps({"obs_dim": args.obs_dim, "act_dim": args.act_dim, "models": rows}, indent=1))
        return
    print(f"obs_dim={args.obs_dim} act_dim={args.act_dim}")
    head = f"{'model':<14}{'DT':>10}{'paper':>9}{'hypernet':>10}{'paper':>9}{'fine-tuned':>12}{'paper':>9}{'%DT':>8}"
    print(head)
    print("-" * len(head))
    for name, c in rows.items():
        p_dt, p_h, p_ft = PAPER_SIZES[name]
        print(f"{name:<14}{_fmt(c['dt']):>10}{_fmt(p_dt):>9}{_fmt(c['hypernet'] or None):>10}"
              f"{_fmt(p_h):>9}{c['finetuned']:>12,}{_fmt(p_ft):>9}{c['finetuned_percent']:>7.2f}%")


if __name__ == "__main__":
    main()
