"""Benchmark 8: meta-LfO rollouts in one process against TorchRL's ``MultiSyncCollector`` of 2.

For each suite (PointMaze, Meta-World ML45), on the suite's first test task, one meta-LfO
iteration's batch of ``NUM_ENVS`` envs with the small model (preset ``"hdt-small"``'s DT with its
adapters injected), ε-greedy (0.2), episodes cut to ``EPISODE_LENGTH`` steps:

* ``single``: :func:`~torchrl_hdt.collectors.make_collector` (TorchRL's ``Collector``) stepping the
  whole batch in this process (``collector.rollout()``, what ``meta_lfo`` runs by default);
* ``multi``: :func:`~torchrl_hdt.collectors.make_multi_collector` with 2 workers stepping half of
  the batch each (:func:`~torchrl_hdt.collectors.rollout_env_slice`, the policy's exploration in
  :class:`~torchrl_hdt.collectors.ExplorationSlice`: what ``meta_lfo(..., collector_workers=2)``
  runs), one batch per call.

Rates are env steps per second, timed round-robin after one warm-up batch each (the workers'
start-up is not timed: a meta-LfO run starts them once); ``speedup`` is the median over rounds of
``single`` time / ``multi`` time. This process runs 1 torch thread and each worker 1, so on a
2-core machine the bound is 2x; any other load on the machine lowers it.
"""
from __future__ import annotations

import functools

import torch

from hdt_benchmarks.common import check, interleaved, median, ratio

NAME = "multisync"
TARGET = 1.5
WORKERS = 2
SUITES = ("pointmaze", "metaworld-ml45")
SMOKE_SUITES = ("pointmaze",)
NUM_ENVS = 20
#: steps per timed episode (the rates are per step)
EPISODE_LENGTH = 30
SMOKE = dict(num_envs=4, episode_length=4)
FIELDS = ("suites", "workers", "num_envs", "checks")
SUITE_FIELDS = ("task", "episode_length", "single_steps_per_s", "multi_steps_per_s", "speedup", "skipped")


def _policy(suite, env, num_envs: int):
    from torchrl_hdt.collectors import EpsilonGreedy
    from torchrl_hdt.modules import RolloutContext, inject_adapters, make_dt_actor
    from torchrl_hdt.presets import get_model

    torch.manual_seed(0)
    spec = get_model("hdt-small")
    dt = spec.backbone.build(suite.obs_dim, suite.act_dim)
    inject_adapters(dt, spec.adapter.kind, spec.adapter.bottleneck, init="random")
    dt.eval()
    low, high = env.action_spec.space.low, env.action_spec.space.high
    explore = EpsilonGreedy([0.2] * num_envs, low[0] if low.dim() > 1 else low, high[0] if high.dim() > 1 else high)
    return RolloutContext(make_dt_actor(dt), dt.context, suite.obs_dim, suite.act_dim, exploration=explore)


def bench_suite(name: str, smoke: bool, repeats: int) -> dict:
    saved_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the single process as one worker (the collector also sets it)
    try:
        return _bench_suite(name, smoke, repeats)
    finally:
        torch.set_num_threads(saved_threads)


def _bench_suite(name: str, smoke: bool, repeats: int) -> dict:
    from torchrl_hdt.collectors import (ExplorationSlice, make_collector, make_multi_collector,
                                        make_rollout_env, rollout_env_slice, split_batch)
    from torchrl_hdt.envs.suite import get_suite

    suite = get_suite(name)
    task = suite.tasks_in("test")[0]
    num_envs = SMOKE["num_envs"] if smoke else NUM_ENVS
    length = SMOKE["episode_length"] if smoke else min(EPISODE_LENGTH, suite.max_episode_steps)
    env = make_rollout_env(suite, task, num_envs, target_return=100.0, seed=0, max_episode_steps=length)
    single_policy = _policy(suite, env, num_envs)
    single = make_collector(env, single_policy, length)
    multi_policy = _policy(suite, env, num_envs)
    multi_policy.exploration = ExplorationSlice(multi_policy.exploration, num_envs)
    slices = split_batch(num_envs, WORKERS)
    seeds = list(range(num_envs))
    multi = make_multi_collector(
        [functools.partial(rollout_env_slice, suite, task.task_id, rows, 100.0, seeds, max_episode_steps=length)
         for rows in slices], multi_policy, frames_per_batch=[len(rows) * length for rows in slices])
    batches = iter(multi)
    try:
        times = interleaved({"single": single.rollout, "multi": lambda: next(batches)}, repeats, warmup=1)
    finally:
        single.shutdown(close_env=False)
        env.close()
        multi.shutdown()
    steps = num_envs * length
    return {"task": task.name, "episode_length": length, "single_steps_per_s": steps / median(times["single"]),
            "multi_steps_per_s": steps / median(times["multi"]), "speedup": ratio(times["single"], times["multi"]),
            "skipped": None}


def run(smoke: bool = False, repeats: int | None = None) -> dict:
    repeats = repeats or (1 if smoke else 2)
    out, checks = {}, []
    for name in SMOKE_SUITES if smoke else SUITES:
        try:
            row = bench_suite(name, smoke, repeats)
        except ImportError as err:  # a suite whose simulator is not installed
            row = {k: None for k in SUITE_FIELDS}
            row["skipped"] = f"skipped: {type(err).__name__}: {err}"
        out[name] = row
        if row["skipped"] is None:
            checks.append(check(f"{name}: MultiSyncCollector x{WORKERS} / Collector env steps/s", row["speedup"],
                                TARGET))
    return {"suites": out, "workers": WORKERS,
            "num_envs": SMOKE["num_envs"] if smoke else NUM_ENVS, "checks": checks}
