"""HDT meta-IL end to end: expert data -> DT pre-training -> hypernetwork -> fine-tuning the
adapters on the one demonstration's expert actions (Algorithm 4; no online episodes).

    python examples/meta_il.py                     # PointMaze, small training preset, every test task
    python examples/meta_il.py il.lr=1e-3 seeds=[0,1,2]   # Hydra overrides

The config is ``examples/configs/meta_il.yaml``; ``--help`` prints every key. Every stage resumes
from its checkpoint in ``run_dir``.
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
from torchrl_hdt.train.results import print_table, save_results, task_rows
from torchrl_hdt.train.runner import adaptation_dir, run_adaptation

CONFIGS = Path(__file__).resolve().parent / "configs"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if print_help(__doc__, CONFIGS, "meta_il", argv):
        return
    # configuration, checked before any work starts
    cfg, args, choices = example_config(CONFIGS, "meta_il", argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    log = logging.getLogger("meta_il")
    tic = time.perf_counter()

    # seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    run_dir = Path(args.run_dir)
    torch.set_num_threads(args.threads)
    kwargs = suite_kwargs(args)
    tasks = adaptation_tasks(get_suite(args.suite, **kwargs), cfg, args.tasks)
    with lock_directory(run_dir, "run directory"):  # one process per run directory
        # log.logger (csv, tensorboard, wandb, mlflow): each stage logs beside its checkpoints
        # (checkpoints/*/logs, adapt*/*/logs); rank 0 logs for a torchrun group
        # 1-3. expert data, DT pre-training (Algorithm 3), hypernetwork training (Algorithm 1)
        off = run_offline(args.suite, cfg, run_dir, args.data_dir or run_dir / "data", args.workers,
                          args.seed, cfg.log.logger, train_hypernet=args.init == "hypernet", suite_kwargs=kwargs)

        # 4. meta-IL (Algorithm 4): the adapters start from hypernet(demo WITHOUT actions), then are
        #    fine-tuned on the demonstration's expert actions
        adapt_dir = adaptation_dir(run_dir / "adapt-il", off, cfg, "meta-il", args.init)  # one per setting
        rows = task_rows(run_adaptation(off, cfg, "meta-il", tasks, args.seeds, adapt_dir, init=args.init,
                                        logger=cfg.log.logger, videos=cfg.log.videos))

        if not is_main():  # under torchrun: rank 0 writes the table and the files
            return
        # 5. the table and results.json
        meta = {"suite": args.suite, "training": choices["training"], "model": cfg.model_name, "init": args.init,
                "seeds": args.seeds, "config": cfg.to_dict(), "wall_time_s": round(time.perf_counter() - tic, 1)}
        print_table(rows, f"meta-IL on {args.suite}, {cfg.model_name} ({args.init} init), "
                          f"training preset {choices['training']}",
                    columns=(("task", "task"), ("before", "success before"), ("after", "success after")))
        save_results(run_dir / "results_meta_il.json", rows, meta)
        save_results(adapt_dir / "results.json", rows, meta)  # kept per setting
        log.info("wrote %s in %.0f s", run_dir / "results_meta_il.json", meta["wall_time_s"])


if __name__ == "__main__":
    run_main(main)
