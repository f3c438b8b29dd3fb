"""HDT meta-LfO end to end: expert data -> DT pre-training -> hypernetwork -> online adaptation.

Run with no arguments for the embedded default (PointMaze, the ``small`` preset, all 10 test
tasks; see the README for the measured time):

    python examples/meta_lfo.py

Every stage resumes from its checkpoint in ``--run-dir``: interrupt it and run the same command
again. ``python examples/meta_lfo.py --help`` lists the flags. The whole comparison against the
baselines is ``python -m torchrl_hdt.reproduce``.
"""
from __future__ import annotations

import logging
import random
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torchrl.record.loggers.csv import CSVLogger

from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.lock import lock_directory
from torchrl_hdt.train.distributed import is_main
from torchrl_hdt.train.pipeline import (PipelineArgs, adaptation_tasks, arg, parse_args, pipeline_config,
                                        run_main, run_offline, suite_kwargs)
from torchrl_hdt.train.results import print_table, save_plot, save_results, task_rows
from torchrl_hdt.train.runner import adaptation_dir, run_adaptation


@dataclass
class Args(PipelineArgs):
    """HDT meta-LfO: adapt to unseen tasks from one demonstration without actions."""

    budget: int = arg(0, "online episodes per task and seed, a multiple of the episodes per iteration "
                         "(0: the preset's)")


def main() -> None:
    args = parse_args(Args)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    log = logging.getLogger("meta_lfo")
    tic = time.perf_counter()

    # seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    # configuration, checked before any work starts
    run_dir = Path(args.run_dir)
    cfg = pipeline_config(args)
    torch.set_num_threads(args.threads)
    if args.budget:
        if args.budget < 0 or args.budget % cfg.lfo_episodes_per_iteration:
            raise ValueError(f"--budget must be a positive multiple of {cfg.lfo_episodes_per_iteration} "
                             f"(episodes per iteration), got {args.budget}")
        cfg = cfg.replace(lfo_iterations=args.budget // cfg.lfo_episodes_per_iteration)
    kwargs = suite_kwargs(args)
    tasks = adaptation_tasks(get_suite(args.suite, **kwargs), cfg, args.tasks)
    with lock_directory(run_dir, "run directory"):  # one process per run directory
        logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))

        # 1-3. expert data, DT pre-training (Algorithm 3), hypernetwork training (Algorithm 1)
        off = run_offline(args.suite, cfg, run_dir, args.data_dir or run_dir / "data", args.workers,
                          args.seed, logger, train_hypernet=args.init == "hypernet", suite_kwargs=kwargs)
        log.info("%s | %s | model %s", off.suite, off.dataset, cfg.model)

        # 4. meta-LfO (Algorithm 2) on every task, from its demonstration WITHOUT actions
        adapt_dir = adaptation_dir(run_dir / "adapt", off, cfg, "meta-lfo", args.init)  # one per setting
        rows = task_rows(run_adaptation(off, cfg, "meta-lfo", tasks, args.seeds, adapt_dir, init=args.init,
                                        logger=logger))

        if not is_main():  # under torchrun: rank 0 writes the table and the files
            return
        # 5. the table, results.json and the plot
        meta = {"suite": args.suite, "preset": args.preset, "model": cfg.model, "init": args.init,
                "seeds": args.seeds, "observation": getattr(off.suite, "observation_note", ""),
                "config": cfg.to_dict(), "wall_time_s": round(time.perf_counter() - tic, 1)}
        print_table(rows, title=f"meta-LfO on {args.suite}, {cfg.model} ({args.init} init), preset {args.preset}")
        save_results(run_dir / "results.json", rows, meta)
        save_results(adapt_dir / "results.json", rows, meta)  # kept per setting
        save_plot(run_dir / "success_vs_episodes.png", rows, f"meta-LfO on {args.suite}, {cfg.model}")
        log.info("wrote %s and %s in %.0f s", run_dir / "results.json", run_dir / "success_vs_episodes.png",
                 meta["wall_time_s"])


if __name__ == "__main__":
    run_main(main)
