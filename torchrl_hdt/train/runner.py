"""The experiment loop of adaptation: every (task, seed) of one method in one setting, resumable.

:func:`run_adaptation` is what the examples and the reproduction run after
:func:`~torchrl_hdt.train.pipeline.run_offline`. For each task it takes ONE demonstration (its
actions only in meta-IL), conditions on its return, builds what the method fine-tunes
(:func:`~torchrl_hdt.train.adapt.prepare_adaptation`), evaluates greedily before, adapts, and
evaluates again; every episode's seed comes from
:func:`~torchrl_hdt.train.protocol.episode_seeds`. Each (task, seed) result is written atomically
to ``<out_dir>/<task>/seed<seed>/result.json`` as soon as it is done, so an interrupted run
resumes at the next one. Stage metrics go to a TorchRL logger (``logger="csv"`` by default:
``<out_dir>/logs/``, see :func:`~torchrl_hdt.record.loggers.make_logger`). With ``videos=N``, N
greedy episodes before and after adaptation (before only for ``"no-ft"``), seeded as the greedy
evaluation's, are recorded (:mod:`torchrl_hdt.record.videos`) as the logger's videos
``<setting>-<task>-seed<seed>-before_<i>`` / ``-after_<i>``, and their key frames as
``frames-before.pt`` / ``frames-after.pt`` (uint8 ``[N, 6, H, W, 3]``) beside ``result.json``
(for :func:`~torchrl_hdt.train.figures.plot_key_frames`).

Settings:

* ``"no-ft"``: evaluation only (the paper's "Train" column on training tasks, "no-FT" on test
  tasks);
* ``"meta-il"``: Algorithm 4 on the demonstration's expert actions (optionally evaluated at
  intermediate update counts: ``il_curve``);
* ``"meta-lfo"``: Algorithm 2 from the demonstration without actions.

Examples:
    >>> from torchrl_hdt.train.runner import TaskResult
    >>> TaskResult("s3_2-g1_1", 0, "meta-lfo", before=0.2, after=0.9).gain
    0.7
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import torch

from torchrl_hdt.baselines.adapt import BaselineAdaptation
from torchrl_hdt.baselines.offline import BaselineOffline
from torchrl_hdt.baselines.simpl import SimplOffline
from torchrl_hdt.baselines.simpl_adapt import SimplAdaptation
from torchrl_hdt.collectors.online import make_rollout_env
from torchrl_hdt.envs.suite import Suite, Task
from torchrl_hdt.io import atomic_path, read_json, write_json
from torchrl_hdt.record.loggers import flat_hparams, resolve_logger
from torchrl_hdt.record.videos import key_frames, record_episodes
from torchrl_hdt.train.adapt import Adaptation, demo_without_actions, meta_il, meta_lfo, prepare_adaptation
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.distributed import barrier, world
from torchrl_hdt.train.evaluate import evaluate, first_success
from torchrl_hdt.train.pipeline import Offline
from torchrl_hdt.train.protocol import episode_seeds, settings_key
from torchrl_hdt.train.provenance import models_digest

__all__ = ["SETTINGS", "ONLINE_KEYS", "TaskResult", "adaptation_dir", "run_adaptation"]

SETTINGS = ("no-ft", "meta-il", "meta-lfo")
#: what :attr:`TaskResult.online` keeps of a meta-LfO iteration's history
ONLINE_KEYS = ("episodes", "return", "greedy_return", "best_return", "selected", "updates", "loss")
log = logging.getLogger("torchrl_hdt")


@dataclass
class TaskResult:
    """One (task, seed) of a setting: greedy success before and after adaptation, and how it went.

    ``first_success``: 1-based online episode of the first success (meta-LfO; ``None``: none);
    ``curve``: ``[(online episodes or updates, success rate), ...]`` (meta-LfO: of the collected
    episodes; meta-IL: greedy, at the ``il_curve`` update counts);
    ``online``: meta-LfO's iterations, each ``{"episodes", "return", ...}`` with what the method
    logs of :data:`ONLINE_KEYS` (the greedy episodes' mean return, how many stored episodes
    trained, updates, loss): where a person sees whether the updates help or hurt;
    ``offline_seed``: the seed of the expert data and offline models it adapted (the
    reproduction's ``--offline-seeds``; :func:`run_adaptation` leaves it 0);
    ``models``: :func:`~torchrl_hdt.train.provenance.models_digest` of those models (``""``:
    unknown, e.g. stored before it was kept).
    """

    task: str
    seed: int
    setting: str
    before: float
    after: float
    before_return: float = 0.0
    after_return: float = 0.0
    first_success: int | None = None
    curve: list = field(default_factory=list)
    wall_s: float = 0.0
    online: list = field(default_factory=list)
    offline_seed: int = 0
    models: str = ""

    @property
    def gain(self) -> float:
        return round(self.after - self.before, 6)

    def to_dict(self) -> dict:
        return asdict(self)


#: ``lfo`` settings added after results were stored, with the value those results ran: left out of
#: the adaptation keys at that value
LFO_ADDED = {"exploration": "uniform", "noise_std": 0.2, "returns_to_go": "relabeled", "keep_best": False,
             "keep_best_ties": "earlier", "noise_correlation": 0.0}


def adaptation_dir(out_dir: str | Path, offline: Offline, cfg: PipelineConfig, setting: str,
                   init: str = "hypernet") -> Path:
    """``<out_dir>/<setting>-<model>-<init>-<key>``: one directory per setting, method and
    everything that made its models (the offline key) and its adaptation settings (the other
    setting's group is left out: a meta-IL sweep reuses the no-FT and meta-LfO results)."""
    unread = {"log", *{"no-ft": ("il", "lfo"), "meta-il": ("lfo",), "meta-lfo": ("il",)}.get(setting, ())}
    adaptation = {k: v for k, v in cfg.to_dict().items() if k not in unread}  # e.g. what is logged changes no result
    if "lfo" in adaptation:  # nor how many processes step the episodes; settings added since, at their
        # defaults (what every result before them ran), leave the keys as they were
        adaptation["lfo"] = {k: v for k, v in adaptation["lfo"].items()
                             if k != "collector_workers" and LFO_ADDED.get(k, object()) != v}
    # in offline.key already (where the paper's value leaves it unchanged), so results keep their directories
    adaptation["offline"] = {k: v for k, v in adaptation["offline"].items()
                             if k not in ("hypernet_demos", "hypernet_demo_crop", "lr_schedule")}
    return Path(out_dir) / f"{setting}-{cfg.model_name}-{init}-{settings_key(offline.key, adaptation, setting, init)}"


def _check(setting: str, init: str, seeds: Sequence[int]) -> None:
    if setting not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}")
    if init not in ("hypernet", "random"):
        raise ValueError(f"init must be 'hypernet' or 'random', got {init!r}")
    if not seeds or any(int(s) < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct non-negative integers, got {list(seeds)}")


class DTAdaptation:
    """A DT-based method's adaptation of one (task, seed) in the calls :func:`run_adaptation` makes
    (``evaluate``, ``meta_il``, ``meta_lfo``; the offline-RL baselines make the same ones:
    :class:`~torchrl_hdt.baselines.adapt.BaselineAdaptation`)."""

    def __init__(self, adaptation: Adaptation, suite: Suite, cfg: PipelineConfig):
        self.adaptation, self.suite, self.cfg = adaptation, suite, cfg

    def evaluate(self, task: Task, target_return: float, env, seeds: Sequence[int]) -> dict:
        return evaluate(self.suite, task, self.adaptation.actor, target_return, context=self.cfg.context, env=env,
                        autocast=self.cfg.autocast, seeds=seeds)

    def meta_il(self, *args, **kwargs) -> dict:
        return meta_il(self.adaptation, *args, **kwargs)

    def meta_lfo(self, *args, env=None, **kwargs) -> dict:
        # several collector workers make their own envs (lfo.collector_workers)
        return meta_lfo(self.adaptation, *args, env=env if self.cfg.lfo.collector_workers == 1 else None, **kwargs)


def _preparer(offline: Offline | BaselineOffline | SimplOffline, cfg: PipelineConfig, setting: str,
              init: str) -> Callable:
    """``prepare(demo without actions) -> adaptation`` of the method that made ``offline``: the
    adapters, prompt or DT :func:`~torchrl_hdt.train.adapt.prepare_adaptation` fine-tunes, a
    copy of an offline-RL baseline's agent, or of SiMPL's meta-trained high-level policy."""
    if isinstance(offline, SimplOffline):
        if setting == "meta-il":
            raise ValueError("SiMPL has no meta-IL: the paper runs it in meta-LfO only")
        return lambda demo: SimplAdaptation(offline)
    if isinstance(offline, BaselineOffline):
        if setting == "meta-lfo" and not offline.spec.online:
            raise ValueError(f"{offline.spec.algorithm} has no meta-LfO: the paper's appendix runs it offline only")
        return lambda demo: BaselineAdaptation(offline.new_agent(), offline.suite, offline.buffer)
    return lambda demo: DTAdaptation(prepare_adaptation(offline.spec, offline.backbone, offline.hypernet, demo,
                                                        init=init), offline.suite, cfg)


def _read_result(path: Path, setting: str, models: str = "") -> TaskResult:
    """The stored result at ``path``; refused when it names other models than ``models`` (the
    digest of the ones adapted now: a checkpoint retrained under its key, on another machine or
    thread count, is not the one the result was measured on). Results or models without a digest
    are not checked."""
    remedy = f"delete it to redo that (task, seed) of {setting} only: rm {path}"
    result = read_json(path, remedy)
    try:
        stored = TaskResult(**result)
    except TypeError:
        raise ValueError(f"{path} is damaged (fields {sorted(result)}); {remedy}") from None
    if stored.models and models and stored.models != models:
        raise ValueError(f"{path} was measured on other models (digest {stored.models}) than the ones under its "
                         f"key now ({models}): they were retrained since; {remedy}, or use another directory")
    return stored


def run_adaptation(offline: Offline | BaselineOffline | SimplOffline, cfg: PipelineConfig, setting: str,
                   tasks: Sequence[str | Task], seeds: Sequence[int], out_dir: str | Path, init: str = "hypernet",
                   logger="csv", progress: bool = True, il_curve: Sequence[int] = (),
                   videos: int = 0) -> list[TaskResult]:
    """Adapts ``offline``'s model to every task and seed (see the module docstring).

    Args:
        offline: from :func:`~torchrl_hdt.train.pipeline.run_offline` (or, for the offline-RL
            baselines, :func:`~torchrl_hdt.baselines.offline.run_baseline_offline`; for SiMPL,
            :func:`~torchrl_hdt.baselines.simpl.run_simpl_offline`).
        cfg: the pipeline settings (its ``il``, ``lfo``, ``eval`` and ``log`` groups).
        setting: ``"no-ft"``, ``"meta-il"`` or ``"meta-lfo"``.
        tasks: task names (any split; the caller decides which split it reports).
        seeds: adaptation seeds.
        out_dir: results go to ``<out_dir>/<task>/seed<seed>/`` (see :func:`adaptation_dir` for
            a directory named by the settings).
        init: ``"hypernet"`` (HDT) or ``"random"`` (HDT-Rand) adapters.
        logger: a TorchRL logger, a kind for :func:`~torchrl_hdt.record.loggers.make_logger`
            (``"csv"``, ``"tensorboard"``, ``"wandb"``, ``"mlflow"``: built under
            ``<out_dir>/logs`` with the config, setting and init as hparams), or ``None``.
        progress: show tqdm progress bars.
        il_curve: meta-IL update counts below ``cfg.il.iterations`` at which to evaluate too.
        videos: greedy episodes to record before and after adaptation per (task, seed) (0: none;
            DT-based methods only; rendering needs ``MUJOCO_GL=egl`` or ``osmesa``).

    Returns:
        one :class:`TaskResult` per (task, seed), task-major.
    """
    _check(setting, init, seeds)
    if not isinstance(videos, int) or videos < 0:
        raise ValueError(f"videos must be an integer >= 0, got {videos!r}")
    if videos and not isinstance(offline, Offline):  # the baselines and SiMPL have no window actor
        raise ValueError(f"videos are recorded for the DT-based methods only, not {type(offline).__name__}")
    prepare = _preparer(offline, cfg, setting, init)
    suite, out_dir = offline.suite, Path(out_dir)
    tasks = [suite.task(t) for t in tasks]
    if len({t.name for t in tasks}) != len(tasks):
        raise ValueError(f"tasks repeat: {[t.name for t in tasks]}")
    if setting == "meta-il" and any(not 0 < k < cfg.il.iterations for k in il_curve):
        raise ValueError(f"il_curve points must be in (0, {cfg.il.iterations}), got {list(il_curve)}")
    rank, world_size = world()  # under torchrun the ranks share the (task, seed) pairs
    if rank > 0:  # rank 0 logs and shows progress for the group
        logger, progress = None, False
    logger = resolve_logger(logger, out_dir, "logs", hparams={**flat_hparams(cfg), "setting": setting, "init": init})
    models = models_digest(getattr(offline, "provenance", {}))
    results, index = [], -1
    for task in tasks:
        demo = offline.dataset.demos(task.name)[0]
        lfo_demo = demo_without_actions(demo)  # checks the demo: keys, finite values
        target = float(lfo_demo["return_to_go"][0])  # condition on the demonstration's return
        for seed in seeds:
            index += 1
            path = out_dir / task.name / f"seed{seed}" / "result.json"
            if path.is_file():
                results.append(_read_result(path, setting, models))
                continue
            if index % world_size != rank:
                results.append(path)  # another rank's: read once every rank is done
                continue
            tic = time.perf_counter()
            torch.manual_seed(episode_seeds(seed, task.task_id, "eval-before", 0, 1)[0])  # HDT-Rand's init
            adaptation = prepare(lfo_demo)
            n_eval, n_lfo = cfg.eval.episodes, cfg.lfo.episodes_per_iteration
            eval_env = make_rollout_env(suite, task, n_eval, target)
            lfo_env = None
            if setting == "meta-lfo":  # one batch of envs serves both where the sizes agree
                lfo_env = eval_env if n_lfo == n_eval else make_rollout_env(suite, task, n_lfo, target)

            def greedy(stage: str, iteration: int = 0) -> dict:
                return adaptation.evaluate(task, target, eval_env, episode_seeds(seed, task.task_id, stage, iteration,
                                                                                 n_eval))

            def record(when: str) -> None:
                if videos:
                    frames = record_episodes(suite, task, adaptation.adaptation.actor, target, logger,
                                             f"{setting}-{task.name}-seed{seed}-{when}",
                                             episode_seeds(seed, task.task_id, f"eval-{when}", 0, videos),
                                             context=cfg.context, autocast=cfg.autocast)
                    with atomic_path(path.parent / f"frames-{when}.pt") as tmp:
                        torch.save(key_frames(frames, 6).clone(), tmp)

            try:
                before, curve, first, online = greedy("eval-before"), [], None, []
                record("before")
                if setting == "no-ft":
                    after = before
                elif setting == "meta-il":
                    name = f"meta_il-{task.name}-seed{seed}"
                    if il_curve:  # a stage left by an interrupted run kept no curve points: redo it (short)
                        for stale in (f"{name}.pt", f"{name}.prev.pt"):
                            (path.parent / stale).unlink(missing_ok=True)
                    for i, k in enumerate(il_curve):  # the stage extends: k updates, then more
                        adaptation.meta_il(demo, cfg.replace(il={"iterations": k}), path.parent, seed, logger,
                                           progress, name)
                        curve.append((k, greedy("eval-curve", i)["success_rate"]))
                    adaptation.meta_il(demo, cfg, path.parent, seed, logger, progress, name)
                    after = greedy("eval-after")
                    curve = [(0, before["success_rate"]), *curve, (cfg.il.iterations, after["success_rate"])]
                else:
                    lfo = adaptation.meta_lfo(suite, task, lfo_demo, cfg, path.parent, seed=seed, logger=logger,
                                              progress=progress, name=f"meta_lfo-{task.name}-seed{seed}", env=lfo_env)
                    after = greedy("eval-after")
                    history = lfo["history"]
                    first = first_success([h["success"] or [] for h in history])
                    curve = [(h["episodes"], h["success_rate"]) for h in history]
                    online = [{k: h[k] for k in ONLINE_KEYS if h.get(k) is not None} for h in history]
                if setting != "no-ft":  # no-ft's "after" is its "before"
                    record("after")
            except KeyboardInterrupt as e:
                raise KeyboardInterrupt(f"{setting} of task {task.name} seed {seed}: "
                                        f"{e or 'stopped while evaluating'}") from None
            finally:
                eval_env.close()
                if lfo_env is not None and lfo_env is not eval_env:
                    lfo_env.close()
            result = TaskResult(task.name, int(seed), setting, before["success_rate"], after["success_rate"],
                                before["mean_return"], after["mean_return"], first, [list(c) for c in curve],
                                round(time.perf_counter() - tic, 2), online, models=models)
            write_json(path, result.to_dict())
            results.append(result)
            log.info("%s %s seed %d: success %.2f -> %.2f (%.0f s)", setting, task.name, seed,
                     result.before, result.after, result.wall_s)
    barrier()
    return [_read_result(r, setting, models) if isinstance(r, Path) else r for r in results]
