"""Benchmark 3: meta-LfO rollout throughput, the HDT policy in TorchRL's ``Collector``.

For each suite (PointMaze, Meta-World ML45), on the suite's first test task, one meta-LfO
iteration's batch: 20 envs of the task stepped as one batch
(:func:`torchrl_hdt.collectors.make_rollout_env`: the suite's vectorised env with TorchRL's
``TargetReturn`` and ``StepCounter``), the policy ``RolloutContext(make_dt_actor(dt), ...)`` with
ε-greedy (0.2) exploration and ``autocast="auto"`` (bf16 where it is fast), where ``dt`` is
model preset ``"hdt"``'s DT (512 / 4 / 8)
with its bottleneck-16 adapters injected, and :func:`torchrl_hdt.collectors.make_collector`
(one batch = one whole episode of every env, what ``meta_lfo`` runs). Three rates, env steps/s,
timed round-robin:

* ``collector``: ``collector.rollout()``, the policy in the loop;
* ``env``: the same batched env alone, ``env.rollout(T)`` with random actions;
* ``policy``: the same policy alone, called on batches of 20 with the same window bookkeeping
  (and ``policy_fp32``, the policy without autocast, where ``"auto"`` picks bf16);
* ``policy_all_steps``: the same calls with one lever undone, the DT predicting every step of the
  window instead of the last one only (:func:`~torchrl_hdt.modules.predict_last_step`);
  ``last_step_speedup`` is its time over ``policy``'s.

Episodes are cut to ``EPISODE_LENGTH`` steps (the rates are per step).

Target: ``collector >= 0.7 x min(env, policy)``. A policy call and an env step run one after the
other, so even with no overhead the collector cannot beat ``1 / (1/env + 1/policy)``
(reported as ``sequential_bound``).
"""
from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDict

from hdt_benchmarks.common import check, interleaved, median, ratio
from torchrl_hdt.precision import bf16_is_fast

NAME = "rollout"
TARGET = 0.7
SUITES = ("pointmaze", "metaworld-ml45")
FIELDS = ("suites", "num_envs", "checks")
SUITE_FIELDS = ("task", "episode_length", "env_steps_per_s", "policy_steps_per_s",
                "policy_fp32_steps_per_s", "collector_steps_per_s", "sequential_bound",
                "ratio_vs_min", "last_step_speedup", "skipped")
SMOKE = dict(num_envs=2, episode_length=4, size=dict(embed_dim=32, n_layers=1, n_heads=1))
#: steps per timed episode: the rates are per step, and one paper-size policy call costs ~0.4 s in
#: fp32 on a 2-core AVX2 CPU, so whole 300-step episodes would make this benchmark ~25 minutes
EPISODE_LENGTH = 60


def _policy(suite, env, size: dict | None, autocast: bool | str = "auto"):
    from torchrl_hdt.collectors.online import EpsilonGreedy
    from torchrl_hdt.modules import RolloutContext, inject_adapters, make_dt_actor
    from torchrl_hdt.presets import get_model

    torch.manual_seed(0)
    spec = get_model("hdt")
    if size is None:
        dt = spec.backbone.build(suite.obs_dim, suite.act_dim)
    else:
        from torchrl_hdt.modules import DecisionTransformer

        dt = DecisionTransformer(suite.obs_dim, suite.act_dim, **size)
    inject_adapters(dt, "adapter", spec.adapter.bottleneck, init="random")
    dt.eval()
    low, high = env.action_spec.space.low, env.action_spec.space.high
    explore = EpsilonGreedy(0.2, low[0] if low.dim() > 1 else low, high[0] if high.dim() > 1 else high)
    return RolloutContext(make_dt_actor(dt), dt.context, suite.obs_dim, suite.act_dim,
                          exploration=explore, autocast=autocast)


def _policy_alone(policy, suite, num_envs: int, calls: int, episode_length: int):
    """``calls`` policy calls on batches of ``num_envs``, step counts cycling over an episode."""
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(calls, num_envs, suite.obs_dim, generator=g)

    def run():
        policy.reset()
        for i in range(calls):
            t = i % episode_length
            policy(TensorDict(observation=obs[i], return_to_go=torch.full((num_envs, 1), 100.0),
                              step_count=torch.full((num_envs, 1), t, dtype=torch.long),
                              batch_size=[num_envs]))

    return run


def _all_steps(run):
    """``run`` with the DT predicting every step of the window (the last-step lever undone)."""
    from torchrl_hdt.modules import actors

    def undone():
        saved = actors.predict_last_step
        actors.predict_last_step = lambda module: contextlib.nullcontext()
        try:
            run()
        finally:
            actors.predict_last_step = saved

    return undone


def bench_suite(name: str, smoke: bool, repeats: int, num_envs: int) -> dict:
    from torchrl_hdt.collectors.online import make_collector, make_rollout_env
    from torchrl_hdt.envs.suite import get_suite

    suite = get_suite(name)
    task = suite.tasks_in("test")[0]
    length = SMOKE["episode_length"] if smoke else min(EPISODE_LENGTH, suite.max_episode_steps)
    env = make_rollout_env(suite, task, num_envs, target_return=100.0, seed=0,
                           max_episode_steps=length)
    policy = _policy(suite, env, SMOKE["size"] if smoke else None)
    collector = make_collector(env, policy, length)
    calls = min(length, 100)
    fns = {"collector": collector.rollout,
           "env": lambda: env.rollout(length, break_when_any_done=False),
           "policy": _policy_alone(policy, suite, num_envs, calls, length)}
    fns["policy_all_steps"] = _all_steps(fns["policy"])
    if bf16_is_fast("cpu"):  # else "auto" already is fp32: the same contender twice
        policy_fp32 = _policy(suite, env, SMOKE["size"] if smoke else None, autocast=False)
        fns["policy_fp32"] = _policy_alone(policy_fp32, suite, num_envs, calls, length)
    try:
        times = interleaved(fns, repeats, warmup=1)
    finally:
        collector.shutdown(close_env=False)
        env.close()
    steps = {"collector": num_envs * length, "env": num_envs * length,
             "policy": num_envs * calls, "policy_fp32": num_envs * calls,
             "policy_all_steps": num_envs * calls}
    rate = {k: steps[k] / median(v) for k, v in times.items()}
    per_round = [(steps["collector"] / c) / min(steps["env"] / e, steps["policy"] / p)
                 for c, e, p in zip(times["collector"], times["env"], times["policy"])]
    return {"task": task.name, "episode_length": length, "env_steps_per_s": rate["env"],
            "policy_steps_per_s": rate["policy"],
            "policy_fp32_steps_per_s": rate.get("policy_fp32", rate["policy"]),
            "collector_steps_per_s": rate["collector"],
            "sequential_bound": 1.0 / (1.0 / rate["env"] + 1.0 / rate["policy"]),
            "ratio_vs_min": median(per_round),
            "last_step_speedup": ratio(times["policy_all_steps"], times["policy"]), "skipped": None}


def run(smoke: bool = False, repeats: int | None = None) -> dict:
    repeats = repeats or (1 if smoke else 3)
    num_envs = SMOKE["num_envs"] if smoke else 20
    out, checks = {}, []
    for name in SUITES:
        try:
            row = bench_suite(name, smoke, repeats, num_envs)
        except ImportError as err:  # a suite whose simulator is not installed
            row = {k: None for k in SUITE_FIELDS}
            row["skipped"] = f"skipped: {type(err).__name__}: {err}"
        out[name] = row
        if row["skipped"] is None:
            checks.append(check(f"{name}: collector / min(env, policy)", row["ratio_vs_min"], TARGET))
    return {"suites": out, "num_envs": num_envs, "checks": checks}
