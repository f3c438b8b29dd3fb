"""No-FT greedy success of one run directory's HDT models, the policy run in fp32 and in bf16
autocast: does the precision of the rollouts (not of training) change it? Same tasks, seeds and
target returns as the reproduction's no-FT evaluation ("eval-before" episode seeds).

usage (the arguments and overrides of the reproduction command whose models it reads; a run
directory without them trains them first):

    python docs/results/goal-hidden-lfo-updates/precision-eval/precision_eval.py OUT.json \
        --observation goal-hidden --split validation --methods hdt --settings meta-lfo --seeds 0 1 2 \
        --train-tasks 0 --threads 1 --quiet --run-dir RUN_DIR offline.pretrain_iterations=100 \
        offline.hypernet_iterations=300 il.iterations=200 lfo.exploration=gaussian \
        lfo.updates_per_iteration=100 data.episodes_per_task=100
"""
import json
import sys
import time

import torch

from torchrl_hdt import reproduce as R
from torchrl_hdt.precision import machine_summary
from torchrl_hdt.train.adapt import demo_without_actions, prepare_adaptation
from torchrl_hdt.train.evaluate import evaluate
from torchrl_hdt.train.methods import get_method
from torchrl_hdt.train.protocol import episode_seeds

out_path, argv = sys.argv[1], sys.argv[2:]
args = R.parse_args(argv)
torch.set_num_threads(args.threads or 1)
p = R.plan(args)
method = get_method("hdt")
cfg = p.base.replace(model=method.model(args.scale), **method.settings)
off = R._offline(method, args, p, cfg, None, False, 0)
result = {"machine": machine_summary(), "argv": argv, "key": off.key, "eval": {}}
for autocast in (False, True):
    tic, per_task = time.perf_counter(), {}
    for name in p.tasks:
        task = p.suite.task(name)
        demo = demo_without_actions(off.dataset.demos(name)[0])
        actor = prepare_adaptation(off.spec, off.backbone, off.hypernet, demo, init="hypernet").actor
        per_task[name] = [evaluate(p.suite, task, actor, float(demo["return_to_go"][0]), context=cfg.context,
                                   autocast=autocast, seeds=episode_seeds(s, task.task_id, "eval-before", 0,
                                                                          cfg.eval.episodes))["success_rate"]
                          for s in args.seeds]
    mean = sum(sum(v) for v in per_task.values()) / sum(len(v) for v in per_task.values())
    result["eval"]["bf16" if autocast else "fp32"] = {"mean": round(mean, 4), "per_task": per_task,
                                                       "seconds": round(time.perf_counter() - tic, 1)}
    print("bf16" if autocast else "fp32", round(mean, 3), per_task, flush=True)
with open(out_path, "w") as f:
    json.dump(result, f, indent=1)
