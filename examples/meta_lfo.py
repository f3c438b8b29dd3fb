"""HDT meta-LfO end to end: expert data -> DT pre-training -> hypernetwork -> online adaptation.

Run with no arguments for the embedded default (PointMaze, the ``small`` training preset, the
``hdt-small`` model, all 10 test tasks; see the README for the measured time):

    python examples/meta_lfo.py
    python examples/meta_lfo.py lfo.lr=1e-3 model=hdt-medium suite=metaworld-ml45   # Hydra overrides
    python examples/meta_lfo.py training=paper model=hdt                            # the paper's run
    python examples/meta_lfo.py model/backbone=torchrl_gpt2                         # TorchRL's GPT2 DT

The config is ``examples/configs/meta_lfo.yaml``; ``--help`` prints every key. Every stage resumes
from its checkpoint in ``run_dir``: interrupt it and run the same command again. The whole
comparison against the baselines is ``python -m torchrl_hdt.reproduce``.
"""
from __future__ import annotations

import logging
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.lock import lock_directory
from torchrl_hdt.train.distributed import is_main
from torchrl_hdt.train.pipeline import adaptation_tasks, example_config, print_help, run_main, run_offline, suite_kwargs
from torchrl_hdt.train.results import print_table, save_plot, save_results, task_rows
from torchrl_hdt.train.runner import adaptation_dir, run_adaptation

CONFIGS = Path(__file__).resolve().parent / "configs"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if print_help(__doc__, CONFIGS, "meta_lfo", argv):
        return
    # configuration, checked before any work starts
    cfg, args, choices = example_config(CONFIGS, "meta_lfo", argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    log = logging.getLogger("meta_lfo")
    tic = time.perf_counter()

    # seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    run_dir = Path(args.run_dir)
    torch.set_num_threads(args.threads)
    if args.budget:
        if args.budget < 0 or args.budget % cfg.lfo.episodes_per_iteration:
            raise ValueError(f"budget must be a positive multiple of {cfg.lfo.episodes_per_iteration} "
                             f"(lfo.episodes_per_iteration), got {args.budget}")
        cfg = cfg.replace(lfo={"iterations": args.budget // cfg.lfo.episodes_per_iteration})
    kwargs = suite_kwargs(args)
    tasks = adaptation_tasks(get_suite(args.suite, **kwargs), cfg, args.tasks)
    with lock_directory(run_dir, "run directory"):  # one process per run directory
        # log.logger (csv, tensorboard, wandb, mlflow): each stage logs beside its checkpoints
        # (checkpoints/*/logs, adapt*/*/logs); rank 0 logs for a torchrun group
        # 1-3. expert data, DT pre-training (Algorithm 3), hypernetwork training (Algorithm 1)
        off = run_offline(args.suite, cfg, run_dir, args.data_dir or run_dir / "data", args.workers,
                          args.seed, cfg.log.logger, train_hypernet=args.init == "hypernet", suite_kwargs=kwargs)
        log.info("%s | %s | model %s", off.suite, off.dataset, cfg.model_name)

        # 4. meta-LfO (Algorithm 2) on every task, from its demonstration WITHOUT actions
        adapt_dir = adaptation_dir(run_dir / "adapt", off, cfg, "meta-lfo", args.init)  # one per setting
        rows = task_rows(run_adaptation(off, cfg, "meta-lfo", tasks, args.seeds, adapt_dir, init=args.init,
                                        logger=cfg.log.logger, videos=cfg.log.videos))

        if not is_main():  # under torchrun: rank 0 writes the table and the files
            return
        # 5. the table, results.json and the plot
        meta = {"suite": args.suite, "training": choices["training"], "model": cfg.model_name, "init": args.init,
                "seeds": args.seeds, "observation": getattr(off.suite, "observation_note", ""),
                "config": cfg.to_dict(), "wall_time_s": round(time.perf_counter() - tic, 1)}
        print_table(rows, title=f"meta-LfO on {args.suite}, {cfg.model_name} ({args.init} init), "
                                f"training preset {choices['training']}")
        save_results(run_dir / "results.json", rows, meta)
        save_results(adapt_dir / "results.json", rows, meta)  # kept per setting
        save_plot(run_dir / "success_vs_episodes.png", rows, f"meta-LfO on {args.suite}, {cfg.model_name}")
        log.info("wrote %s and %s in %.0f s", run_dir / "results.json", run_dir / "success_vs_episodes.png",
                 meta["wall_time_s"])


if __name__ == "__main__":
    run_main(main)
