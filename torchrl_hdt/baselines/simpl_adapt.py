"""SiMPL's adaptation to an unseen task, in the calls the reproduction runner makes
(:func:`~torchrl_hdt.train.runner.run_adaptation`): greedy evaluation and meta-LfO.

SiMPL's target-task learning, at HDT's online budget: ``cfg.lfo.iterations`` iterations of
``cfg.lfo.episodes_per_iteration`` episodes (TorchRL's ``Collector``, each episode with its own
seed, :func:`~torchrl_hdt.train.protocol.episode_seeds`), the high-level policy choosing a skill
every ``H`` steps. The first iteration runs the meta-trained policy with the task embedding's
prior mean (``e = 0``); the task encoder then infers ``e`` (its posterior mean) from that
iteration's high-level transitions, and ``e`` stays fixed. After every iteration
``cfg.lfo.updates_per_iteration`` updates of TorchRL's ``SACLoss`` (learning rate
``spec.finetune_lr``, the HDT paper's 5e-5) train a copy of the meta-trained actor and critics on
every online high-level transition so far, regularised towards the frozen meta-trained policy
``pi_meta(z | s, e)`` (SiMPL's target-task objective ``Q - alpha KL(pi || pi_meta)``, ``alpha``
tuned to ``spec.finetune_target_kl``: the transitions carry ``pi_meta``'s Gaussian,
:func:`~torchrl_hdt.baselines.simpl.set_regulariser`). The skill decoder, skill prior and task
encoder are never changed; the demonstration is not read (SiMPL does not use demonstrations).

Exploration is SiMPL's own: skills are sampled from ``pi`` (SAC's stochastic policy), not HDT's
ε-greedy actions; the first ``cfg.lfo.greedy_episodes`` envs of every iteration run greedily, as
HDT's. The paper runs SiMPL in meta-LfO only: it has no meta-IL here (:meth:`SimplAdaptation.meta_il`
refuses). Greedy evaluation (the "no-FT" column before, the result after) uses the skill means.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase

from torchrl_hdt.baselines.simpl import SimplOffline, high_level_transitions, set_regulariser, with_task_embedding
from torchrl_hdt.baselines.simpl_networks import SkillPolicy, skill_params
from torchrl_hdt.baselines.transitions import transition_buffer
from torchrl_hdt.collectors.online import make_collector
from torchrl_hdt.device import to_device
from torchrl_hdt.envs.suite import Suite, seed_episodes
from torchrl_hdt.train.adapt import episode_success
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.evaluate import greedy_episodes
from torchrl_hdt.train.protocol import episode_seeds
from torchrl_hdt.train.stage import Stage

__all__ = ["SimplAdaptation"]


class SimplAdaptation:
    """One (task, seed) of SiMPL: a copy of the meta-trained high-level ``learner`` and what is
    done to it; ``offline``'s skills, task encoder and meta-trained policy are read only.

    Args:
        offline: from :func:`~torchrl_hdt.baselines.simpl.run_simpl_offline`.
    """

    def __init__(self, offline: SimplOffline):
        self.offline, self.suite, self.spec = offline, offline.suite, offline.spec
        self.learner = offline.new_learner()

    def policy(self, explore: Sequence[bool] | None = None) -> SkillPolicy:
        """The env policy of the fine-tuned actor with the task embedding in use."""
        return SkillPolicy(self.learner.actor, self.offline.skills.decoder, self.spec.horizon,
                           self.learner.task_embedding, explore)

    @torch.no_grad()
    def evaluate(self, task, target_return: float, env, seeds: Sequence[int]) -> dict:
        """Greedy episodes in ``env`` (one per seed), as :func:`~torchrl_hdt.train.evaluate.evaluate`
        reports them (``target_return`` is not read)."""
        seed_episodes(env, list(seeds))
        return greedy_episodes(self.suite, env, self.policy())

    def meta_il(self, *args, **kwargs) -> dict:
        raise ValueError("SiMPL has no meta-IL: the paper runs it in meta-LfO only (online RL, no demonstration)")

    @torch.no_grad()
    def _infer_embedding(self, transitions: TensorDictBase) -> None:
        t = to_device(transitions, self.learner.device)
        loc, _ = self.offline.encoder(t["observation"], t["action"], t["next", "reward"], t["next", "observation"])
        self.learner.task_embedding.copy_(loc)

    def _meta_policy(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The frozen meta-trained policy's Gaussian at the task embedding in use: the regulariser."""
        return skill_params(self.offline.learner.actor, observation.to(self.learner.device),
                            self.learner.task_embedding)

    def meta_lfo(self, suite: Suite, task, demo: TensorDictBase, cfg: PipelineConfig, directory: str | Path,
                 seed: int = 0, logger=None, progress: bool = True, name: str = "meta_lfo", env=None) -> dict:
        """Online fine-tuning (see the module docstring) in ``env``, a batch of
        ``cfg.lfo.episodes_per_iteration`` envs of ``task``; ``demo`` is not read.

        Returns the stage result; its ``history`` has, per iteration, the collected episodes'
        ``success_rate``, ``return``, the losses, ``episodes`` (online episodes so far) and the
        per-episode ``success`` flags, as HDT's meta-LfO."""
        n_envs, horizon, n_greedy = cfg.lfo.episodes_per_iteration, suite.max_episode_steps, cfg.lfo.greedy_episodes
        if env is None or env.batch_size.numel() != n_envs:
            raise ValueError(f"meta-LfO needs a batch of {n_envs} envs of the task (make_rollout_env)")
        task, h = suite.task(task), self.spec.horizon
        collector = make_collector(env, self.policy([False] * n_greedy + [True] * (n_envs - n_greedy)), horizon)
        per_episode = len(range(0, horizon - h, h))
        buffer = transition_buffer(batch_size=self.spec.batch_size, capacity=max(1, cfg.lfo.iterations * n_envs
                                                                                  * per_episode))

        def step(it: int) -> dict:
            seed_episodes(env, episode_seeds(seed, task.task_id, "online", it, n_envs))
            with torch.no_grad():
                data = collector.rollout()
            ok = episode_success(suite, data)
            transitions = high_level_transitions(data["observation"], data["skill"], data["next", "reward"], h, h)
            if it == 0:  # SiMPL: e from the first episodes, then fixed
                self._infer_embedding(transitions)
            set_regulariser(transitions, self._meta_policy)
            buffer.extend(transitions)
            metrics = []
            for _ in range(cfg.lfo.updates_per_iteration):
                batch = to_device(buffer.sample(), self.learner.device)
                batch = with_task_embedding(batch, self.learner.task_embedding)
                metrics.append(self.learner.update(batch))
            losses = {k: sum(m[k] for m in metrics) / len(metrics) for k in metrics[0]} if metrics else {}
            return {"success_rate": None if ok is None else ok.float().mean().item(),
                    "return": data["next", "reward"].sum((-2, -1)).mean().item(), **losses,
                    "episodes": (it + 1) * n_envs, "success": None if ok is None else ok.tolist()}

        torch.manual_seed(seed)
        try:
            return Stage(name, directory, cfg.lfo.iterations, cfg.checkpoint_interval, logger, progress).run(
                {"learner": self.learner, "buffer": buffer}, step)
        finally:
            collector.shutdown(close_env=False)
