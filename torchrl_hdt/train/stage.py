"""The stage runner: resumable, atomically checkpointed training loops with progress and logs.

Every stage of the pipeline (DT pre-training, hypernetwork training, meta-IL, meta-LfO) is a
function ``step(iteration) -> metrics`` run by :class:`Stage` over a fixed number of iterations:

* every ``interval`` iterations (and at the end) the whole state — modules, optimisers, random
  generators, the global torch / Python RNGs, anything with ``state_dict`` — is written to
  ``<directory>/<name>.pt`` atomically (temporary file, then ``os.replace``): a stage killed at
  any point resumes from its last checkpoint, losing at most the current interval, and ends in the
  same state as an uninterrupted run with the same seed;
* a finished stage's checkpoint is marked done: running it again loads the final state and returns
  at once (a no-op);
* a tqdm progress bar, and metrics to a TorchRL logger (``log_scalar``) under ``<name>/``.
"""
from __future__ import annotations

import logging
import os
import random
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import torch
from tqdm.auto import tqdm

__all__ = ["Stage", "GeneratorState", "atomic_save"]

log = logging.getLogger("torchrl_hdt")


def atomic_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temporary sibling, then ``os.replace``: readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class GeneratorState:
    """Gives a ``torch.Generator`` the ``state_dict`` / ``load_state_dict`` of a module."""

    def __init__(self, generator: torch.Generator):
        self.generator = generator

    def state_dict(self) -> dict:
        return {"state": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["state"])


class Stage:
    """A resumable loop of ``iterations`` steps.

    Args:
        name: the stage's name (file name of its checkpoint, prefix of its metrics).
        directory: where the checkpoint goes.
        iterations: total number of iterations.
        interval: checkpoint every ``interval`` iterations.
        logger: optional TorchRL logger (``CSVLogger``, ...).
        progress: show a tqdm progress bar.

    Examples:
        >>> import tempfile, torch
        >>> net = torch.nn.Linear(2, 1)
        >>> opt = torch.optim.SGD(net.parameters(), lr=0.1)
        >>> def step(i):
        ...     loss = net(torch.ones(1, 2)).pow(2).sum()
        ...     opt.zero_grad(); loss.backward(); opt.step()
        ...     return {"loss": loss.item()}
        >>> with tempfile.TemporaryDirectory() as d:
        ...     stage = Stage("fit", d, iterations=5, interval=2, progress=False)
        ...     first = stage.run({"net": net, "opt": opt}, step)
        ...     again = stage.run({"net": net, "opt": opt}, step)  # finished: a no-op
        >>> first["iteration"], again["resumed_from"]
        (5, 5)
    """

    def __init__(self, name: str, directory: str | Path, iterations: int, interval: int = 10,
                 logger=None, progress: bool = True):
        if iterations < 0 or interval < 1:
            raise ValueError("iterations must be >= 0 and interval >= 1")
        self.name, self.directory = name, Path(directory)
        self.iterations, self.interval = iterations, interval
        self.logger, self.progress = logger, progress
        self.path = self.directory / f"{name}.pt"

    @property
    def done(self) -> bool:
        """Whether the stage has a finished checkpoint."""
        if not self.path.exists():
            return False
        return bool(torch.load(self.path, weights_only=False)["done"])

    def _save(self, state: Mapping[str, Any], iteration: int, history: list) -> None:
        atomic_save({
            "iteration": iteration,
            "done": iteration >= self.iterations,
            "state": {k: v.state_dict() for k, v in state.items()},
            "torch_rng": torch.get_rng_state(),
            "python_rng": random.getstate(),
            "history": history,
        }, self.path)

    def _load(self, state: Mapping[str, Any]) -> tuple[int, list]:
        ckpt = torch.load(self.path, weights_only=False)
        missing = set(state) - set(ckpt["state"])
        if missing:
            raise RuntimeError(f"checkpoint {self.path} lacks {sorted(missing)}; delete it to restart")
        for k, v in state.items():
            v.load_state_dict(ckpt["state"][k])
        torch.set_rng_state(ckpt["torch_rng"])
        random.setstate(ckpt["python_rng"])
        return int(ckpt["iteration"]), list(ckpt["history"])

    def run(self, state: Mapping[str, Any], step: Callable[[int], Mapping[str, float]]) -> dict:
        """Runs (or resumes, or skips) the stage.

        Args:
            state: everything that must survive an interruption, by name: objects with
                ``state_dict()`` / ``load_state_dict()`` (wrap generators in :class:`GeneratorState`).
            step: ``step(iteration) -> {metric: value}``, one iteration of work; numbers are
                logged, every value is kept in the history.

        Returns:
            ``{"iteration", "resumed_from", "history"}``: ``history`` is the list of every
            iteration's metrics (restored from the checkpoint on resume).
        """
        start, history = 0, []
        if self.path.exists():
            start, history = self._load(state)
            if start > self.iterations:  # resuming would silently hand back a longer-trained state
                raise ValueError(f"{self.path} holds {start} iterations of {self.name}, more than the "
                                 f"{self.iterations} asked for; use another directory or delete it")
            log.info("%s: resuming from iteration %d/%d (%s)", self.name, start, self.iterations, self.path)
        resumed_from = start
        if start >= self.iterations:
            return {"iteration": start, "resumed_from": resumed_from, "history": history}
        bar = tqdm(total=self.iterations, initial=start, desc=self.name, disable=not self.progress,
                   dynamic_ncols=True, leave=True)
        tic = time.perf_counter()
        for it in range(start, self.iterations):
            metrics = dict(step(it))
            history.append(metrics)
            scalars = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
            if self.logger is not None:
                for k, v in scalars.items():
                    self.logger.log_scalar(f"{self.name}/{k}", v, step=it)
            bar.set_postfix({k: f"{v:.4g}" for k, v in list(scalars.items())[:4]}, refresh=False)
            bar.update(1)
            if (it + 1) % self.interval == 0 or it + 1 == self.iterations:
                self._save(state, it + 1, history)
        bar.close()
        log.info("%s: %d iterations in %.1f s", self.name, self.iterations - start, time.perf_counter() - tic)
        return {"iteration": self.iterations, "resumed_from": resumed_from, "history": history}
