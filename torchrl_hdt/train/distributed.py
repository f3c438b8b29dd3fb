"""Data-parallel offline training over ``torch.distributed``, launched by ``torchrun``.

    torchrun --nproc_per_node 2 examples/meta_lfo.py           # 2 processes, gloo on the CPU
    torchrun --nproc_per_node 8 examples/meta_lfo.py device=cuda   # 8 GPUs, nccl

Under ``torchrun`` (``WORLD_SIZE`` > 1) DT pre-training and hypernetwork training run data-parallel:

* every rank draws the same batch indices and gathers only its share of every task's windows
  (``MultiTaskSampler(shard=(rank, world_size))``), so the ranks' shards together are the batch
  one process would draw, and every rank's generator state is the same;
* :func:`all_reduce_gradients` sums the ranks' gradients of their summed losses and their counts
  of valid steps in one collective, so an update equals the single-process update on the union
  of the shards (the masked mean over all of them), clipping and AdamW included, but for dropout:
  every rank draws its own masks for its shard, so a model with dropout (the presets': 0.1) trains
  to slightly other weights than one process would (tests compare at dropout 0);
* rank 0 collects the data, writes every checkpoint and logs; the others wait for it
  (:func:`barrier`), read its checkpoints, and a resumed run resumes every rank alike.

Gradients are reduced by hand rather than by ``DistributedDataParallel``: a stage trains a part
of the actor (the DT, or the hypernetwork that writes the adapters of a frozen DT) that the loss
calls from inside, not through a wrapper's ``forward``. One flat all-reduce per update is what DDP's
single bucket would do.

Examples:
    >>> world()  # a single process
    (0, 1)
"""
from __future__ import annotations

import os

import torch
from torch import distributed as dist

__all__ = ["init_distributed", "world", "is_main", "barrier", "broadcast_module", "all_reduce_gradients",
           "local_device"]


def world() -> tuple[int, int]:
    """``(rank, world_size)``: ``(0, 1)`` outside a process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_main() -> bool:
    """Whether this process writes checkpoints, logs and results (rank 0)."""
    return world()[0] == 0


def local_device(device: torch.device) -> torch.device:
    """Under ``torchrun`` on GPUs, ``cuda`` becomes this process's own GPU (``LOCAL_RANK``)."""
    if device.type == "cuda" and device.index is None and "LOCAL_RANK" in os.environ:
        return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return device


def init_distributed(device: torch.device) -> tuple[int, int]:
    """Joins the process group ``torchrun`` set up (``WORLD_SIZE`` > 1: gloo on the CPU, nccl on
    GPUs); a no-op for a single process or when already joined. Returns :func:`world`."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return world()


def barrier() -> None:
    """Waits for every rank (a no-op for a single process)."""
    if world()[1] > 1:
        dist.barrier()


def broadcast_module(module: torch.nn.Module) -> None:
    """Rank 0's parameters and buffers to every rank (a fresh model starts alike everywhere)."""
    if world()[1] == 1:
        return
    with torch.no_grad():
        for t in (*module.parameters(), *module.buffers()):
            dist.broadcast(t.data, 0)


def all_reduce_gradients(params: list[torch.nn.Parameter], loss_sum: torch.Tensor, count: torch.Tensor) -> float:
    """Turns every rank's gradients of its *summed* loss into the gradients of the mean over all
    ranks' ``count`` valid steps, in one flat all-reduce; returns that mean loss.

    A single process (or a group of one) just divides: the result is the plain mean.
    """
    with_grad = [p for p in params if p.grad is not None]
    flat = torch.cat([*(p.grad.reshape(-1).float() for p in with_grad),
                      loss_sum.detach().float().reshape(1), count.float().reshape(1)])
    if world()[1] > 1:
        dist.all_reduce(flat)
    total = flat[-1].clamp_min(1.0)
    offset = 0
    for p in with_grad:
        n = p.numel()
        p.grad.copy_((flat[offset:offset + n] / total).view_as(p.grad))
        offset += n
    return float(flat[-2] / total)
