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
import functools
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn

from torchrl_hdt.collectors.multi import (ExplorationSlice, make_multi_collector, rollout_env_slice,
                                          split_batch)
from torchrl_hdt.collectors.noise import GaussianNoise
from torchrl_hdt.collectors.online import (EpsilonGreedy, OnlineEpisodeBuffer, episode_returns, make_collector,
                                           make_rollout_env)
from torchrl_hdt.data.sampler import demo_batch
from torchrl_hdt.device import module_device
from torchrl_hdt.envs.suite import Suite, seed_episodes
from torchrl_hdt.modules import (PromptTuner, RolloutContext, freeze_all_but_adapters,
                                 inject_adapters, make_dt_actor, make_pdt_actor)
from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.objectives import make_dt_loss
from torchrl_hdt.train.config import LfOConfig, PipelineConfig
from torchrl_hdt.train.keep_best import BestParameters
from torchrl_hdt.train.learner import Learner
from torchrl_hdt.train.protocol import episode_seeds
from torchrl_hdt.train.selection import PRIVILEGED_RULES, imitation_mask, select_episodes
from torchrl_hdt.train.stage import GeneratorState, Stage

__all__ = ["Adaptation", "prepare_adaptation", "demo_without_actions", "meta_il", "meta_lfo", "make_exploration",
           "make_lfo_policy", "episode_success"]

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
    for key in ("observation", "return_to_go"):
        if key not in demo.keys():
            raise ValueError(f"the demonstration has no {key!r} (keys: {sorted(map(str, demo.keys()))})")
        if not bool(torch.isfinite(demo[key]).all()):
            raise ValueError(f"the demonstration's {key!r} holds NaN or inf values")
    out = demo.select(*(k for k in DEMO_OBSERVATION_KEYS if k in demo.keys()))
    if out["observation"].is_floating_point() and out["observation"].dtype != torch.float32:
        out.set("observation", out["observation"].float())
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
    backbone = copy.deepcopy(backbone)
    demo = demo_without_actions(demo).to(module_device(backbone))  # the models' device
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
        cfg: its ``il`` group (``iterations``, ``batch_size``, ``lr``) and ``context``.
        directory: checkpoint directory (``<directory>/<name>.pt``).
    """
    if "action" not in demo.keys():
        raise ValueError("meta-IL needs the demonstration's expert actions (no 'action' key)")
    demo = demo.select("observation", "action", "return_to_go").to_tensordict()
    learner = Learner(make_dt_loss(adaptation.actor), adaptation.parameters(), lr=cfg.il.lr,
                      weight_decay=cfg.weight_decay, grad_clip=cfg.grad_clip, autocast=cfg.autocast)
    generator = torch.Generator().manual_seed(seed)

    def step(_: int) -> dict:
        adaptation.actor.train()
        batch = demo_batch(demo, cfg.il.batch_size, cfg.context, generator=generator)
        return {"loss": learner.update(batch)}

    torch.manual_seed(seed)
    state = {"trained": adaptation.trained, "learner": learner, "generator": GeneratorState(generator)}
    return Stage(name, directory, cfg.il.iterations, cfg.checkpoint_interval, logger, progress).run(state, step)


def make_lfo_policy(adaptation: Adaptation, suite: Suite, cfg: PipelineConfig, env) -> RolloutContext:
    """The rollout policy of meta-LfO: the adapted DT on the last K steps, then ε-greedy with the
    first ``lfo.greedy_episodes`` envs of the batch greedy (``policy.exploration``); ``env`` gives
    the action spec, ``cfg.lfo.episodes_per_iteration`` the batch size."""
    return RolloutContext(adaptation.actor, cfg.context, suite.obs_dim, suite.act_dim,
                          exploration=make_exploration(cfg.lfo, env.action_spec), autocast=cfg.autocast)


def make_exploration(lfo: LfOConfig, spec=None) -> EpsilonGreedy | GaussianNoise:
    """The exploration of a batch of ``lfo.episodes_per_iteration`` envs, the first
    ``lfo.greedy_episodes`` greedy: ε-greedy at ``lfo.eps`` (``lfo.exploration="uniform"``) or
    Gaussian noise of ``lfo.noise_std`` and ``lfo.noise_correlation`` (``"gaussian"``), within
    ``spec``'s bounds (default ``[-1, 1]``).

    Examples:
        >>> from torchrl_hdt.train.config import LfOConfig
        >>> explore = make_exploration(LfOConfig(episodes_per_iteration=3, greedy_episodes=1, exploration="gaussian"))
        >>> type(explore).__name__, explore.sigma.tolist()
        ('GaussianNoise', [0.0, 0.20000000298023224, 0.20000000298023224])
    """
    n_envs, n_greedy = lfo.episodes_per_iteration, lfo.greedy_episodes
    if lfo.exploration == "uniform":
        return EpsilonGreedy([0.0] * n_greedy + [lfo.eps] * (n_envs - n_greedy), spec=spec)
    return GaussianNoise([0.0] * n_greedy + [lfo.noise_std] * (n_envs - n_greedy), correlation=lfo.noise_correlation,
                         spec=spec)


def episode_success(suite: Suite, episodes: TensorDictBase) -> torch.Tensor | None:
    """The suite's success criterion of whole episodes ``[E, T]``, for bookkeeping; ``None`` when
    they carry no ``("next", "success")`` and the suite's criterion needs it."""
    success = episodes.get(("next", "success"), None)
    try:
        return suite.episode_success(episodes["next", "reward"], success).reshape(-1)
    except (AttributeError, TypeError):
        if success is None:
            return None
        raise


def meta_lfo(adaptation: Adaptation, suite: Suite, task, demo: TensorDictBase, cfg: PipelineConfig,
             directory: str | Path, seed: int = 0, logger=None, progress: bool = True,
             name: str = "meta_lfo", env=None, collector_workers: int | None = None) -> dict:
    """Algorithm 2: online adaptation from a demonstration without actions.

    Every iteration collects ``lfo.episodes_per_iteration`` whole episodes with TorchRL's
    ``Collector`` (ε-greedy, but the first ``lfo.greedy_episodes`` greedy; conditioned on the
    demo's return; every episode with its own seed, :func:`~torchrl_hdt.train.protocol.episode_seeds`),
    relabels their returns-to-go with their actual rewards (``Reward2GoTransform``) into the online
    buffer, and runs ``lfo.updates_per_iteration`` adapter-only updates on windows of the stored
    episodes that :func:`~torchrl_hdt.train.selection.select_episodes` picks (``lfo.train_on``),
    imitating the actions :func:`~torchrl_hdt.train.selection.imitation_mask` allows
    (``lfo.imitate_exploration``). With the reward-only rules (``"all"``, ``"top"`` and imitation
    other than ``"successful"``) training never reads ``("next", "success")``. With ``lfo.keep_best``
    the stage ends on the adapters whose greedy episodes returned most
    (:class:`~torchrl_hdt.train.keep_best.BestParameters`), and the last iteration runs no updates
    (no greedy episode would measure them, so they could never be kept).

    Args:
        adaptation: from :func:`prepare_adaptation`.
        suite, task: the unseen task.
        demo: the demonstration ``[H]``; it must have NO ``"action"`` entry.
        cfg: its ``lfo`` group and ``context``.
        directory: checkpoint directory (``<directory>/<name>.pt``).
        seed: the adaptation seed.
        env: an existing batch of ``lfo.episodes_per_iteration`` envs of ``task`` conditioned on
            the demo's return (:func:`~torchrl_hdt.collectors.make_rollout_env`) to reuse.
        collector_workers: processes stepping the envs (TorchRL's ``MultiSyncCollector``, each
            worker a slice of the batch, :mod:`torchrl_hdt.collectors.multi`); 1: TorchRL's
            ``Collector`` in this process; default ``cfg.lfo.collector_workers``. The same seeds
            give the same episodes either way.

    Returns:
        the stage result; its ``history`` has, per iteration, the collected episodes' success
        rate (``None`` where the episodes carry no success signal), mean return (and the greedy
        ones' mean, ``greedy_return``; with ``lfo.keep_best`` the best of them so far,
        ``best_return``), loss, number of updates, how many stored episodes trained (``selected``)
        and the per-episode ``success`` flags.
    """
    if "action" in demo.keys():
        raise ValueError("meta-LfO must not see the demonstration's actions: pass it without 'action'")
    n_envs, horizon, n_greedy = cfg.lfo.episodes_per_iteration, suite.max_episode_steps, cfg.lfo.greedy_episodes
    task = suite.task(task)
    demo = demo_without_actions(demo)
    target_return = float(demo["return_to_go"][0])
    collector_workers = cfg.lfo.collector_workers if collector_workers is None else collector_workers
    if collector_workers < 1 or (collector_workers > 1 and env is not None):
        raise ValueError(f"collector_workers must be >= 1, and 1 with an existing env (the workers make "
                         f"their own), got collector_workers={collector_workers}, env={env is not None}")
    if env is None:
        env = make_rollout_env(suite, task, n_envs if collector_workers == 1 else 1, target_return, seed=seed)
    elif env.batch_size.numel() != n_envs:
        raise ValueError(f"env has batch {tuple(env.batch_size)}, expected {n_envs} envs")
    policy = make_lfo_policy(adaptation, suite, cfg, env)
    seeds = functools.partial(episode_seeds, seed, task.task_id, "online", n_envs=n_envs)
    if collector_workers == 1:
        collector = make_collector(env, policy, horizon)
    else:  # the workers' envs count their iterations from the first one run (a resumed stage's)
        env.close()
        collector, batches = None, None
    buffer = OnlineEpisodeBuffer(cfg.lfo.iterations * n_envs, horizon, relabel=cfg.lfo.returns_to_go == "relabeled")
    loss = make_dt_loss(adaptation.actor, mask="target_mask")  # which executed actions are targets: imitation_mask
    learner = Learner(loss, adaptation.parameters(), lr=cfg.lfo.lr, weight_decay=cfg.weight_decay,
                      grad_clip=cfg.grad_clip, autocast=cfg.autocast)
    generator = torch.Generator().manual_seed(seed)
    best = BestParameters(adaptation.trained, cfg.lfo.keep_best_ties) if cfg.lfo.keep_best else None
    needs_success = cfg.lfo.train_on in PRIVILEGED_RULES or cfg.lfo.imitate_exploration == "successful"

    def collect(it: int) -> TensorDictBase:
        nonlocal collector, batches
        if collector_workers == 1:
            seed_episodes(env, seeds(it))
            policy.exploration.set_seed(seeds(it)[0])
            policy.reset()
            return collector.rollout()
        if collector is None:
            policy.exploration = ExplorationSlice(policy.exploration, n_envs, functools.partial(_first_seed, seeds))
            slices = split_batch(n_envs, collector_workers)
            collector = make_multi_collector(
                [functools.partial(rollout_env_slice, suite, task.task_id, rows, target_return, seeds, it)
                 for rows in slices], policy, frames_per_batch=[len(rows) * horizon for rows in slices])
            batches = iter(collector)
        else:
            collector.update_policy_weights_()
        return next(batches)

    def step(it: int) -> dict:
        adaptation.actor.eval()
        data = collect(it)
        ok = episode_success(suite, data)  # bookkeeping
        buffer.extend(data)
        returns = episode_returns(data)
        greedy = returns[:n_greedy].mean().item() if n_greedy else None
        if best is not None:  # the parameters these greedy episodes measured, before this iteration's updates
            best.offer(greedy)
        stored = buffer.episodes if needs_success else buffer.episodes.exclude(("next", "success"))
        stored_success = episode_success(suite, stored) if needs_success else None
        selected = select_episodes(cfg.lfo.train_on, episode_returns(stored), greedy,
                                   stored_success, cfg.lfo.top_fraction)
        targets = imitation_mask(stored["explored"], cfg.lfo.imitate_exploration, selected, stored_success)
        # with keep_best the last iteration's updates could never be measured, so never kept: skip them
        last_unmeasured = best is not None and it == cfg.lfo.iterations - 1
        updates = cfg.lfo.updates_per_iteration if selected.any() and not last_unmeasured else 0
        adaptation.actor.train()
        losses = [learner.update(buffer.sample_windows(cfg.lfo.batch_size, cfg.context, generator,
                                                       selected, targets)) for _ in range(updates)]
        return {"success_rate": None if ok is None else ok.float().mean().item(),
                "return": returns.mean().item(), **({"greedy_return": greedy} if n_greedy else {}),
                **({"best_return": best.score} if best is not None else {}),
                "loss": sum(losses) / max(1, len(losses)), "updates": len(losses),
                "selected": int(selected.sum()), "episodes": (it + 1) * n_envs,
                "success": None if ok is None else ok.tolist()}

    torch.manual_seed(seed)
    state = {"trained": adaptation.trained, "learner": learner, "buffer": buffer,
             "generator": GeneratorState(generator), **({"best": best} if best is not None else {})}
    try:
        result = Stage(name, directory, cfg.lfo.iterations, cfg.checkpoint_interval, logger, progress).run(state, step)
        if best is not None:  # the checkpoint keeps the last update's parameters and the best; end on the best
            best.restore()
        return result
    finally:
        if collector_workers == 1:
            collector.shutdown(close_env=False)
        elif collector is not None:
            collector.shutdown()


def _first_seed(seeds, iteration: int) -> int:
    """The exploration seed of an iteration: its first env's seed (what the single-process path uses)."""
    return seeds(iteration)[0]
