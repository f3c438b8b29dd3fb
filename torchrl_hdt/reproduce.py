"""Reproduce the paper's comparison: every method, one command, an honest protocol.

    python -m torchrl_hdt.reproduce --suite pointmaze --scale small               # the test split
    python -m torchrl_hdt.reproduce --suite pointmaze --scale small --split validation lfo.lr=1e-4
    python -m torchrl_hdt.reproduce --suite pointmaze --summary --json            # stored tables only

For every method (HDT, HDT-Rand, HDT-IA3, PDT, DT; ``--methods``, which also takes the ablations and
the offline-RL baselines BC, TD3+BC, CQL and IQL, and SiMPL) it trains the offline models
once (shared where they agree: see :mod:`torchrl_hdt.train.methods`), evaluates the pre-trained
model on training tasks (the paper's "Train" column), then adapts it to every task of the reported
split in meta-IL and meta-LfO (``--settings``), the latter under each named rule (``--rules``:
``reward`` reads rewards only, the default; ``success`` reads the success criterion; ``paper`` is
Algorithm 2 as written; see :data:`~torchrl_hdt.train.selection.LFO_RULES`). The baselines'
meta-LfO is online RL on every transition it collects: they run once, under the first rule's
greedy episodes, and their rows' rule reads ``online RL``.
``--explore greedy uniform:0.2 gaussian:0.2`` adapts nothing: it measures how far each
exploration takes one batch of episodes per task from the greedy policy's
(:mod:`torchrl_hdt.train.exploration`) and writes ``results-<split>/exploration.{md,json}``.

The protocol (:mod:`torchrl_hdt.train.protocol`): the validation split is carved from the training
tasks and held out of both offline stages; tune adaptation settings with ``--split validation``
and report ``--split test`` once with the chosen ones. Every episode has its own seed. One offline
model per method is one draw: ``--offline-seeds 0 1 2`` collects the expert data and trains every
method's models once per seed (``<root>/data-seed<seed>`` beside seed 0's ``<root>/data``) and pools
them into one row per method whose ± is the spread over the models, the one a difference between
methods has to exceed. Everything resumes: run the same command again after an interruption.
One process holds a run directory; to share it, start the processes together under ``torchrun``
(``torchrun --standalone --nproc_per_node 2 -m torchrl_hdt.reproduce ... --threads 1``: the
offline stages data-parallel, the (task, seed) adaptations shared out; DT-based methods only).

Pipeline settings are Hydra overrides after the flags (``lfo.lr=1e-4 eval.episodes=20``: the
groups and fields of :class:`~torchrl_hdt.train.config.PipelineConfig`, checked before any work),
applied to the ``--scale`` training preset.

Writes ``<run-dir>/<suite>-<observation>-<scale>/results-<split>/``: ``table.md`` (the paper's
Table 1 rows and per-task meta-LfO, Table 2), ``results.json`` (every row and every (task, seed)
result), figures (success against online episodes, meta-LfO's returns per task, meta-IL against updates,
per-task bars, t-SNE of the generated adapters; on PointMaze the goal probe of
:mod:`torchrl_hdt.train.probe`, and what measuring the table cost, offline and adaptation, as each
part recorded it when it ran); ``--docs`` also merges this run's methods (not the rows earlier
runs left in the run directory) into ``docs/results/reproduce/``, which ``--summary`` reads.
Runs of method subsets build one table: the methods of an earlier run stay in
it, a method run again replaces its row (:mod:`torchrl_hdt.train.comparison`; each row keeps the
machine it was measured on).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import re
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

import torch

from torchrl_hdt.baselines.offline import BaselineOffline, run_baseline_offline
from torchrl_hdt.baselines.simpl import SimplOffline, run_simpl_offline
from torchrl_hdt.envs.suite import Suite, available_suites, get_suite, task_names
from torchrl_hdt.io import read_json, write_json
from torchrl_hdt.lock import lock_directory
from torchrl_hdt.precision import machine_summary
from torchrl_hdt.presets import count_parameters
from torchrl_hdt.train.adapt import demo_without_actions, prepare_adaptation
from torchrl_hdt.train.comparison import IDENTITY, SETTINGS, update_comparison
from torchrl_hdt.train.compose import compose_pipeline
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.distributed import is_main
from torchrl_hdt.train.exploration import exploration_spread, parse_exploration, spread_table
from torchrl_hdt.train.figures import generated_adapters, plot_tsne
from torchrl_hdt.train.methods import ABLATIONS, BASELINES, METHODS, ONLINE_RL_RULE, SCALES, get_method
from torchrl_hdt.train.pipeline import run_main, run_offline
from torchrl_hdt.train.probe import goal_probe
from torchrl_hdt.train.protocol import SPLITS, episode_seeds, evenly_spaced, settings_key, task_splits
from torchrl_hdt.train.runner import adaptation_dir, run_adaptation
from torchrl_hdt.train.selection import LFO_RULES, rule_settings
from torchrl_hdt.train.tables import ROW_KEYS, markdown_table, summarize_row

__all__ = ["main", "reproduce", "summary_rows"]

log = logging.getLogger("torchrl_hdt")
DOCS = Path(__file__).resolve().parents[1] / "docs" / "results" / "reproduce"
OBSERVATIONS = ("goal-observable", "goal-hidden")
#: the adaptation seed whose evaluation episodes measure the Train column, whatever ``--seeds`` holds:
#: processes that split the seeds between run-directory copies (``--seeds 1``, ``--seeds 2``) read one back
TRAIN_SEED = 0


#: a Hydra override (``key=value``, ``+key=value``, ``++key=value``, ``~key``): anywhere among the flags
OVERRIDE = re.compile(r"^(\+{1,2}|~)?[A-Za-z_][\w.@/-]*(=|$)")


def parse_args(argv=None) -> argparse.Namespace:
    argv = sys.argv[1:] if argv is None else list(argv)
    is_override = [not a.startswith("-") and OVERRIDE.match(a) and ("=" in a or a.startswith("~")) for a in argv]
    overrides = [a for a, o in zip(argv, is_override) if o]
    p = argparse.ArgumentParser(prog="python -m torchrl_hdt.reproduce", description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="pointmaze",
                   help="pointmaze, metaworld-ml45 or metaworld-ml45-one-goal (one goal variation per task; "
                        "default: pointmaze)")
    p.add_argument("--scale", default="small", choices=SCALES, help="training preset and model size (default: small)")
    p.add_argument("--observation", default="", choices=("", *OBSERVATIONS),
                   help="PointMaze: goal-observable (default) or goal-hidden; Meta-World is goal-hidden")
    p.add_argument("--methods", nargs="+", default=list(METHODS),
                   help=f"subset of {', '.join(METHODS)} (default: all), the ablations {', '.join(ABLATIONS)} "
                        f"or the offline-RL baselines {', '.join(BASELINES)}")
    p.add_argument("--settings", nargs="+", default=["meta-il", "meta-lfo"], help="meta-il and/or meta-lfo")
    p.add_argument("--rules", nargs="+", default=["reward"],
                   help=f"meta-LfO rules: {', '.join(LFO_RULES)} (each sets lfo.train_on, lfo.imitate_exploration "
                        "and lfo.greedy_episodes; overriding them otherwise is refused)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="adaptation seeds (default: 0 1 2)")
    p.add_argument("--offline-seeds", nargs="+", type=int, default=[0], metavar="SEED",
                   help="seeds of the expert data and offline models: each draws both anew, rows pool them and "
                        "their ± is over the models (default: 0)")
    p.add_argument("--split", default="test", choices=SPLITS[1:],
                   help="the tasks reported (default: test; validation: training tasks held out of both offline "
                        "stages, drawn, or data.validation_set=novel-objects for ML45's tasks with objects no "
                        "training task has; new-starts: PointMaze's held-out tasks from start cells in neither "
                        "split, a validation split for that shift)")
    p.add_argument("--tasks", nargs="+", default=[],
                   help="subset of the split's tasks, space- or comma-separated (a,b or a b)")
    p.add_argument("--train-tasks", type=int, default=10,
                   help="training tasks evaluated for the Train column (adaptation seed 0's episodes, whatever "
                        "--seeds holds; 0: none)")
    p.add_argument("--il-curve", nargs="*", type=int, default=[], help="meta-IL update counts evaluated too")
    p.add_argument("--explore", nargs="+", default=[], metavar="EXPLORATION",
                   help="instead of adapting: how far each exploration (greedy, uniform:<eps>, gaussian:<std>, "
                        "gaussian:<std>:<correlation>) "
                        "takes one batch of episodes per task from the greedy policy's, before any update "
                        "(torchrl_hdt.train.exploration; DT-based methods)")
    p.add_argument("--explore-episodes", type=int, default=20, help="episodes per exploration and task (--explore)")
    p.add_argument("overrides", nargs="*", default=[], metavar="key=value",
                   help="pipeline settings as Hydra overrides, anywhere among the flags, e.g. lfo.lr=1e-4 "
                        "(PipelineConfig groups and fields)")
    p.add_argument("--episode-steps", type=int, default=0, help="episode length (0: the suite's)")
    p.add_argument("--run-dir", default="runs/reproduce", help="data, checkpoints, results (default: runs/reproduce)")
    p.add_argument("--workers", type=int, default=2, help="expert collection processes")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--docs", nargs="?", const=DOCS, default=None, type=Path, metavar="DIR",
                   help="also merge this run's rows, tables and figures into DIR (default: docs/results/reproduce/, "
                        "which --summary reads; --summary --docs DIR reads DIR's)")
    p.add_argument("--summary", action="store_true", help="print the stored tables, train nothing")
    p.add_argument("--json", action="store_true", help="with --summary: one JSON object {'rows': [...]}")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args([a for a, o in zip(argv, is_override) if not o])
    if args.overrides:  # words that are neither a flag's value nor key=value were dropped silently before
        p.error(f"unrecognised arguments {args.overrides}: pipeline settings are key=value overrides")
    args.overrides = overrides
    args.tasks = task_names(args.tasks)
    return args


def _observation(args) -> str:
    if args.suite.startswith("metaworld"):
        if args.observation == "goal-observable":
            raise ValueError("Meta-World agents see the goal-hidden observation only")
        return "goal-hidden"
    return args.observation or "goal-observable"


def _validate(args) -> None:
    """Every option checked before any work starts."""
    if args.suite not in available_suites():
        raise ValueError(f"unknown suite {args.suite!r}; available: {', '.join(available_suites())}")
    for m in args.methods:
        get_method(m)
    for r in args.rules:
        if r not in LFO_RULES:
            raise ValueError(f"unknown meta-LfO rule {r!r}; available: {', '.join(LFO_RULES)}")
    for s in args.settings:
        if s not in ("meta-il", "meta-lfo"):
            raise ValueError(f"unknown setting {s!r}; use meta-il and/or meta-lfo")
    for name, values in (("--methods", args.methods), ("--rules", args.rules), ("--settings", args.settings),
                         ("--seeds", args.seeds), ("--offline-seeds", args.offline_seeds), ("--tasks", args.tasks)):
        if len(set(values)) != len(values):
            raise ValueError(f"{name} repeats a value: {values}")
    if any(s < 0 for s in [*args.seeds, *args.offline_seeds]):
        raise ValueError(f"--seeds and --offline-seeds must be >= 0, got {args.seeds} and {args.offline_seeds}")
    if args.explore and args.offline_seeds != [0]:
        raise ValueError("--explore rolls out the offline seed 0's models only")
    if args.train_tasks < 0 or args.episode_steps < 0 or args.threads < 1 or args.workers < 1:
        raise ValueError("--train-tasks and --episode-steps must be >= 0, --threads and --workers >= 1")
    for name in args.explore:
        parse_exploration(name)
    if args.explore and ("greedy" not in args.explore or args.explore_episodes < 1):
        raise ValueError("--explore compares with the greedy policy: list greedy, and --explore-episodes >= 1")
    not_dt = [m for m in args.methods if get_method(m).kind in ("baseline", "simpl")]
    if args.explore and not_dt:
        raise ValueError("--explore runs the DT-based methods only (the baselines explore their own way)")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not_dt:
        raise ValueError("under torchrun only the DT-based methods run: the offline-RL baselines' and SiMPL's "
                         "offline stages are not data-parallel; run them in one process")


def _refuse_rule_overrides(overrides: list[str], base: PipelineConfig, rules: list[str]) -> None:
    """The meta-LfO rules set ``lfo.train_on``, ``lfo.imitate_exploration`` and
    ``lfo.greedy_episodes`` over the pipeline settings; an override of one of them that a rule
    would replace is refused, not silently dropped."""
    named = {o.lstrip("+").split("=", 1)[0] for o in overrides}
    for rule in rules:
        for field, value in rule_settings(rule, base.lfo.episodes_per_iteration).items():
            ours = getattr(base.lfo, field)
            if f"lfo.{field}" in named and not (type(ours) is type(value) and ours == value):
                raise ValueError(f"lfo.{field}={ours!r} conflicts with the meta-LfO rule {rule!r}, which sets "
                                 f"lfo.{field}={value!r} ({', '.join(f'lfo.{k}' for k in LFO_RULES[rule])} "
                                 f"come from --rules; pick a rule, or drop the override)")


#: the refusal's advice when a second process asks for a run directory in use
SHARE_HINT = ("; to share one run directory's (task, seed) adaptations among processes, start them together: "
              "torchrun --standalone --nproc_per_node N -m torchrl_hdt.reproduce ... --threads 1")


class Plan(NamedTuple):
    """What one invocation runs, from its options (checked, nothing written yet)."""

    observation: str
    suite_kwargs: dict
    base: PipelineConfig
    suite: Suite
    splits: dict
    tasks: list
    root: Path


def plan(args) -> Plan:
    """Every option checked before any work starts (nothing is written)."""
    _validate(args)
    observation = _observation(args)
    suite_kwargs = {"goal_observable": observation == "goal-observable"} if args.suite == "pointmaze" else {}
    if args.episode_steps:
        suite_kwargs["max_episode_steps"] = args.episode_steps
    base = compose_pipeline(args.scale, args.overrides)
    if "meta-lfo" in args.settings:
        _refuse_rule_overrides(args.overrides, base, args.rules)
    suite = get_suite(args.suite, **suite_kwargs)
    splits = task_splits(suite, base.data.validation_tasks, validation_set=base.data.validation_set)
    tasks = [t.name for t in splits[args.split]]
    if not tasks:
        raise ValueError(f"{args.suite} has no {args.split} tasks (new-starts: PointMaze only)")
    if args.tasks:
        wanted = args.tasks
        unknown = [t for t in wanted if t not in tasks]
        if unknown:
            raise ValueError(f"--tasks {unknown} are not {args.split} tasks of {args.suite} ({', '.join(tasks)})")
        tasks = wanted
    return Plan(observation, suite_kwargs, base, suite, splits, tasks,
                Path(args.run_dir) / f"{args.suite}-{observation}-{args.scale}")


def reproduce(args) -> dict:
    """Runs (or resumes) the comparison, one process per run directory; returns the written
    ``results.json`` object."""
    p = plan(args)
    with lock_directory(p.root, "run directory", hint=SHARE_HINT):
        return _explore(args, p) if args.explore else _compare(args, p)


def _offline(method, args, p: Plan, cfg: PipelineConfig, logger, progress: bool, seed: int = 0):
    """A method's offline models (trained, resumed or read back) of one offline seed: its expert
    data (``<root>/data``, ``<root>/data-seed<seed>`` for the others) and its models' training."""
    data = p.root / ("data" if seed == 0 else f"data-seed{seed}")
    if method.kind in ("baseline", "simpl"):
        fit = run_baseline_offline if method.kind == "baseline" else run_simpl_offline
        return fit(args.suite, cfg, p.root, data, args.workers, seed, logger, progress=progress,
                   suite_kwargs=p.suite_kwargs)
    return run_offline(args.suite, cfg, p.root, data, args.workers, seed, logger,
                       train_hypernet=method.init == "hypernet", progress=progress, suite_kwargs=p.suite_kwargs)


def _adapt_model(method, off, cfg: PipelineConfig, args, p: Plan, rules: list, train_eval: list, logger,
                 progress: bool) -> dict:
    """``{rule: {setting: [TaskResult]}}`` of one offline model: the Train column on ``train_eval``,
    meta-IL (shared by the rules' rows) and meta-LfO under each rule, each read back where done."""
    def run(setting, task_names, seeds, c=cfg, **kw):
        return run_adaptation(off, c, setting, task_names, seeds,
                              adaptation_dir(p.root / "adapt", off, c, setting, method.init), init=method.init,
                              logger=logger, progress=progress,
                              videos=0 if method.kind in ("baseline", "simpl") else c.log.videos, **kw)

    shared = {"no-ft-train": run("no-ft", train_eval, [TRAIN_SEED]) if train_eval else []}
    if "meta-il" in args.settings and "meta-il" in method.adapts:
        shared["meta-il"] = run("meta-il", p.tasks, args.seeds, il_curve=args.il_curve)
    return {rule: {**shared, **({} if rule is None else {"meta-lfo": run(
        "meta-lfo", p.tasks, args.seeds, c=cfg.replace(lfo=rule_settings(rule, cfg.lfo.episodes_per_iteration)))})}
        for rule in rules}


def _explore(args, p: Plan) -> dict:
    """``--explore``: per method and task of the split, one batch of episodes per exploration
    (:func:`~torchrl_hdt.train.exploration.exploration_spread`, the model before adaptation,
    seed 0); each task's result is kept under ``<root>/explore/`` and read back by a rerun.
    Writes ``results-<split>/exploration.{md,json}``."""
    out, tables, results = p.root / f"results-{args.split}", [], {}
    for method in map(get_method, args.methods):
        cfg = p.base.replace(model=method.model(args.scale), **method.settings)
        off = _offline(method, args, p, cfg, None, not args.quiet)
        key = settings_key(off.key, method.init, args.explore, args.explore_episodes, cfg.context)
        directory = p.root / "explore" / f"{method.name}-{key}"
        per_task = {}
        for name in p.tasks:
            path = directory / f"{name}.json"
            if not path.is_file():
                task = p.suite.task(name)
                demo = demo_without_actions(off.dataset.demos(name)[0])
                torch.manual_seed(episode_seeds(0, task.task_id, "eval-before", 0, 1)[0])  # HDT-Rand's init
                adaptation = prepare_adaptation(off.spec, off.backbone, off.hypernet, demo, init=method.init)
                seeds = episode_seeds(0, task.task_id, "explore", 0, args.explore_episodes)
                spread = exploration_spread(p.suite, task, adaptation.actor, float(demo["return_to_go"][0]),
                                            args.explore, seeds, cfg.context, cfg.autocast)
                write_json(path, spread)
            per_task[name] = read_json(path, f"delete it to redo that task: rm {path}")
        results[method.label] = per_task
        tables.append(f"### {method.label}\n\n{spread_table(per_task)}")
    text = (f"# How far each exploration takes the episodes ({p.root.name}, {args.split} tasks: "
            f"{len(p.tasks)}; {args.explore_episodes} episodes per exploration and task, the same env seeds for "
            f"each; the models before adaptation)\n\n" + "\n\n".join(tables) + "\n")
    write_json(out / "exploration.json", {"meta": {"explorations": args.explore, "episodes": args.explore_episodes,
                                                   "tasks": p.tasks, "machine": machine_summary(),
                                                   "overrides": args.overrides}, "results": results})
    (out / "exploration.md").write_text(text)
    print(text)
    return results


def _compare(args, p: Plan) -> dict:
    observation, _, base, suite, splits, tasks, root = p
    split_of = {t.name: s for s, ts in splits.items() for t in ts}
    name = root.name
    out = root / f"results-{args.split}"
    # log.logger=csv|tensorboard|wandb|mlflow: a kind, so every model's stages log beside their
    # checkpoints and every adaptation directory in its own logs/ (methods never share a curve)
    logger = base.log.logger
    progress = not args.quiet
    rows, raw = [], {}
    timing, offline_seconds, train_evaluated, models = {}, {}, {}, {}
    tsne = probe = tsne_figure = None
    for method in map(get_method, args.methods):
        tic = time.perf_counter()
        cfg = base.replace(model=method.model(args.scale), **method.settings)
        rules = args.rules if "meta-lfo" in args.settings and "meta-lfo" in method.adapts else [None]
        if not method.selects_episodes:  # its online RL reads no rule but the first one's greedy episodes
            rules = rules[:1]
        results = {rule: defaultdict(list) for rule in rules}  # every offline seed's, pooled
        offline_seconds[method.label], models[method.label] = {}, {}
        for offline_seed in args.offline_seeds:
            off = _offline(method, args, p, cfg, logger, progress, offline_seed)
            # the Train column: greedy success on tasks this method's offline stages trained on
            train_eval = ([t.name for t in evenly_spaced(off.splits["train"], args.train_tasks)]
                          if args.train_tasks else [])
            measured = _adapt_model(method, off, cfg, args, p, rules, train_eval, logger, progress)
            for rule, settings in measured.items():
                for setting, task_results in settings.items():
                    results[rule][setting] += [dataclasses.replace(r, offline_seed=offline_seed)
                                               for r in task_results]
            if tsne is None and method.name == "hdt" and off.hypernet is not None and method.init == "hypernet" \
                    and is_main():  # the first offline seed's adapters
                demos = {t.name: demo_without_actions(off.dataset.demos(t.name)[0]) for t in suite.tasks}
                adapters = generated_adapters(off.hypernet, demos)
                tsne_figure, tsne = plot_tsne(adapters, split_of, out / "tsne_adapters.png",
                                              f"generated adapters, {name}")
                probe = _goal_probes(suite, off.splits, {"generated adapters": adapters,
                                                         "demo's last observation": {n: d["observation"][-1]
                                                                                     for n, d in demos.items()}})
            offline_seconds[method.label].update({k: v if v is None else round(v, 1) for k, v in off.seconds.items()})
            models[method.label].update(off.provenance)
        train_evaluated[method.label] = train_eval  # the same tasks for every offline seed
        finetuned, percent = _finetuned(off, suite)
        labels = dict(suite=args.suite, observation=observation, scale=args.scale, method=method.label,
                      split=args.split, finetuned=finetuned, finetuned_percent=round(percent, 3))
        for rule in rules:
            label = method.label + (f" [{rule}]" if rule and len(rules) > 1 else "")
            shown = rule if rule is None or method.selects_episodes else ONLINE_RL_RULE
            rows.append({**summarize_row(results[rule], rule=shown, **labels), "label": label})
            raw[label] = {k: [r.to_dict() for r in v] for k, v in results[rule].items()}
        timing[method.label] = round(time.perf_counter() - tic, 1)

    if not is_main():  # under torchrun: rank 0 writes the tables and figures
        return {"rows": rows}
    meta = {"suite": args.suite, "observation": observation, "scale": args.scale, "split": args.split,
            "tasks": tasks, "train_tasks_evaluated": train_evaluated, "seeds": args.seeds,
            "splits": {k: [t.name for t in v] for k, v in splits.items()},
            "config": base.to_dict(), "overrides": args.overrides, "rules": {r: LFO_RULES[r] for r in args.rules},
            "machine": machine_summary(), "machines": {label: machine_summary() for label in raw},
            "torch_threads": torch.get_num_threads(), "wall_time_s": timing, "offline_seconds": offline_seconds,
            "models": models,
            "tsne": tsne, "goal_probe": probe,
            SETTINGS: {label: {k: list(args.overrides) for k, v in results.items() if v}
                       for label, results in raw.items()}}
    # earlier runs of other methods on this run directory stay in its table (a method's row is replaced)
    new = {"meta": meta, "rows": rows, "results": raw}
    result, text = update_comparison(new, out)
    print(text)
    if args.docs:  # this run's methods only: the rows earlier runs left in the run directory stay out
        update_comparison(new, args.docs, stem=f"{name}-{args.split}", tsne=tsne_figure)
    return result


def _goal_probes(suite: Suite, splits: dict, features: dict[str, dict]) -> dict | None:
    """Per kind of features, how well a linear probe fit on the training tasks reads held-out
    tasks' goals from them (:func:`~torchrl_hdt.train.probe.goal_probe`; suites whose tasks name a
    goal cell, i.e. PointMaze; ``None`` otherwise)."""
    goals = {t.name: torch.tensor(t.params["goal"], dtype=torch.float64) for t in suite.tasks if "goal" in t.params}
    if not goals:
        return None
    fit = [t.name for t in splits["train"]]
    held_out = {k: [t.name for t in v] for k, v in splits.items() if k != "train"}
    return {kind: goal_probe(f, goals, fit, held_out) for kind, f in features.items()}


def _finetuned(off, suite: Suite) -> tuple[int, float]:
    """Fine-tuned parameters and their percentage of the model (a baseline fine-tunes all of its
    networks, SiMPL its high-level actor and critics)."""
    if isinstance(off, BaselineOffline):
        return off.agent.num_parameters, 100.0
    if isinstance(off, SimplOffline):
        finetuned = sum(p.numel() for p in off.learner.parameters())
        return finetuned, 100.0 * finetuned / off.num_parameters
    counts = count_parameters(off.spec, suite.obs_dim, suite.act_dim)
    return counts["finetuned"], counts["finetuned_percent"]


def summary_rows(directory: str | Path = DOCS, suite: str | None = None) -> list[dict]:
    """Every stored row (of ``docs/results/reproduce/*.json``), of one suite if given."""
    rows = []
    for path in sorted(Path(directory).glob("*.json")):
        for row in json.loads(path.read_text())["rows"]:
            if suite is None or row["suite"] == suite:
                rows.append({k: row.get(k) for k in ROW_KEYS})
    return rows


def main(argv=None) -> None:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if args.summary:
        rows = summary_rows(args.docs or DOCS, args.suite)
        if args.json:
            print(json.dumps({"rows": rows}, indent=1))
            return
        tables: dict[tuple, list[dict]] = {}  # one table per stored comparison
        for row in rows:
            tables.setdefault(tuple(row[k] for k in IDENTITY), []).append(row)
        for (suite, observation, scale, split), group in tables.items():
            print(f"## {suite}, {observation}, {scale} scale, {split} tasks\n\n{markdown_table(group)}\n")
        return
    torch.set_num_threads(args.threads)
    reproduce(args)


if __name__ == "__main__":
    run_main(main)
