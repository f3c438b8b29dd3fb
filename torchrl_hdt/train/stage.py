"""The stage runner: resumable, atomically checkpointed training loops with progress and logs.

Every stage of the pipeline (DT pre-training, hypernetwork training, meta-IL, meta-LfO) is a
function ``step(iteration) -> metrics`` run by :class:`Stage` over a fixed number of iterations:

* every ``interval`` iterations (and at the end) the whole state is written to
  ``<directory>/<name>.pt`` as a TorchRL :class:`~torchrl.checkpoint.Checkpoint` archive (one ZIP
  file: a ``manifest.json`` and one component per entry): the stage's own record (iteration,
  ``done``, history), every object of ``state`` (modules, optimisers, generators, anything with
  ``state_dict``) and TorchRL's :class:`~torchrl.checkpoint.GlobalRNGState` (Python, NumPy, torch
  CPU and initialised accelerator RNGs). It is written to a temporary sibling and renamed into
  place (:func:`torchrl_hdt.io.atomic_path`), the one before kept as ``<name>.prev.pt``: a stage
  killed at any point resumes from its last checkpoint, losing at most the current interval, and
  ends in the same state as an uninterrupted run with the same seed;
* state payloads are ``torch.save`` files inside the archive, loaded with ``weights_only=True``
  and ``map_location="cpu"`` (``load_state_dict`` copies to the modules' devices); a damaged
  checkpoint (truncated, empty, garbage, not a stage's) falls back to the previous one with a
  warning, or, if both are, is an error naming the file, the stage and how to restart that stage
  only; stale temporaries of an interrupted save are removed when the stage starts;
* a finished stage's checkpoint is marked done: running it again loads the final state and returns
  at once (a no-op);
* the record keeps ``seconds``, the wall time its iterations took, summed over every resume (what
  a stage cost, even when it is read back from its checkpoint; ``None`` for checkpoints written
  before it was kept);
* the record keeps ``made_from``, what the stage's state was computed from that its directory's
  name does not say (e.g. how many iterations the model it trains against had: iteration counts
  are left out of checkpoint keys so that asking for more extends a stage): a checkpoint made
  from other values is refused, never resumed or read back (``None``, and checkpoints written
  before it was kept, are not checked; a resume stating nothing keeps the record's), or, where
  the caller asks (:meth:`Stage.set_aside_if_stale`), moved aside so the stage trains anew;
* the record keeps ``runs``, the :func:`~torchrl_hdt.train.provenance.environment` of every stretch
  of iterations it ran (threads, CPU, package versions, code), since the same settings give other
  weights elsewhere; a resume under another thread count or CPU kernel level is warned about, and
  :meth:`Stage.run` returns ``digest``, :func:`~torchrl_hdt.train.provenance.state_digest` of the
  final state (the same trained here or read back);
* a tqdm progress bar (each iteration's metrics at once), and metrics to a TorchRL logger
  (``log_scalar``) under ``<name>/``, sent when their iteration is checkpointed: the logger holds
  exactly the iterations the checkpoint does, so a resumed stage logs every step once, whatever
  the logger (a CSV file, TensorBoard, W&B), and no log is ever rewritten;
* Ctrl-C raises a ``KeyboardInterrupt`` whose message says which stage stopped where;
* ``writer=False`` (data-parallel ranks other than 0) reads rank 0's checkpoints and writes none.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import torch
from torchrl.checkpoint import Checkpoint, GlobalRNGState, StateDictCheckpointAdapter
from tqdm.auto import tqdm

from torchrl_hdt.io import atomic_path, remove_stale
from torchrl_hdt.train.provenance import environment, state_digest

__all__ = ["Stage", "GeneratorState"]

log = logging.getLogger("torchrl_hdt")

#: the checkpoint components every stage checkpoint holds besides its ``state``
RECORD, RNG = "stage", "rng"
#: state payloads are torch.save files, read back with weights_only=True
_TORCH_PAYLOAD = StateDictCheckpointAdapter(payload_format="torch")


class _Record:
    """The stage's own bookkeeping as a checkpoint component."""

    def __init__(self, iteration: int = 0, done: bool = False, history: list | None = None,
                 seconds: float | None = 0.0, made_from: dict | None = None, runs: list | None = None):
        self.iteration, self.done, self.history = iteration, done, list(history or [])
        self.seconds, self.made_from, self.runs = seconds, made_from, list(runs or [])

    def state_dict(self) -> dict:
        return {"iteration": self.iteration, "done": self.done, "history": self.history, "seconds": self.seconds,
                "made_from": self.made_from, "runs": self.runs}

    def load_state_dict(self, state: dict) -> None:
        self.iteration, self.done, self.history = int(state["iteration"]), bool(state["done"]), list(state["history"])
        self.seconds = state.get("seconds")  # None: written before the record kept it
        self.made_from = state.get("made_from")  # likewise
        self.runs = list(state.get("runs") or [])  # likewise: [] for checkpoints written before it was kept


def _scalars(metrics: Mapping[str, Any]) -> dict[str, float]:
    """The numbers among an iteration's metrics (what is logged and shown)."""
    return {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}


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
        logger: optional TorchRL logger (``CSVLogger``, ...): gets every iteration's numbers
            when that iteration is checkpointed (at most ``interval`` iterations after it ran).
        progress: show a tqdm progress bar.
        writer: write checkpoints (``False`` on the data-parallel ranks other than 0, which
            read rank 0's).
        made_from: what the state is computed from beyond the directory's key, JSON-like (e.g.
            ``{"pretrain_iterations": 400}`` for a stage training against a pre-trained DT); a
            checkpoint recording other values raises instead of being resumed.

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
        >>> first["iteration"], again["resumed_from"], again["seconds"] == first["seconds"]
        (5, 5, True)
    """

    def __init__(self, name: str, directory: str | Path, iterations: int, interval: int = 10,
                 logger=None, progress: bool = True, writer: bool = True, made_from: dict | None = None):
        if iterations < 0 or interval < 1:
            raise ValueError("iterations must be >= 0 and interval >= 1")
        self.name, self.directory = name, Path(directory)
        self.iterations, self.interval = iterations, interval
        self.made_from = None if made_from is None else dict(made_from)
        self.logger, self.progress, self.writer = logger, progress, writer
        self.path = self.directory / f"{name}.pt"
        self.previous = self.directory / f"{name}.prev.pt"

    @property
    def done(self) -> bool:
        """Whether the stage has a finished checkpoint."""
        record = self.record()
        return record is not None and record["done"]

    def record(self) -> dict | None:
        """``{"iteration", "done", "history", "seconds", "made_from", "runs"}`` of the newest readable
        checkpoint, ``None`` if there is none (the state is not loaded)."""
        record = self._read(None)
        return None if record is None else record.state_dict()

    def load(self, state: Mapping[str, Any]) -> dict | None:
        """Loads the newest readable checkpoint into ``state``'s objects (any of the stage's, by
        name) and the global RNGs, and returns its record; ``None`` if there is none."""
        record = self._read(state)
        return None if record is None else record.state_dict()

    def set_aside_if_stale(self, also: Iterable[str | Path] = ()) -> Path | None:
        """Moves a checkpoint that :meth:`run` would refuse (made from other values than this
        stage's ``made_from``), the one before it and the paths in ``also`` (e.g. the logs of the run
        that made it) into ``<directory>/made-from-<what>-<value>/`` (``<what>`` a ``made_from``
        key without its ``_iterations``: ``made-from-pretrain-400``; ``.1``, ``.2``, ... after a
        name already taken), so that the stage trains anew and nothing is deleted; returns that
        folder, ``None`` when nothing was stale (or this process writes no checkpoints). For a
        stage whose inputs were changed in place, e.g. a DT pre-trained further: a checkpoint fit
        to the old ones could only ever be read back against the wrong ones.

        Examples:
            >>> import tempfile, torch
            >>> d = tempfile.mkdtemp()
            >>> net = torch.nn.Linear(2, 1)
            >>> _ = Stage("fit", d, 1, progress=False, made_from={"pretrain_iterations": 4}).run(
            ...     {"net": net}, lambda i: {})
            >>> Stage("fit", d, 1, made_from={"pretrain_iterations": 8}).set_aside_if_stale().name
            'made-from-pretrain-4'
            >>> Stage("fit", d, 1, made_from={"pretrain_iterations": 8}).record() is None  # trains anew
            True
        """
        record = self.record() if self.writer else None
        made = None if record is None else record["made_from"]
        if None in (made, self.made_from) or made == self.made_from:
            return None
        what = "-".join(f"{k.removesuffix('_iterations')}-{v}" for k, v in made.items())
        aside = base = self.directory / f"made-from-{what}"
        n = 0
        while aside.exists():  # a name no earlier set-aside took
            n += 1
            aside = base.with_name(f"{base.name}.{n}")
        aside.mkdir()
        for path in (self.path, self.previous, *map(Path, also)):
            if path.exists():
                path.replace(aside / path.name)
        log.warning("%s: the checkpoint in %s was made from %s, this run's from %s: moved to %s, training anew",
                    self.name, self.directory, made, self.made_from, aside)
        return aside

    def _checkpoint(self, record: _Record, state: Mapping[str, Any]) -> Checkpoint:
        ckpt = Checkpoint(format="archive")
        ckpt.register(RECORD, record, adapter=_TORCH_PAYLOAD)
        ckpt.register(RNG, GlobalRNGState(), adapter=_TORCH_PAYLOAD)
        for name, value in state.items():
            ckpt.register(f"state.{name}", value, adapter=_TORCH_PAYLOAD)
        return ckpt

    def _save(self, state: Mapping[str, Any], iteration: int, history: list, seconds: float | None,
              runs: list) -> None:
        if not self.writer:
            return
        record = _Record(iteration, iteration >= self.iterations, history, seconds, self.made_from, runs)
        with atomic_path(self.path, previous=self.previous) as tmp:
            self._checkpoint(record, state).save(tmp)

    def _log(self, history: list, first: int) -> None:
        """Sends the numbers of iterations ``first`` onwards (``history[i]`` is iteration ``i``)."""
        if self.logger is not None:
            for it, metrics in enumerate(history[first:], start=first):
                for k, v in _scalars(metrics).items():
                    self.logger.log_scalar(f"{self.name}/{k}", v, step=it)

    def _damaged(self, reason: str) -> ValueError:
        return ValueError(f"checkpoint {self.path} of stage {self.name!r} is damaged ({reason}); restart "
                          f"this stage only by deleting it: rm -f {self.path} {self.previous}")

    def _read(self, state: Mapping[str, Any] | None) -> _Record | None:
        """Loads the newest readable checkpoint (``<name>.pt``, else ``<name>.prev.pt``) into
        ``state`` and the global RNGs (``state=None``: the record only); ``None`` if there is none."""
        errors = []
        for path in (self.path, self.previous):
            if not path.exists():
                continue
            record, lacks = _Record(), []
            try:
                names = set(Checkpoint.manifest(path)["components"])
                if not {RECORD, RNG} <= names:
                    raise ValueError("not a stage checkpoint")
                lacks = sorted(k for k in state or {} if f"state.{k}" not in names)
                if not lacks:
                    ckpt = self._checkpoint(record, state or {})
                    ckpt.load(path, components=None if state is not None else {RECORD}, map_location="cpu",
                              tensor_load_kwargs={"weights_only": True})
            except Exception as e:  # whatever a damaged file raises: CheckpointError, UnpicklingError, ...
                errors.append(f"{path.name}: {type(e).__name__}: {(str(e) or 'no message').splitlines()[0]}")
                continue
            if lacks:
                raise self._damaged(f"it lacks {lacks}")
            if errors:
                log.warning("%s: %s; resuming from the previous checkpoint %s (iteration %d)",
                            self.name, errors[0], path, record.iteration)
            return record
        if errors:
            raise self._damaged("; ".join(errors))
        return None

    def run(self, state: Mapping[str, Any], step: Callable[[int], Mapping[str, float]]) -> dict:
        """Runs (or resumes, or skips) the stage.

        Args:
            state: everything that must survive an interruption, by name: objects with
                ``state_dict()`` / ``load_state_dict()`` (wrap generators in :class:`GeneratorState`).
            step: ``step(iteration) -> {metric: value}``, one iteration of work; numbers are
                logged, every value is kept in the history.

        Returns:
            ``{"iteration", "resumed_from", "history", "seconds", "runs", "digest"}``: ``history``
            is the list of every iteration's metrics and ``seconds`` the wall time of every
            iteration run so far, both restored from the checkpoint on resume (``seconds`` is
            ``None`` when a checkpoint written before it was kept holds part of the work);
            ``runs`` where each stretch of iterations ran (see the module docstring; a checkpoint
            written before it was kept leaves its iterations out) and ``digest`` the final
            state's.
        """
        if self.writer:
            remove_stale(self.directory, self.path.name)  # of an interrupted save
        start, history, spent, runs = 0, [], 0.0, []
        record = self._read(state)
        if record is not None:
            start, history, spent, runs = record.iteration, record.history, record.seconds, record.runs
            if None not in (record.made_from, self.made_from) and record.made_from != self.made_from:
                raise ValueError(f"{self.path} was made from {record.made_from}, this run's {self.name} from "
                                 f"{self.made_from}: it would be read back against what it was not trained on; "
                                 f"delete it to redo this stage (rm -f {self.path} {self.previous}) or use another "
                                 "directory")
            if self.made_from is None:  # a caller stating nothing keeps what the checkpoint records
                self.made_from = record.made_from
            if start > self.iterations:  # resuming would silently hand back a longer-trained state
                raise ValueError(f"{self.path} holds {start} iterations of {self.name}, more than the "
                                 f"{self.iterations} asked for; use another directory or delete it")
            log.info("%s: resuming from iteration %d/%d (%s)", self.name, start, self.iterations, self.path)
        resumed_from = start
        if start >= self.iterations:
            return {"iteration": start, "resumed_from": resumed_from, "history": history, "seconds": spent,
                    "runs": runs, "digest": state_digest(state)}
        here = environment()
        before = runs[-1] if runs else None
        changed = [k for k in ("threads", "cpu_capability") if before is not None and before.get(k) != here[k]]
        if changed:  # the same settings give other weights: say so where it happens
            now, then = (", ".join(f"{k} {run.get(k)}" for k in changed) for run in (here, before))
            log.warning("%s: resuming at iteration %d with %s, where the checkpoint trained with %s: the result "
                        "will differ from an uninterrupted run under either", self.name, start, now, then)
        bar = tqdm(total=self.iterations, initial=start, desc=self.name, disable=not self.progress,
                   dynamic_ncols=True, leave=True)
        tic, saved, recorded = time.perf_counter(), start, spent
        try:
            for it in range(start, self.iterations):
                metrics = dict(step(it))
                history.append(metrics)
                scalars = _scalars(metrics)
                bar.set_postfix({k: f"{v:.4g}" for k, v in list(scalars.items())[:4]}, refresh=False)
                bar.update(1)
                if (it + 1) % self.interval == 0 or it + 1 == self.iterations:
                    # this run's time on top of what the checkpoint recorded
                    recorded = None if spent is None else spent + time.perf_counter() - tic
                    self._save(state, it + 1, history, recorded, [*runs, {"iterations": [start, it + 1], **here}])
                    self._log(history, saved)  # after the save: a resume redoes (and logs) only what it lacks
                    saved = it + 1
        except KeyboardInterrupt:  # say where: the message of the command's one line
            raise KeyboardInterrupt(f"stage {self.name} stopped in iteration {it + 1} of {self.iterations} "
                                    f"(checkpointed: {saved} iterations, {self.path})") from None
        finally:
            bar.close()
        log.info("%s: %d iterations in %.1f s", self.name, self.iterations - start, time.perf_counter() - tic)
        return {"iteration": self.iterations, "resumed_from": resumed_from, "history": history, "seconds": recorded,
                "runs": [*runs, {"iterations": [start, self.iterations], **here}], "digest": state_digest(state)}
