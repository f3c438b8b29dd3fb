"""The stage runner: resumable, atomically checkpointed training loops with progress and logs.

Every stage of the pipeline (DT pre-training, hypernetwork training, meta-IL, meta-LfO) is a
function ``step(iteration) -> metrics`` run by :class:`Stage` over a fixed number of iterations:

* every ``interval`` iterations (and at the end) the whole state — modules, optimisers, random
  generators, the global torch / Python RNGs, anything with ``state_dict`` — is written to
  ``<directory>/<name>.pt`` atomically (temporary file, then ``os.replace``), the one before kept
  as ``<name>.prev.pt``: a stage killed at any point resumes from its last checkpoint, losing at
  most the current interval, and ends in the same state as an uninterrupted run with the same seed;
* checkpoints hold tensors, numbers, strings and containers only, and load with
  ``weights_only=True``; a damaged one (truncated, empty, garbage) falls back to the previous one
  with a warning, or, if both are, is an error naming the file, the stage and how to restart that
  stage only; stale temporaries of an interrupted save are removed when the stage starts;
* a finished stage's checkpoint is marked done: running it again loads the final state and returns
  at once (a no-op);
* a tqdm progress bar, and metrics to a TorchRL logger (``log_scalar``) under ``<name>/``;
* Ctrl-C raises a ``KeyboardInterrupt`` whose message says which stage stopped where.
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

#: what every stage checkpoint holds
CHECKPOINT_KEYS = {"iteration", "done", "state", "torch_rng", "python_rng", "history"}


def atomic_save(obj: Any, path: str | Path, previous: str | Path | None = None) -> None:
    """``torch.save`` to a hidden temporary sibling, then ``os.replace``: readers never see half a
    file, and a failed save (a full disk) removes its temporary.

    Args:
        previous: where the file at ``path`` is moved just before the new one replaces it (so the
            last two versions are kept).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(obj, tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if previous is not None and path.exists():
        os.replace(path, previous)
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
        writer: write checkpoints (``False`` on the data-parallel ranks other than 0, which
            read rank 0's).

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
                 logger=None, progress: bool = True, writer: bool = True):
        if iterations < 0 or interval < 1:
            raise ValueError("iterations must be >= 0 and interval >= 1")
        self.name, self.directory = name, Path(directory)
        self.iterations, self.interval = iterations, interval
        self.logger, self.progress, self.writer = logger, progress, writer
        self.path = self.directory / f"{name}.pt"
        self.previous = self.directory / f"{name}.prev.pt"

    @property
    def done(self) -> bool:
        """Whether the stage has a finished checkpoint."""
        ckpt = self._read()
        return ckpt is not None and bool(ckpt["done"])

    def _save(self, state: Mapping[str, Any], iteration: int, history: list) -> None:
        if not self.writer:
            return
        atomic_save({
            "iteration": iteration,
            "done": iteration >= self.iterations,
            "state": {k: v.state_dict() for k, v in state.items()},
            "torch_rng": torch.get_rng_state(),
            "python_rng": random.getstate(),
            "history": history,
        }, self.path, previous=self.previous)

    def _damaged(self, reason: str) -> ValueError:
        return ValueError(f"checkpoint {self.path} of stage {self.name!r} is damaged ({reason}); restart "
                          f"this stage only by deleting it: rm -f {self.path} {self.previous}")

    def _read(self) -> dict | None:
        """The newest readable checkpoint (``<name>.pt``, else ``<name>.prev.pt``), ``None`` if
        there is none."""
        errors = []
        for path in (self.path, self.previous):
            if not path.exists():
                continue
            try:
                ckpt = torch.load(path, weights_only=True, map_location="cpu")  # loads copy to the device
                if not isinstance(ckpt, dict) or not CHECKPOINT_KEYS <= ckpt.keys():
                    raise ValueError("not a stage checkpoint")
            except Exception as e:  # whatever a damaged file raises: EOFError, UnpicklingError, ...
                errors.append(f"{path.name}: {type(e).__name__}: {(str(e) or 'no message').splitlines()[0]}")
                continue
            if errors:
                log.warning("%s: %s; resuming from the previous checkpoint %s (iteration %d)",
                            self.name, errors[0], path, ckpt["iteration"])
            return ckpt
        if errors:
            raise self._damaged("; ".join(errors))
        return None

    def _load(self, ckpt: dict, state: Mapping[str, Any]) -> tuple[int, list]:
        missing = set(state) - set(ckpt["state"])
        if missing:
            raise self._damaged(f"it lacks {sorted(missing)}")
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
        for stale in self.directory.glob(f".{self.path.name}.tmp*") if self.writer else ():
            stale.unlink()  # of an interrupted save
        start, history = 0, []
        ckpt = self._read()
        if ckpt is not None:
            start, history = self._load(ckpt, state)
            if start > self.iterations:  # resuming would silently hand back a longer-trained state
                raise ValueError(f"{self.path} holds {start} iterations of {self.name}, more than the "
                                 f"{self.iterations} asked for; use another directory or delete it")
            log.info("%s: resuming from iteration %d/%d (%s)", self.name, start, self.iterations, self.path)
        resumed_from = start
        if start >= self.iterations:
            return {"iteration": start, "resumed_from": resumed_from, "history": history}
        bar = tqdm(total=self.iterations, initial=start, desc=self.name, disable=not self.progress,
                   dynamic_ncols=True, leave=True)
        tic, saved = time.perf_counter(), start
        try:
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
                    saved = it + 1
        except KeyboardInterrupt:  # say where: the message of the command's one line
            raise KeyboardInterrupt(f"stage {self.name} stopped in iteration {it + 1} of {self.iterations} "
                                    f"(checkpointed: {saved} iterations, {self.path})") from None
        finally:
            bar.close()
        log.info("%s: %d iterations in %.1f s", self.name, self.iterations - start, time.perf_counter() - tic)
        return {"iteration": self.iterations, "resumed_from": resumed_from, "history": history}
