"""Whether bf16 autocast pays on this machine: the ``autocast="auto"`` switch of the stages.

bf16 matmuls are fast only on hardware with native bf16 units: AMX or AVX512-BF16 on a CPU
(measured on an AMX Xeon: about 8x the fp32 matmul rate, twice the training rate of a small
transformer), a bf16-capable CUDA GPU. Elsewhere PyTorch falls back to slow kernels: measured on
an AVX2-only AMD EPYC, a 2048 x 2048 bf16 matmul ran at 0.2 GFLOP/s against 82 GFLOP/s in fp32,
so an always-on autocast made the small preset's DT pre-training 12x slower there (81 s against
7 s per iteration). Every stage therefore takes ``autocast=True | False | "auto"``, and
``"auto"`` (the presets' default) turns bf16 on only where :func:`bf16_is_fast` says so.

So ``"auto"`` trains in fp32 on one machine and in bf16 on another: checkpoint keys hold the
precision it resolves to (:func:`precision_key`), never the word ``"auto"`` alone for bf16, and
:func:`machine_summary` names both bf16 units, so a number says which precision made it.

Examples:
    >>> resolve_autocast(False), resolve_autocast(True)
    (False, True)
    >>> resolve_autocast("auto") == bf16_is_fast("cpu")
    True
    >>> precision_key(False), precision_key("auto") == ("auto-bf16" if bf16_is_fast("cpu") else "auto")
    (False, True)
"""
from __future__ import annotations

import functools
import os

import torch

__all__ = ["bf16_is_fast", "resolve_autocast", "precision_key", "machine_summary"]


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


@functools.lru_cache(maxsize=None)
def bf16_is_fast(device: str = "cpu") -> bool:
    """``True`` where bf16 matmuls run on native units of ``device`` (a device type string).

    CPU: AMX tiles or AVX512-BF16 (``torch.cpu``'s capability probes, else ``/proc/cpuinfo``);
    CUDA: ``torch.cuda.is_bf16_supported()``; anything else: ``False``.
    """
    device = torch.device(device).type
    if device == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device != "cpu":
        return False
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported",
                                                          "_is_avx512_bf16_supported")]
    if all(p is not None for p in probes):
        return any(bool(p()) for p in probes)
    return bool(_cpu_flags() & {"amx_bf16", "avx512_bf16"})


def machine_summary() -> str:
    """One line naming the CPU (model, logical CPUs, its native bf16 units: AMX and AVX512-BF16,
    and the precision ``autocast="auto"`` resolves to there) and a GPU if torch sees one: what every
    measured number is reported beside.

    Examples:
        >>> "CPUs" in machine_summary()
        True
    """
    model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    flags = _cpu_flags()
    text = (f"{model}, {os.cpu_count()} CPUs, amx_bf16 {'yes' if 'amx_bf16' in flags else 'no'}, "
            f"avx512_bf16 {'yes' if 'avx512_bf16' in flags else 'no'}, "
            f"auto precision {'bf16' if bf16_is_fast('cpu') else 'fp32'}")
    if torch.cuda.is_available():
        text += f", GPU {torch.cuda.get_device_name(0)}"
    return text


def resolve_autocast(autocast: bool | str, device: str | torch.device = "cpu") -> bool:
    """``autocast`` as a bool: ``True`` / ``False`` as given, ``"auto"``: :func:`bf16_is_fast`."""
    if isinstance(autocast, bool):
        return autocast
    if autocast == "auto":
        return bf16_is_fast(torch.device(device).type)
    raise ValueError(f"autocast must be True, False or 'auto', got {autocast!r}")


def precision_key(autocast: bool | str, device: str | torch.device = "cpu") -> bool | str:
    """What a checkpoint key holds of ``autocast``: the setting where it is a bool, and for
    ``"auto"`` the precision it resolves to on ``device``: ``"auto"`` where that is fp32 (the key
    every such checkpoint has always had) and ``"auto-bf16"`` where bf16, so fp32 and bf16 models
    never share a key."""
    if isinstance(autocast, bool):
        return autocast
    return "auto-bf16" if resolve_autocast(autocast, device) else "auto"  # a bad value is refused there
