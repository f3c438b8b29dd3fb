"""Adaptation to an unseen task from one demonstration: meta-IL (Algorithm 4) and meta-LfO
(Algorithm 2), for HDT and the baselines that share its machinery.

:func:`prepare_adaptation` decides *what* is fine-tuned, from the model spec:

* HDT / HDT-IA3: adapters (IA3 scales) injected into a copy of the pre-trained DT, initialised by the
  hypernetwork from the demonstration without actions (``init="hypernet"``), or at random
  (``init="random"``: HDT-Rand); only they are trained;
* PDT: only the prompt (a :class:`~torchrl_hdt.modules.PromptTuner` initialised from the demo);
* DT: every parameter of a copy of the pre-trained DT.

The pre-trained DT and the hypernetwork passed in are never modified.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn

from torchrl_hdt.collectors.online import (EpsilonGreedy, OnlineEpisodeBuffer, make_collector,
                                           make_rollout_env)
from torchrl_hdt.data.sampler import demo_batch
from torchrl_hdt.envs.suite import Suite
from torchrl_hdt.modules import (PromptTuner, RolloutContext, freeze_all_but_adapters,
                                 inject_adapters, make_dt_actor, make_pdt_actor)
from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.objectives import ActionMSELoss
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.learner import Learner
from torchrl_hdt.train.stage import GeneratorState, Stage

__all__ = ["Adaptation", "prepare_adaptation", "demo_without_actions", "meta_il", "meta_lfo"]

DEMO_OBSERVATION_KEYS = ("observation", "return_to_go", "timestep")


@dataclass
class Adaptation:
    """What adaptation trains: ``actor`` (a window actor), the ``trained`` module holding ψ."""

    actor: TensorDictModuleBase
    trained: nn.Module

    def parameters(self) -> list[nn.Parameter]:
        return [p for p in self.trained.parameters() if p.requires_grad]


def demo_without_actions(demo: TensorDictBase) -> TensorDictBase:
    """One demonstration ``[H]`` reduced to what may be read of it: observations, returns-to-go and
    timesteps (the hypernetwork's and the prompt's inputs)."""
    if demo.batch_dims != 1:
        raise ValueError(f"expected one demonstration [H], got batch {tuple(demo.batch_size)}")
    out = demo.select(*(k for k in DEMO_OBSERVATION_KEYS if k in demo.keys()))
    if "timestep" not in out.keys():
        out.set("timestep", torch.arange(demo.shape[0]))
    return out


def prepare_adaptation(spec: HDTSpec, backbone: nn.Module, hypernet: nn.Module | None,
                       demo: TensorDictBase, init: str = "hypernet") -> Adaptation:
    """Builds the fine-tuned model of one test task (see the module docstring).

    Args:
        spec: the model spec (its ``finetune`` and ``adapter`` decide what is trained).
        backbone: the pre-trained DT (copied, never modified).
        hypernet: the trained hypernetwork (needed for ``init="hypernet"``).
        demo: ONE demonstration ``[H]``; only its observations and returns-to-go are read.
        init: ``"hypernet"`` (HDT) or ``"random"`` (HDT-Rand) for adapters.
    """
    if init not in ("hypernet", "random"):
        raise ValueError(f"init must be 'hypernet' or 'random', got {init!r}")
    demo = demo_without_actions(demo)
    backbone = copy.deepcopy(backbone)
    if spec.finetune == "adapter":
        weights = None
        if init == "hypernet":
            if hypernet is None:
                raise ValueError("init='hypernet' needs a trained hypernetwork")
            with torch.no_grad():
                outs = hypernet(demo["observation"][None], demo["return_to_go"][None], demo["timestep"][None])
            weights = dict(zip(hypernet.out_names, outs))
        modules = inject_adapters(backbone, spec.adapter.kind, spec.adapter.bottleneck,
                                  init="random" if init == "random" else None, weights=weights)
        freeze_all_but_adapters(backbone)
        return Adaptation(make_dt_actor(backbone), nn.ModuleList(modules))
    if spec.finetune == "prompt":
        tuner = PromptTuner(demo, spec.backbone.prompt_length)
        backbone.requires_grad_(False)
        return Adaptation(TensorDictSequential(tuner, make_pdt_actor(backbone)), tuner)
    backbone.requires_grad_(True)
    return Adaptation(make_dt_actor(backbone), backbone)


def meta_il(adaptation: Adaptation, demo: TensorDictBase, cfg: PipelineConfig, directory: str | Path,
            seed: int = 0, logger=None, progress: bool = True, name: str = "meta_il") -> dict:
    """Algorithm 4: fine-tune ψ on windows of the demonstration, with its expert actions as targets.

    Args:
        adaptation: from :func:`prepare_adaptation`.
        demo: the demonstration ``[H]`` WITH ``"action"``.
        cfg: ``il_iterations``, ``il_batch_size``, ``lfo_lr`` (the adapters' learning rate).
        directory: checkpoint directory (``<directory>/<name>.pt``).
    """
    if "action" not in demo.keys():
        raise ValueError("meta-IL needs the demonstration's expert actions (no 'action' key)")
    demo = demo.select("observation", "action", "return_to_go").to_tensordict()
    learner = Learner(ActionMSELoss(adaptation.actor), adaptation.parameters(), lr=cfg.lfo_lr,
                      weight_decay=cfg.weight_decay, grad_clip=cfg.grad_clip, autocast=cfg.autocast)
    generator = torch.Generator().manual_seed(seed)

    def step(_: int) -> dict:
        adaptation.actor.train()
        batch = demo_batch(demo, cfg.il_batch_size, cfg.context, generator=generator)
        return {"loss": learner.update(batch)}

    torch.manual_seed(seed)
    state = {"trained": adaptation.trained, "learner": learner, "generator": GeneratorState(generator)}
    return Stage(name, directory, cfg.il_iterations, cfg.checkpoint_interval, logger, progress).run(state, step)


def meta_lfo(adaptation: Adaptation, suite: Suite, task, demo: TensorDictBase, cfg: PipelineConfig,
             directory: str | Path, seed: int = 0, logger=None, progress: bool = True,
             name: str = "meta_lfo", env=None) -> dict:
    """Algorithm 2: online adaptation from a demonstration without actions.

    Every iteration collects ``lfo_episodes_per_iteration`` whole episodes with TorchRL's
    ``Collector`` (ε-greedy, but the first ``lfo_greedy_episodes`` greedy; conditioned on the
    demo's return), relabels their returns-to-go with their actual rewards (``Reward2GoTransform``)
    into the online buffer, and runs ``lfo_updates_per_iteration`` adapter-only updates on windows
    of the buffer episodes selected by ``lfo_train_on``.

    Args:
        adaptation: from :func:`prepare_adaptation`.
        suite, task: the unseen task.
        demo: the demonstration ``[H]``; it must have NO ``"action"`` entry.
        cfg: the ``lfo_*`` and ``eps`` settings.
        directory: checkpoint directory (``<directory>/<name>.pt``).
        env: an existing batch of ``lfo_episodes_per_iteration`` envs of ``task`` conditioned on
            the demo's return (:func:`~torchrl_hdt.collectors.make_rollout_env`) to reuse.

    Returns:
        the stage result; its ``history`` has, per iteration, the collected episodes' success
        rate, mean return (and the greedy ones' mean, ``greedy_return``), loss, number of updates
        and the per-episode ``success`` flags.
    """
    if "action" in demo.keys():
        raise ValueError("meta-LfO must not see the demonstration's actions: pass it without 'action'")
    if cfg.imitate_exploration not in (True, False, "successful"):
        raise ValueError(f"imitate_exploration must be True, False or 'successful', "
                         f"got {cfg.imitate_exploration!r}")
    if cfg.lfo_train_on not in ("all", "successful", "improving"):
        raise ValueError(f"lfo_train_on must be 'all', 'successful' or 'improving', got {cfg.lfo_train_on!r}")
    n_envs, horizon, n_greedy = cfg.lfo_episodes_per_iteration, suite.max_episode_steps, cfg.lfo_greedy_episodes
    if not 0 <= n_greedy < n_envs or (cfg.lfo_train_on == "improving" and n_greedy == 0):
        raise ValueError(f"lfo_greedy_episodes={n_greedy} must be in [0, {n_envs}) "
                         "(lfo_episodes_per_iteration), and >= 1 for lfo_train_on='improving'")
    demo = demo_without_actions(demo)
    target_return = float(demo["return_to_go"][0])
    if env is None:
        env = make_rollout_env(suite, task, n_envs, target_return, seed=seed)
    elif env.batch_size.numel() != n_envs:
        raise ValueError(f"env has batch {tuple(env.batch_size)}, expected {n_envs} envs")
    low, high = env.action_spec.space.low, env.action_spec.space.high
    rates = [0.0] * n_greedy + [cfg.eps] * (n_envs - n_greedy)  # the first n_greedy envs: greedy
    explore = EpsilonGreedy(rates, low[0] if low.dim() > 1 else low, high[0] if high.dim() > 1 else high)
    policy = RolloutContext(adaptation.actor, cfg.context, suite.obs_dim, suite.act_dim,
                            exploration=explore, autocast=cfg.autocast)
    collector = make_collector(env, policy, horizon)
    buffer = OnlineEpisodeBuffer(cfg.lfo_iterations * n_envs, horizon)
    loss = ActionMSELoss(adaptation.actor)
    if cfg.imitate_exploration is not True:
        loss.set_keys(mask="target_mask")  # ε-greedy's random actions are context, not targets
    learner = Learner(loss, adaptation.parameters(), lr=cfg.lfo_lr, weight_decay=cfg.weight_decay,
                      grad_clip=cfg.grad_clip, autocast=cfg.autocast)
    generator = torch.Generator().manual_seed(seed)

    def step(it: int) -> dict:
        collector.set_seed(seed * 100_003 + it)
        explore.set_seed(seed * 100_003 + it)
        policy.reset()
        adaptation.actor.eval()
        data = collector.rollout()
        ok = suite.episode_success(data["next", "reward"], data["next", "success"])
        if cfg.imitate_exploration == "successful" and "explored" in data.keys():
            # the random actions of episodes that succeeded become imitation targets
            explored = data["explored"]
            data.set("explored", explored & ~ok.reshape(-1, *[1] * (explored.dim() - 1)))
        buffer.extend(data)
        returns = data["next", "reward"].sum((-2, -1))
        greedy = {"greedy_return": returns[:n_greedy].mean().item()} if n_greedy else {}
        where, updates = None, cfg.lfo_updates_per_iteration
        if cfg.lfo_train_on != "all":
            stored = buffer.episodes
            where = suite.episode_success(stored["next", "reward"], stored["next", "success"]).reshape(-1)
            if cfg.lfo_train_on == "improving":  # at least as good as the policy is now
                where = where & (stored["next", "reward"].sum((-2, -1)).reshape(-1) >= greedy["greedy_return"])
            updates = updates if where.any() else 0
        adaptation.actor.train()
        losses = [learner.update(buffer.sample_windows(cfg.lfo_batch_size, cfg.context, generator, where))
                  for _ in range(updates)]
        return {"success_rate": ok.float().mean().item(), "return": returns.mean().item(), **greedy,
                "loss": sum(losses) / max(1, len(losses)), "updates": len(losses),
                "episodes": (it + 1) * n_envs, "success": ok.tolist()}

    torch.manual_seed(seed)
    state = {"trained": adaptation.trained, "learner": learner, "buffer": buffer,
             "generator": GeneratorState(generator)}
    try:
        return Stage(name, directory, cfg.lfo_iterations, cfg.checkpoint_interval, logger, progress).run(state, step)
    finally:
        collector.shutdown(close_env=False)
