"""Where the models run: ``PipelineConfig.device`` (``"auto"``: CUDA when torch sees one).

Models (the DT, the hypernetwork, adapters, prompts) live on the device; the expert data, the
online buffer and the envs stay on the CPU. Batches cross over in one place each:
:class:`~torchrl_hdt.train.learner.Learner` moves every training batch to its parameters' device
(from pinned host memory, without blocking, on CUDA), and
:class:`~torchrl_hdt.modules.RolloutContext` moves the envs' observations to its actor's device
and the actions back.

Examples:
    >>> resolve_device("cpu")
    device(type='cpu')
    >>> resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    True
    >>> import torch
    >>> from tensordict import TensorDict
    >>> to_device(TensorDict(x=torch.zeros(2)), torch.device("cpu"))["x"].device
    device(type='cpu')
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["resolve_device", "to_device", "module_device"]


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """The ``torch.device`` of a config value: ``"auto"`` (CUDA if available, else the CPU),
    ``"cpu"``, ``"cuda"``, ``"cuda:1"``... An unknown name or an absent GPU is refused at once."""
    if isinstance(device, torch.device):
        resolved = device
    elif device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            resolved = torch.device(device)
        except (RuntimeError, TypeError):
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}") from None
    if resolved.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device={device!r} but torch sees no CUDA device (a CPU build, or no GPU); "
                             "use device=auto or device=cpu")
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise ValueError(f"device={device!r} but only {torch.cuda.device_count()} CUDA device(s) exist")
    return resolved


def to_device(batch: TensorDictBase, device: torch.device) -> TensorDictBase:
    """``batch`` on ``device``: unchanged where it already is; to CUDA through pinned host memory
    with a non-blocking copy (the next kernel on the stream waits for it)."""
    if batch.device == device:
        return batch
    if device.type == "cuda" and (batch.device is None or batch.device.type == "cpu"):
        return batch.pin_memory().to(device, non_blocking=True)
    return batch.to(device)


def module_device(module, default: torch.device | None = None) -> torch.device | None:
    """The device of a module's first parameter (or buffer); ``default`` when it has none."""
    for tensors in (module.parameters, module.buffers):
        for t in tensors():
            return t.device
    return default
