"""What made a trained state beyond its settings: where each stretch of training ran, and a digest
of what it gave.

A checkpoint's key names its settings (:func:`~torchrl_hdt.train.pipeline.offline_keys`), but
the same settings give bit-identical weights only on the same software, CPU kernels, thread count
and precision: measured at the tiny scale, the intra-op thread count alone changes 45 of the
DT's 52 tensors. So every :class:`~torchrl_hdt.train.stage.Stage` records :func:`environment` for each
stretch of iterations it ran (a resume on another machine is a second stretch), and returns
:func:`state_digest` of its final state; :func:`models_digest` names the models an adaptation
result was measured on, and two stored tables can be seen to come from the same models or not.

Examples:
    >>> import torch
    >>> net = torch.nn.Linear(2, 1)
    >>> a = state_digest({"net": net})
    >>> a == state_digest({"net": net}), len(a)
    (True, 12)
    >>> with torch.no_grad():
    ...     net.bias += 1e-6
    >>> state_digest({"net": net}) == a
    False
    >>> sorted(environment())
    ['code', 'cpu', 'cpu_capability', 'threads', 'versions']
"""
from __future__ import annotations

import hashlib
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping

import torch

from torchrl_hdt.precision import machine_summary

__all__ = ["PACKAGES", "package_versions", "code_version", "environment", "state_digest", "stage_provenance",
           "models_digest", "describe_runs"]

#: the distributions whose versions change what a stage computes (the ones installed are recorded)
PACKAGES = ("torch", "torchrl", "tensordict", "numpy", "mujoco", "gymnasium", "gymnasium-robotics", "metaworld",
            "torchrl_hdt")


@lru_cache(maxsize=None)
def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    """``{distribution: version}`` of those of ``names`` that are installed."""
    versions = {}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return versions


@lru_cache(maxsize=None)
def code_version() -> str | None:
    """The git commit of the ``torchrl_hdt`` source tree (``+dirty`` with uncommitted changes to
    tracked files), ``None`` where it is not a git checkout (an installed wheel, an export)."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "") if commit else None


def environment() -> dict:
    """What a stretch of training ran under besides its settings: ``threads`` (torch's intra-op
    threads), ``cpu`` (:func:`~torchrl_hdt.precision.machine_summary`: the CPU, its bf16 units and
    the precision ``autocast="auto"`` takes there), ``cpu_capability`` (the SIMD level torch's
    kernels dispatch to, e.g. ``"AVX2"`` or ``"AVX512"``), ``versions``
    (:func:`package_versions`) and ``code`` (:func:`code_version`)."""
    return {"threads": torch.get_num_threads(), "cpu": machine_summary(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "versions": package_versions(),
            "code": code_version()}


def _feed(h, value: Any) -> None:
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, Mapping):
        h.update(b"{")
        for k in sorted(value, key=str):
            h.update(f"{k!s}:".encode())
            _feed(h, value[k])
        h.update(b"}")
    elif isinstance(value, (list, tuple)):
        h.update(b"[")
        for v in value:
            _feed(h, v)
        h.update(b"]")
    else:
        h.update(repr(value).encode())


def state_digest(state: Mapping[str, Any]) -> str:
    """Twelve hex digits naming the values of ``state``'s objects (modules, optimisers, anything
    with ``state_dict``; tensors by dtype, shape and bytes): equal for the same trained state
    whether it was trained in this process or read back from its checkpoint, different after any
    change of a single bit."""
    h = hashlib.sha1()
    _feed(h, {name: obj.state_dict() if hasattr(obj, "state_dict") else obj for name, obj in state.items()})
    return h.hexdigest()[:12]


def stage_provenance(done: Mapping) -> dict:
    """``{"digest", "runs"}`` of a stage's result (:meth:`~torchrl_hdt.train.stage.Stage.run`): what
    the offline stages' ``provenance`` keeps of each stage."""
    return {"digest": done["digest"], "runs": list(done["runs"])}


def models_digest(provenance: Mapping[str, Mapping]) -> str:
    """Twelve hex digits naming a model's offline stages together, from ``provenance``
    (``{"<checkpoint directory>/<stage>": {"digest": ...}}``, as the offline stages return it);
    ``""`` when any stage's digest is unknown.

    Examples:
        >>> models_digest({"a/pretrain": {"digest": "1"}}) != models_digest({"a/pretrain": {"digest": "2"}})
        True
        >>> models_digest({"a/pretrain": {"digest": None}})
        ''
    """
    digests = {stage: (p or {}).get("digest") for stage, p in provenance.items()}
    if not digests or None in digests.values():
        return ""
    return hashlib.sha1(repr(sorted(digests.items())).encode()).hexdigest()[:12]


def describe_runs(runs: list | None) -> str:
    """One line for a stage's stretches of training (:func:`environment` of each): threads, CPU
    capability, torch version, and the iterations of each where there were several.

    Examples:
        >>> describe_runs([{"iterations": [0, 100], "threads": 1, "cpu_capability": "AVX512",
        ...                 "versions": {"torch": "2.13.0"}}])
        '1 thread, AVX512, torch 2.13.0'
        >>> describe_runs(None)
        'not recorded'
    """
    if not runs:
        return "not recorded"

    def one(run: dict) -> str:
        threads = run.get("threads")
        return (f"{threads} thread{'' if threads == 1 else 's'}, {run.get('cpu_capability')}, "
                f"torch {run.get('versions', {}).get('torch')}")

    texts = [one(r) for r in runs]
    if len(set(texts)) == 1:
        return texts[0]
    return "; ".join(f"iterations {r['iterations'][0]}-{r['iterations'][1]}: {t}" for r, t in zip(runs, texts))
