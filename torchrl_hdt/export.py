"""An adapted policy in one file: the DT with its adapters (or fine-tuned weights) as safetensors.

:func:`export_policy` writes every parameter and buffer of the fine-tuned DT (the pre-trained
weights, the injected adapters or IA3 scales, and the state normalisation ``normalizer.*``: the
training tasks' statistics) with ``safetensors``, and in the file's metadata what rebuilds it:
the model spec (backbone sizes, adapter kind and size, what was fine-tuned), ``obs_dim``,
``act_dim``, the context ``K``, and optionally the return to condition on and free-form notes (e.g.
the task). :func:`load_policy` rebuilds the same DT from the spec, injects the same adapters,
loads the weights strictly (a missing or extra tensor is an error) and returns a ready window actor
(:func:`~torchrl_hdt.modules.make_dt_actor`), or with ``rollout=True`` an env policy
(:class:`~torchrl_hdt.modules.RolloutContext`), in eval mode.

What an adaptation fine-tunes is in ``Adaptation.actor`` (:func:`~torchrl_hdt.train.adapt.prepare_adaptation`)::

    export_policy(adaptation.actor, get_model("hdt-small"), obs_dim, act_dim, "policy.safetensors",
                  target_return=demo_return)
    policy = load_policy("policy.safetensors", rollout=True)   # reads observation, return_to_go, step_count
    env.rollout(300, policy)

``python -m torchrl_hdt.export FILE`` (or ``torchrl-hdt-policy FILE``) prints a file's metadata.
Prompt-tuned PDT policies are not exported (their prompt is built from a demonstration).

Examples:
    >>> import tempfile, torch
    >>> from torchrl_hdt.modules import inject_adapters, make_dt_actor
    >>> from torchrl_hdt.presets import get_model, build_model
    >>> spec = get_model("hdt-small")
    >>> dt, _ = build_model(spec, obs_dim=6, act_dim=2)
    >>> _ = inject_adapters(dt, "adapter", 16, init="random")
    >>> path = export_policy(make_dt_actor(dt), spec, 6, 2, f"{tempfile.mkdtemp()}/p.safetensors")
    >>> load_metadata(path)["spec"]["adapter"]["bottleneck"]
    16
    >>> type(load_policy(path)).__name__
    'TensorDictModule'
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any, Sequence

from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_hdt.modules import RolloutContext, inject_adapters, make_dt_actor
from torchrl_hdt.modules.specs import AdapterSpec, BackboneSpec, HDTSpec

__all__ = ["export_policy", "load_policy", "load_metadata", "FORMAT"]

FORMAT = "torchrl_hdt.policy/1"


def _backbone(actor: nn.Module) -> nn.Module:
    """The DT inside a window actor (or the DT itself)."""
    if isinstance(actor, TensorDictModule):
        actor = actor.module
    if not hasattr(actor, "blocks") or not hasattr(actor, "normalizer"):
        raise ValueError(f"export_policy needs a DT window actor (make_dt_actor) or a DT; got {type(actor).__name__}"
                         " (prompt-tuned PDT policies are not exported)")
    return actor


def export_policy(actor: nn.Module, spec: HDTSpec, obs_dim: int, act_dim: int, path: str | Path, *,
                  context: int | None = None, target_return: float | None = None,
                  notes: dict | None = None) -> Path:
    """Writes ``actor``'s DT (adapters and normalisation included) and its rebuild metadata to
    ``path`` (see the module docstring).

    Args:
        actor: the adapted window actor (``Adaptation.actor``) or its DT.
        spec: the model spec it was built from (e.g. ``get_model(cfg.model)``).
        obs_dim, act_dim: the suite's sizes.
        path: the ``.safetensors`` file.
        context: K for the env policy (default: the spec's backbone context).
        target_return: the return-to-go to condition on (e.g. the demonstration's), kept for the user.
        notes: JSON-serialisable extras (task name, seed, ...).
    """
    from safetensors.torch import save_model

    dt = _backbone(actor)
    if spec.finetune == "prompt":
        raise ValueError("prompt-tuned (finetune='prompt') policies are not exported")
    kinds = {kind for block in dt.blocks for kind in ("adapter", "ia3") if getattr(block, kind, None) is not None}
    expected = {spec.adapter.kind} if spec.finetune == "adapter" else set()
    if kinds != expected:
        raise ValueError(f"the DT holds adapters {sorted(kinds)} but spec fine-tunes {sorted(expected)} "
                         f"(finetune={spec.finetune!r}, adapter kind {spec.adapter.kind!r})")
    meta = {"format": FORMAT, "spec": dataclasses.asdict(spec), "obs_dim": int(obs_dim), "act_dim": int(act_dim),
            "context": int(context or spec.backbone.context), "target_return": target_return,
            "notes": notes or {}}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(dt, str(path), metadata={"torchrl_hdt": json.dumps(meta)})
    return path


def load_metadata(path: str | Path) -> dict:
    """The metadata :func:`export_policy` wrote (``spec``, ``obs_dim``, ``act_dim``, ``context``,
    ``target_return``, ``notes``)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no exported policy at {path}")
    with safe_open(str(path), framework="pt") as f:
        raw = (f.metadata() or {}).get("torchrl_hdt")
    meta = json.loads(raw) if raw else {}
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a policy written by torchrl_hdt.export (format {meta.get('format')!r}, "
                         f"expected {FORMAT!r})")
    return meta


def _fields(cls, values: dict) -> dict:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in values.items() if k in names}


def _spec(d: dict) -> HDTSpec:
    return HDTSpec(backbone=BackboneSpec(**_fields(BackboneSpec, d["backbone"])),
                   adapter=AdapterSpec(**_fields(AdapterSpec, d["adapter"])), hypernet=None,
                   finetune=d["finetune"])


def load_policy(path: str | Path, device: Any = "cpu", rollout: bool = False) -> TensorDictModule | RolloutContext:
    """The policy in ``path`` rebuilt (see the module docstring), in eval mode on ``device``:
    a window actor writing ``"action_pred"``, or with ``rollout=True`` an env policy writing
    ``"action"`` from ``observation``, ``return_to_go`` and ``step_count``."""
    from safetensors.torch import load_model

    meta = load_metadata(path)
    spec = _spec(meta["spec"])
    dt = spec.backbone.build(meta["obs_dim"], meta["act_dim"])
    if spec.finetune == "adapter":
        inject_adapters(dt, spec.adapter.kind, spec.adapter.bottleneck)
    load_model(dt, str(path), strict=True)
    actor = make_dt_actor(dt.to(device)).eval()
    if rollout:
        return RolloutContext(actor, meta["context"], meta["obs_dim"], meta["act_dim"])
    return actor


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Print the metadata of a policy written by torchrl_hdt.export.")
    parser.add_argument("path", help="the .safetensors file")
    args = parser.parse_args(argv)
    try:
        meta = load_metadata(args.path)
        policy = load_policy(args.path)
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    meta["parameters"] = sum(p.numel() for p in policy.parameters())
    print(json.dumps(meta, indent=1))


if __name__ == "__main__":
    main()
