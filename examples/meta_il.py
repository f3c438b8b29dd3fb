"""HDT meta-IL end to end: expert data -> DT pre-training -> hypernetwork -> fine-tuning the
adapters on the one demonstration's expert actions (Algorithm 4; no online episodes).

    python examples/meta_il.py            # PointMaze, small preset, every test task

Every stage resumes from its checkpoint in ``--run-dir``. ``--help`` lists the flags.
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

from torchrl_hdt.train import atomic_save, demo_without_actions, evaluate, meta_il, prepare_adaptation
from torchrl_hdt.train.pipeline import (PipelineArgs, config_tag, parse_args, pipeline_config, run_offline,
                                        suite_kwargs)
from torchrl_hdt.train.report import print_table, save_results


@dataclass
class Args(PipelineArgs):
    """HDT meta-IL: adapt to unseen tasks from one demonstration with expert actions."""


def main() -> None:
    args = parse_args(Args)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    log = logging.getLogger("meta_il")
    tic = time.perf_counter()

    # seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)

    # configuration
    run_dir = Path(args.run_dir)
    cfg = pipeline_config(args)
    logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))

    # 1-3. expert data, DT pre-training (Algorithm 3), hypernetwork training (Algorithm 1)
    off = run_offline(args.suite, cfg, run_dir, args.data_dir or run_dir / "data", args.workers,
                      args.seed, logger, train_hypernet=args.init == "hypernet",
                      suite_kwargs=suite_kwargs(args))
    suite = off.suite

    # 4. meta-IL (Algorithm 4): the adapters start from hypernet(demo WITHOUT actions), then are
    #    fine-tuned on the demonstration's expert actions
    tasks = args.tasks.split(",") if args.tasks else [t.name for t in suite.tasks_in("test")]
    adapt_dir = run_dir / "adapt-il" / f"{cfg.model}-{args.init}-{config_tag(cfg)}"  # one per setting
    rows = []
    for name in tasks:
        task = suite.task(name)
        demo = off.dataset.demos(task.name)[0]
        target = float(demo["return_to_go"][0])
        per_seed = []
        for seed in args.seeds:
            out_dir = adapt_dir / task.name / f"seed{seed}"
            if (out_dir / "result.pt").exists():
                per_seed.append(torch.load(out_dir / "result.pt", weights_only=False))
                continue
            adaptation = prepare_adaptation(off.spec, off.backbone, off.hypernet,
                                            demo_without_actions(demo), init=args.init)
            eval_kw = dict(episodes=cfg.eval_episodes, seed=10_000 + seed, context=cfg.context,
                           autocast=cfg.autocast)
            before = evaluate(suite, task, adaptation.actor, target, **eval_kw)
            meta_il(adaptation, demo, cfg, out_dir, seed=seed, logger=logger,
                    name=f"meta_il-{task.name}-seed{seed}")
            after = evaluate(suite, task, adaptation.actor, target, **eval_kw)
            result = {"seed": seed, "before": before["success_rate"], "after": after["success_rate"]}
            atomic_save(result, out_dir / "result.pt")
            per_seed.append(result)
        rows.append({"task": task.name, "before": float(np.mean([r["before"] for r in per_seed])),
                     "after": float(np.mean([r["after"] for r in per_seed])), "seeds": per_seed})
        log.info("%s: success %.2f -> %.2f", task.name, rows[-1]["before"], rows[-1]["after"])

    # 5. the table and results.json
    meta = {"suite": args.suite, "preset": args.preset, "model": cfg.model, "init": args.init,
            "seeds": args.seeds, "config": cfg.to_dict(), "wall_time_s": round(time.perf_counter() - tic, 1)}
    print_table(rows, f"meta-IL on {args.suite}, {cfg.model} ({args.init} init), preset {args.preset}",
                columns=(("task", "task"), ("before", "success before"), ("after", "success after")))
    save_results(run_dir / "results_meta_il.json", rows, meta)
    save_results(adapt_dir / "results.json", rows, meta)  # kept per setting
    log.info("wrote %s in %.0f s", run_dir / "results_meta_il.json", meta["wall_time_s"])


if __name__ == "__main__":
    main()
