"""The baselines' adaptation to an unseen task, in the calls the reproduction runner makes
(:func:`~torchrl_hdt.train.runner.run_adaptation`): greedy evaluation, meta-IL and meta-LfO.

As the paper's appendix has it, every parameter of a copy of the offline agent is fine-tuned (the
actor, and the critics of the RL baselines), and the demonstration conditions nothing:

* **meta-IL**: ``cfg.il.iterations`` updates of the baseline's own loss on the transitions of the
  one demonstration, its expert actions and rewards included;
* **meta-LfO** (CQL and IQL only: the appendix runs BC and TD3+BC offline only): online RL, HDT's
  budget: ``cfg.lfo.iterations`` iterations of ``cfg.lfo.episodes_per_iteration`` episodes
  collected by TorchRL's ``Collector`` ε-greedily (``cfg.lfo.eps``, the first
  ``cfg.lfo.greedy_episodes`` greedy) around the greedy action, each with its own seed
  (:func:`~torchrl_hdt.train.protocol.episode_seeds`), then ``cfg.lfo.updates_per_iteration``
  updates (HDT's count), each on a batch drawn uniformly from the offline training transitions
  and the online ones collected so far (:func:`sample_union`); the demonstration is not read.
  Mixing in the offline data is d3rlpy's online fine-tuning (its IQL fine-tuning reproduction fills
  the FIFO replay buffer with the dataset's episodes before ``fit_online``) and the IQL paper's;
  on the online transitions alone, IQL forgot its policy within one iteration (PointMaze
  validation, docs/results.md).

Greedy evaluation rolls the deterministic policy out with the suite's success criterion, on the
same env batch and episode seeds as HDT's (the runner passes both).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import TensorDictReplayBuffer

from torchrl_hdt.baselines.agent import Agent
from torchrl_hdt.baselines.transitions import episode_transitions, transition_buffer
from torchrl_hdt.collectors.online import make_collector
from torchrl_hdt.envs.suite import Suite, seed_episodes
from torchrl_hdt.train.adapt import episode_success, make_exploration
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.evaluate import greedy_episodes
from torchrl_hdt.train.protocol import episode_seeds
from torchrl_hdt.train.stage import Stage

__all__ = ["BaselineAdaptation", "sample_union"]


def sample_union(first: TensorDictReplayBuffer, second: TensorDictReplayBuffer, batch_size: int) -> TensorDictBase:
    """``batch_size`` transitions drawn uniformly (with replacement) from the union of two buffers'
    transitions: a binomial share from each, as one buffer holding both would give, without
    copying the (large, read-only) offline buffer into the online one or its checkpoints.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hdt.baselines.transitions import transition_buffer
        >>> zeros = transition_buffer(TensorDict(x=torch.zeros(90), batch_size=[90]))
        >>> ones = transition_buffer(TensorDict(x=torch.ones(10), batch_size=[10]))
        >>> _ = torch.manual_seed(0)
        >>> batch = sample_union(zeros, ones, 1000)
        >>> batch.shape, 50 < int(batch["x"].sum()) < 150
        (torch.Size([1000]), True)
    """
    n_first, n_second = len(first), len(second)
    if n_first + n_second == 0:
        raise RuntimeError("both transition buffers are empty: collect transitions first")
    k = int(torch.binomial(torch.tensor(float(batch_size)), torch.tensor(n_first / (n_first + n_second))))
    parts = [b[torch.randint(len(b), (n,))] for b, n in ((first, k), (second, batch_size - k)) if n > 0]
    return torch.cat(parts) if len(parts) > 1 else parts[0]


class BaselineAdaptation:
    """One (task, seed) of a baseline: ``agent`` (a copy of the offline one) and what is done to it.

    Args:
        agent: the agent to fine-tune (:meth:`~torchrl_hdt.baselines.offline.BaselineOffline.new_agent`).
        suite: the task suite.
        offline: the offline training transitions (a buffer, read only) that meta-LfO's updates mix
            with the online ones; ``None``: online transitions only.
    """

    def __init__(self, agent: Agent, suite: Suite, offline: TensorDictReplayBuffer | None = None):
        self.agent, self.suite, self.offline = agent, suite, offline

    @torch.no_grad()
    def evaluate(self, task, target_return: float, env, seeds: Sequence[int]) -> dict:
        """Greedy episodes in ``env`` (one per seed), as :func:`~torchrl_hdt.train.evaluate.evaluate`
        reports them (``target_return`` is not read: nothing is return-conditioned)."""
        seed_episodes(env, list(seeds))
        self.agent.actor.eval()
        return greedy_episodes(self.suite, env, self.agent.policy)

    def _fit(self, name: str, directory, iterations: int, cfg: PipelineConfig, logger, progress, state: dict,
             step) -> dict:
        return Stage(name, directory, iterations, cfg.checkpoint_interval, logger, progress).run(
            {"agent": self.agent, **state}, step)

    def meta_il(self, demo: TensorDictBase, cfg: PipelineConfig, directory: str | Path, seed: int = 0,
                logger=None, progress: bool = True, name: str = "meta_il") -> dict:
        """``cfg.il.iterations`` updates on the transitions of ``demo`` ``[H]`` (with its actions)."""
        if "action" not in demo.keys():
            raise ValueError("meta-IL needs the demonstration's expert actions (no 'action' key)")
        buffer = transition_buffer(episode_transitions(demo[None].to_tensordict()), self.agent.spec.batch_size)

        def step(_: int) -> dict:
            self.agent.actor.train()
            return self.agent.update(buffer.sample())

        torch.manual_seed(seed)
        return self._fit(name, directory, cfg.il.iterations, cfg, logger, progress, {}, step)

    def _online_batch(self, online: TensorDictReplayBuffer) -> TensorDictBase:
        if self.offline is None:
            return online.sample()
        return sample_union(self.offline, online, self.agent.spec.batch_size)

    def meta_lfo(self, suite: Suite, task, demo: TensorDictBase, cfg: PipelineConfig, directory: str | Path,
                 seed: int = 0, logger=None, progress: bool = True, name: str = "meta_lfo", env=None) -> dict:
        """Online fine-tuning (see the module docstring) in ``env``, a batch of
        ``cfg.lfo.episodes_per_iteration`` envs of ``task``; ``demo`` is not read.

        Returns the stage result; its ``history`` has, per iteration, the collected episodes'
        ``success_rate``, ``return``, the losses, ``episodes`` (online episodes so far) and the
        per-episode ``success`` flags, as HDT's meta-LfO."""
        if not self.agent.spec.online:
            raise ValueError(f"{self.agent.spec.algorithm} has no meta-LfO: the paper's appendix runs it offline only")
        n_envs, horizon = cfg.lfo.episodes_per_iteration, suite.max_episode_steps
        if env is None or env.batch_size.numel() != n_envs:
            raise ValueError(f"meta-LfO needs a batch of {n_envs} envs of the task (make_rollout_env)")
        task = suite.task(task)
        explore = make_exploration(cfg.lfo)  # as HDT's rollouts: the first greedy, the others exploring
        policy = TensorDictSequential(self.agent.policy, explore)
        collector = make_collector(env, policy, horizon)
        buffer = transition_buffer(batch_size=self.agent.spec.batch_size,
                                   capacity=cfg.lfo.iterations * n_envs * (horizon - 1))

        def step(it: int) -> dict:
            seeds = episode_seeds(seed, task.task_id, "online", it, n_envs)
            seed_episodes(env, seeds)
            explore.set_seed(seeds[0])
            self.agent.actor.eval()
            with torch.no_grad():
                data = collector.rollout()
            ok = episode_success(suite, data)
            buffer.extend(episode_transitions(data))
            self.agent.actor.train()
            metrics = [self.agent.update(self._online_batch(buffer)) for _ in range(cfg.lfo.updates_per_iteration)]
            return {"success_rate": None if ok is None else ok.float().mean().item(),
                    "return": data["next", "reward"].sum((-2, -1)).mean().item(),
                    **{k: sum(m[k] for m in metrics) / len(metrics) for k in metrics[0]},
                    "episodes": (it + 1) * n_envs, "success": None if ok is None else ok.tolist()}

        torch.manual_seed(seed)
        try:
            return self._fit(name, directory, cfg.lfo.iterations, cfg, logger, progress, {"buffer": buffer}, step)
        finally:
            collector.shutdown(close_env=False)
