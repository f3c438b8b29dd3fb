"""HDT meta-LfO end to end: expert data -> DT pre-training -> hypernetwork -> online adaptation.

Run with no arguments for the embedded default (PointMaze, the ``small`` preset, all 10 test
tasks, about 16 minutes on a 2-core CPU; see the README for the measured time):

    python examples/meta_lfo.py

Every stage resumes from its checkpoint in ``--run-dir``: interrupt it and run the same command
again. ``python examples/meta_lfo.py --help`` lists the flags.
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

from torchrl_hdt.collectors import make_rollout_env
from torchrl_hdt.train import (atomic_save, data_efficiency, demo_without_actions, evaluate,
                               first_success, meta_lfo, prepare_adaptation)
from torchrl_hdt.train.pipeline import (PipelineArgs, arg, config_tag, parse_args, pipeline_config,
                                        run_offline, suite_kwargs)
from torchrl_hdt.train.report import print_table, save_plot, save_results


@dataclass
class Args(PipelineArgs):
    """HDT meta-LfO: adapt to unseen tasks from one demonstration without actions."""

    budget: int = arg(0, "online episodes per task and seed (0: the preset's)")


def main() -> None:
    args = parse_args(Args)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    log = logging.getLogger("meta_lfo")
    tic = time.perf_counter()

    # seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)

    # configuration
    run_dir = Path(args.run_dir)
    cfg = pipeline_config(args)
    if args.budget:
        cfg = cfg.replace(lfo_iterations=max(1, args.budget // cfg.lfo_episodes_per_iteration))
    logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))

    # 1-3. expert data, DT pre-training (Algorithm 3), hypernetwork training (Algorithm 1)
    off = run_offline(args.suite, cfg, run_dir, args.data_dir or run_dir / "data", args.workers,
                      args.seed, logger, train_hypernet=args.init == "hypernet",
                      suite_kwargs=suite_kwargs(args))
    suite = off.suite
    log.info("%s | %s | model %s", suite, off.dataset, cfg.model)

    # 4. meta-LfO (Algorithm 2) on every test task, from its demonstration WITHOUT actions
    tasks = args.tasks.split(",") if args.tasks else [t.name for t in suite.tasks_in("test")]
    adapt_dir = run_dir / "adapt" / f"{cfg.model}-{args.init}-{config_tag(cfg)}"  # one per setting
    rows = []
    for name in tasks:
        task = suite.task(name)
        demo = demo_without_actions(off.dataset.demos(task.name)[0])
        target = float(demo["return_to_go"][0])  # condition on the demonstration's return
        per_seed = []
        for seed in args.seeds:
            out_dir = adapt_dir / task.name / f"seed{seed}"
            if (out_dir / "result.pt").exists():  # finished before an interruption
                per_seed.append(torch.load(out_dir / "result.pt", weights_only=False))
                continue
            adaptation = prepare_adaptation(off.spec, off.backbone, off.hypernet, demo, init=args.init)
            # one batch of envs serves the online episodes and the greedy evaluations
            env = make_rollout_env(suite, task, cfg.lfo_episodes_per_iteration, target, seed=seed)
            eval_kw = dict(seed=10_000 + seed, context=cfg.context, autocast=cfg.autocast, env=env)
            before = evaluate(suite, task, adaptation.actor, target, **eval_kw)
            lfo = meta_lfo(adaptation, suite, task, demo, cfg, out_dir, seed=seed, logger=logger,
                           name=f"meta_lfo-{task.name}-seed{seed}", env=env)
            after = evaluate(suite, task, adaptation.actor, target, **eval_kw)
            env.close()
            result = {"seed": seed, "before": before["success_rate"], "after": after["success_rate"],
                      "first_success": first_success([h["success"] for h in lfo["history"]]),
                      "curve": [(h["episodes"], h["success_rate"]) for h in lfo["history"]]}
            atomic_save(result, out_dir / "result.pt")
            per_seed.append(result)
        rows.append({"task": task.name,
                     "before": float(np.mean([r["before"] for r in per_seed])),
                     "after": float(np.mean([r["after"] for r in per_seed])),
                     "episodes_to_first_success": data_efficiency([r["first_success"] for r in per_seed]),
                     "seeds": per_seed})
        log.info("%s: success %.2f -> %.2f, first success after %s online episodes", task.name,
                 rows[-1]["before"], rows[-1]["after"], rows[-1]["episodes_to_first_success"])

    # 5. the table, results.json and the plot
    meta = {"suite": args.suite, "preset": args.preset, "model": cfg.model, "init": args.init,
            "seeds": args.seeds, "observation": getattr(suite, "observation_note", ""),
            "config": cfg.to_dict(), "wall_time_s": round(time.perf_counter() - tic, 1)}
    print_table(rows, title=f"meta-LfO on {args.suite}, {cfg.model} ({args.init} init), preset {args.preset}")
    save_results(run_dir / "results.json", rows, meta)
    save_results(adapt_dir / "results.json", rows, meta)  # kept per setting
    save_plot(run_dir / "success_vs_episodes.png", rows, f"meta-LfO on {args.suite}, {cfg.model}")
    log.info("wrote %s and %s in %.0f s", run_dir / "results.json", run_dir / "success_vs_episodes.png",
             meta["wall_time_s"])


if __name__ == "__main__":
    main()
