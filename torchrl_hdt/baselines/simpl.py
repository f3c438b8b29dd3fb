"""SiMPL's offline stages (Nam et al., 2022), scaled down: skills, then meta-training, both from
the training tasks' expert data.

1. **Skills** (SPiRL, ``cfg.offline.pretrain_iterations`` iterations of ``spec.updates_per_iteration``
   updates): the skill VAE and skill prior (:class:`~torchrl_hdt.baselines.simpl_networks.SkillModel`)
   on windows of ``H`` steps drawn uniformly from every expert episode of the training tasks.
2. **Meta-training** (``cfg.offline.hypernet_iterations`` iterations, HDT's second offline stage's
   count; its checkpoint records the skills' iterations: after skills trained further it is
   moved, with the directory's logs, into ``made-from-skills-<N>/`` and meta-training runs anew):
   every expert episode becomes high-level transitions ``(s_t, z_t, R_t, s_{t+H})``
   (``z_t`` the skill posterior's mean of ``a_{t:t+H}``, ``R_t`` the sum of the ``H`` rewards),
   one per step ``t``. Each update draws, per training task, a context of ``spec.context_size``
   transitions that the task encoder turns into ``e`` (a sample of its posterior, KL to
   ``N(0, I)`` weighted ``spec.task_kl``, PEARL's) and ``spec.batch_per_task`` transitions for
   TorchRL's ``SACLoss`` on ``pi(z | s, e)`` (started at the skill prior, as SiMPL's residual
   policy starts) and ``Q(s, e, z)``. The skill prior regularises the
   policy as SiMPL's meta-training objective ``Q - alpha KL(pi(z | s, e) || p(z | s))`` does:
   every transition carries the prior's ``(loc, scale)`` at both of its states
   (:func:`set_regulariser`), and the actor's distribution scores its skills against it
   (:class:`~torchrl_hdt.baselines.simpl_networks.RegularisedNormal`), so ``SACLoss``'s entropy
   term is that KL, in the actor loss and in the critic's target (``alpha`` tuned to
   ``spec.target_kl``).

**What is scaled down, and why.** SiMPL meta-trains online, collecting with its policy on every
training task (millions of env steps); here meta-training is offline, on the same expert data and
training tasks HDT and the other baselines learn from (a KL-regularised, BRAC-style offline
actor-critic): the CPU budget of the reproduction has no room for online meta-training, and every
method then sees the same data. Offline, the KL to the skill prior is what keeps the critic on the
skills the data hold: ``alpha`` is tuned to SiMPL's target KL (``spec.target_kl``; with a fixed
small ``alpha`` the policy left the prior and the critic diverged on PointMaze). The networks are MLPs (SiMPL: an LSTM skill encoder and a set transformer task
encoder), and the sizes are the preset's (:mod:`~torchrl_hdt.baselines.simpl_specs`). Online
fine-tuning on each test task is :mod:`~torchrl_hdt.baselines.simpl_adapt`.

Both stages are resumable :class:`~torchrl_hdt.train.stage.Stage` s in
``<run_dir>/checkpoints/simpl-<key>/`` (:func:`simpl_key`); the models run on ``cfg.device``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Unbounded
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_hdt.baselines.offline import expert_data, training_stats
from torchrl_hdt.baselines.simpl_networks import (POLICY_TASK_KEY, REGULARISER_KEYS, TASK_KEY, SkillModel,
                                                  TaskEncoder, make_high_level_actor, make_high_level_qvalue,
                                                  set_observation_stats, start_at_prior)
from torchrl_hdt.baselines.simpl_specs import SimplSpec, get_simpl_preset
from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.device import resolve_device, to_device
from torchrl_hdt.envs.suite import Suite
from torchrl_hdt.record.loggers import resolve_logger
from torchrl_hdt.train.config import PipelineConfig
from torchrl_hdt.train.protocol import settings_key
from torchrl_hdt.train.provenance import stage_provenance
from torchrl_hdt.train.stage import Stage

__all__ = ["HighLevelLearner", "SimplOffline", "simpl_key", "run_simpl_offline", "sample_windows",
           "expert_transitions", "high_level_transitions", "set_regulariser", "with_task_embedding"]


def sample_windows(episodes: TensorDictBase, horizon: int, n: int) -> TensorDict:
    """``n`` windows ``[n, H]`` (``"observation"``, ``"action"``) drawn uniformly from whole
    episodes ``[E, T]`` (global torch RNG: a stage's checkpoint restores it)."""
    e, t = episodes.shape
    if horizon > t:
        raise ValueError(f"skills of {horizon} steps need episodes of at least {horizon} steps, got {t}")
    ep = torch.randint(e, (n, 1))
    steps = torch.randint(t - horizon + 1, (n, 1)) + torch.arange(horizon)
    return TensorDict({k: episodes[k][ep, steps] for k in ("observation", "action")}, batch_size=[n, horizon])


def high_level_transitions(observation: torch.Tensor, skill: torch.Tensor, reward: torch.Tensor, horizon: int,
                           stride: int) -> TensorDict:
    """High-level transitions of episodes ``[E, T, *]``: for every decision step ``t`` (a multiple
    of ``stride`` with ``t + H < T``), ``(s_t, z_t, sum of the H rewards from t, s_{t+H})`` as
    ``"observation"``, ``"action"`` (the skill), ``("next", "reward")``, ``("next",
    "observation")``, never terminated (the suites' episodes end by truncation).

    Examples:
        >>> import torch
        >>> obs, z = torch.arange(6.0).reshape(1, 6, 1), torch.zeros(1, 6, 3)
        >>> t = high_level_transitions(obs, z, torch.ones(1, 6, 1), horizon=2, stride=2)
        >>> [t[k].flatten().tolist() for k in ("observation", ("next", "observation"), ("next", "reward"))]
        [[0.0, 2.0], [2.0, 4.0], [2.0, 2.0]]
    """
    e, t = observation.shape[:2]
    starts = torch.arange(0, t - horizon, stride)
    if starts.numel() == 0:
        raise ValueError(f"episodes of {t} steps hold no high-level transition of {horizon} steps")
    cumulative = torch.cat([torch.zeros(e, 1, 1), reward.float().cumsum(1)], 1)
    returns = cumulative[:, starts + horizon] - cumulative[:, starts]
    n = e * starts.numel()
    flags = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict({"observation": observation[:, starts].reshape(n, -1).float(),
                       "action": skill[:, starts].reshape(n, -1).float(),
                       ("next", "observation"): observation[:, starts + horizon].reshape(n, -1).float(),
                       ("next", "reward"): returns.reshape(n, 1), ("next", "done"): flags,
                       ("next", "terminated"): flags.clone()}, batch_size=[n])


@torch.no_grad()
def set_regulariser(transitions: TensorDictBase, regulariser) -> TensorDictBase:
    """Sets, in place, the regulariser's ``(loc, scale)`` (:data:`REGULARISER_KEYS`) at both
    states of high-level ``transitions`` ``[N]``: ``regulariser`` maps states ``[N, obs_dim]`` to
    them (the skill prior's in meta-training, the frozen meta-trained policy's in fine-tuning)."""
    for prefix in ((), ("next",)):
        loc, scale = regulariser(transitions.get(prefix + ("observation",)))
        for key, value in zip(REGULARISER_KEYS, (loc, scale)):
            transitions.set(prefix + (key,), value.to(transitions.device))
    return transitions


@torch.no_grad()
def expert_transitions(skills: SkillModel, episodes: TensorDictBase) -> TensorDict:
    """The high-level transitions of expert episodes ``[E, T]``, one per step, labelled with the
    skill posterior's mean and regularised by the skill prior ``p(z | s)``
    (:func:`set_regulariser`)."""
    h, device = skills.horizon, next(skills.parameters()).device
    action = episodes["action"].float().to(device)
    windows = action.unfold(1, h, 1).transpose(-1, -2)  # [E, T - H + 1, H, act]
    z = skills.encode(windows).cpu()
    out = high_level_transitions(episodes["observation"], z, episodes["next", "reward"], h, stride=1)
    return set_regulariser(out, lambda s: skills.prior(s.to(device)))


def with_task_embedding(batch: TensorDictBase, embedding: torch.Tensor) -> TensorDictBase:
    """``batch`` ``[..., N]`` with the task embedding ``[..., task_dim]`` (broadcast over ``N``)
    for the critic (as given, gradients kept) and, detached, for the actor, at both steps."""
    e = embedding.unsqueeze(-2).expand(*batch.shape, embedding.shape[-1])
    for key, value in ((TASK_KEY, e), (POLICY_TASK_KEY, e.detach())):
        batch.set(key, value)
        batch.set(("next", key), e.detach())
    return batch


class HighLevelLearner:
    """``pi(z | s, e)``, ``Q(s, e, z)``, TorchRL's ``SACLoss`` (two critics; ``alpha`` tuned to
    ``spec.target_kl`` by its temperature loss at ``spec.alpha_lr``, or fixed where that is
    ``None``; SACLoss's ``target_entropy = -target_kl``: its "entropy" is ``-KL`` here),
    an Adam optimiser (over ``extra`` modules too: the task encoder in meta-training) and
    ``SoftUpdate`` targets; ``task_embedding`` is the fixed ``e`` of fine-tuning (saved with it).

    Args:
        spec: SiMPL's settings.
        obs_dim: state size.
        stats: observation statistics.
        lr: the learning rate.
        device: where the networks live.
        extra: other modules trained by the same optimiser.
        prior: the skill prior ``pi`` starts at (meta-training, :func:`start_at_prior`), or ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> spec = SimplSpec(hidden=(16,), skill_dim=3, task_dim=2)
        >>> learner = HighLevelLearner(spec, obs_dim=4, lr=1e-3)
        >>> n = 8
        >>> batch = TensorDict({"observation": torch.randn(n, 4), "action": torch.randn(n, 3),
        ...                     ("next", "observation"): torch.randn(n, 4), ("next", "reward"): torch.ones(n, 1),
        ...                     ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
        ...                     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        >>> batch = set_regulariser(batch, lambda s: (torch.zeros(len(s), 3), torch.ones(len(s), 3)))
        >>> sorted(learner.update(with_task_embedding(batch, torch.zeros(2))))
        ['alpha', 'kl', 'loss', 'loss_actor', 'loss_alpha', 'loss_qvalue']
    """

    def __init__(self, spec: SimplSpec, obs_dim: int, stats: dict | None = None, lr: float = 3e-4,
                 device: torch.device | str = "cpu", extra: tuple[nn.Module, ...] = (),
                 prior: nn.Module | None = None):
        if spec.alpha <= 0:
            raise ValueError(f"SACLoss needs alpha > 0, got {spec.alpha}")
        self.spec, device = spec, torch.device(device)
        self.actor = set_observation_stats(make_high_level_actor(obs_dim, spec.task_dim, spec.skill_dim, spec.hidden),
                                           stats)
        if prior is not None:
            start_at_prior(self.actor, prior)
        self.actor.to(device)
        qvalue = set_observation_stats(make_high_level_qvalue(obs_dim, spec.task_dim, spec.skill_dim, spec.hidden),
                                       stats).to(device)
        self.loss = SACLoss(self.actor, qvalue, fixed_alpha=spec.target_kl is None, alpha_init=spec.alpha,
                            target_entropy=0.0 if spec.target_kl is None else -float(spec.target_kl),
                            action_spec=Unbounded(spec.skill_dim), loss_function="l2")
        self.loss.make_value_estimator(gamma=spec.gamma)
        self.loss.to(device)  # SACLoss's own buffers (alpha)
        self.extra = [m.to(device) for m in extra]
        alpha = [p for p in self.loss.parameters() if p is self.loss.log_alpha]  # none where alpha is fixed
        params = [p for p in self.loss.parameters() if p is not self.loss.log_alpha]
        params += [p for m in self.extra for p in m.parameters()]
        groups = [{"params": params}] + ([{"params": alpha, "lr": spec.alpha_lr}] if alpha else [])
        self.optimizer = torch.optim.Adam(groups, lr=lr)
        self.target_updater = SoftUpdate(self.loss, tau=spec.tau)
        self.task_embedding = torch.zeros(spec.task_dim, device=device)

    @property
    def device(self) -> torch.device:
        return self.task_embedding.device

    def parameters(self) -> list[nn.Parameter]:
        """What fine-tuning trains: the high-level actor and critics and ``log alpha`` (not the
        ``extra`` modules)."""
        extra = {id(p) for m in self.extra for p in m.parameters()}
        return [p for g in self.optimizer.param_groups for p in g["params"] if id(p) not in extra]

    def update(self, batch: TensorDictBase, extra_loss: dict[str, torch.Tensor] | None = None) -> dict[str, float]:
        """One Adam step on ``SACLoss`` of ``batch`` (high-level transitions with their task
        embeddings and regulariser, on the learner's device) plus ``extra_loss`` terms; returns
        every term, ``alpha`` and the policy's ``kl`` to the regulariser (the batch's estimate)."""
        out = self.loss(batch)
        terms = {k: v for k, v in out.items() if k.startswith("loss") and v.requires_grad}
        terms.update(extra_loss or {})
        loss = sum(terms.values())
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite SiMPL loss {terms}: check the data and learning rates")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.target_updater.step()
        return {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items()},
                "alpha": float(out["alpha"]), "kl": -float(out["entropy"])}

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
                "task_embedding": self.task_embedding.clone()}

    def load_state_dict(self, state: dict, optimizer: bool = True) -> None:
        self.loss.load_state_dict(state["loss"])
        self.task_embedding.copy_(state["task_embedding"])
        if optimizer:
            self.optimizer.load_state_dict(state["optimizer"])


@dataclass
class SimplOffline:
    """What SiMPL's offline stages produce (the counterpart of
    :class:`~torchrl_hdt.baselines.offline.BaselineOffline`): the skills, the task encoder, the
    meta-trained high-level ``learner``, the statistics, splits, ``key``, ``seconds``, its two
    stages' recorded training times, and ``provenance``, their digests and where they trained."""

    suite: Suite
    dataset: ExpertDataset
    spec: SimplSpec
    skills: SkillModel
    encoder: TaskEncoder
    learner: HighLevelLearner
    stats: dict
    splits: dict = field(default_factory=dict)
    key: str = ""
    seconds: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def new_learner(self) -> HighLevelLearner:
        """A copy of the meta-trained actor and critics (and their targets, and ``alpha``) to
        fine-tune, with a fresh Adam at ``spec.finetune_lr``, ``alpha`` tuned to
        ``spec.finetune_target_kl``."""
        spec = replace(self.spec, target_kl=self.spec.finetune_target_kl)
        learner = HighLevelLearner(spec, self.suite.obs_dim, self.stats, spec.finetune_lr, self.learner.device)
        learner.load_state_dict(self.learner.state_dict(), optimizer=False)
        return learner

    @property
    def num_parameters(self) -> int:
        """Every SiMPL parameter (skills, task encoder, high-level actor and critics)."""
        modules = (self.skills, self.encoder)
        return sum(p.numel() for m in modules for p in m.parameters()) + sum(
            p.numel() for p in self.learner.parameters())


def simpl_key(spec: SimplSpec, dataset_meta: dict, train_tasks, seed: int) -> str:
    """What made SiMPL's offline checkpoints (iteration counts left out: a longer run extends)."""
    return settings_key("simpl", spec, dataset_meta, [t.name for t in train_tasks], seed)


class _Adam:
    """A module and its Adam, one stage's state."""

    def __init__(self, module: nn.Module, lr: float):
        self.module, self.optimizer = module, torch.optim.Adam(module.parameters(), lr=lr)

    def state_dict(self) -> dict:
        return {"module": self.module.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state["module"])
        self.optimizer.load_state_dict(state["optimizer"])


def run_simpl_offline(suite_name: str, cfg: PipelineConfig, run_dir: str | Path, data_dir: str | Path,
                      workers: int = 2, seed: int = 0, logger=None, progress: bool = True,
                      suite_kwargs: dict | None = None, spec: SimplSpec | None = None) -> SimplOffline:
    """Collects (or resumes) and verifies the expert data, then runs (or resumes) both offline
    stages (see the module docstring) of ``spec`` (default: the preset named ``cfg.model``);
    ``logger`` as :func:`~torchrl_hdt.baselines.offline.run_baseline_offline`'s."""
    spec = get_simpl_preset(cfg.model) if spec is None else spec
    device = resolve_device(cfg.device)  # an absent GPU is refused before any work
    suite, dataset, splits, train, meta = expert_data(suite_name, cfg, data_dir, workers, seed, progress, suite_kwargs)
    key = simpl_key(spec, meta, train, seed)
    directory = Path(run_dir) / "checkpoints" / f"simpl-{key}"
    stats = training_stats(directory, dataset, train)
    meta_made_from = {"skills_iterations": cfg.offline.pretrain_iterations}
    # the skills extend in place: meta-training fit to shorter skills is moved aside (logs too), not refused
    Stage("simpl-meta", directory, 0, made_from=meta_made_from).set_aside_if_stale(also=[directory / "logs"])
    logger = resolve_logger(logger, directory, "logs", hparams=cfg)  # a kind: beside the checkpoints
    episodes = torch.cat([dataset.episodes(t).select("observation", "action", ("next", "reward")).to_tensordict()
                          for t in train])
    torch.manual_seed(seed)  # the initial weights are the seed's, whatever drew random numbers before
    skills = set_observation_stats(SkillModel(suite.obs_dim, suite.act_dim, spec.horizon, spec.skill_dim,
                                              spec.hidden), stats).to(device)
    fit = _Adam(skills, spec.skill_lr)

    def skill_step(_: int) -> dict:
        skills.train()
        metrics = []
        for _ in range(spec.updates_per_iteration):
            w = to_device(sample_windows(episodes, spec.horizon, spec.batch_size), device)
            terms = skills.loss(w["observation"].float(), w["action"].float(), spec.beta)
            loss = sum(terms.values())
            fit.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            fit.optimizer.step()
            metrics.append({"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items()}})
        return {k: sum(m[k] for m in metrics) / len(metrics) for k in metrics[0]}

    torch.manual_seed(seed)
    skills_done = Stage("simpl-skills", directory, cfg.offline.pretrain_iterations, cfg.checkpoint_interval, logger,
                        progress).run({"skills": fit}, skill_step)
    skills.eval().requires_grad_(False)  # frozen from here on

    per_task = torch.stack([expert_transitions(skills, dataset.episodes(t).to_tensordict()) for t in train])
    torch.manual_seed(seed)  # alike whether the skills were trained in this process or read back
    encoder = set_observation_stats(TaskEncoder(suite.obs_dim, spec.skill_dim, spec.task_dim, spec.hidden), stats)
    learner = HighLevelLearner(spec, suite.obs_dim, stats, spec.meta_lr, device, extra=(encoder,), prior=skills.prior)
    n_tasks, n = per_task.shape
    rows = torch.arange(n_tasks).unsqueeze(-1)

    def meta_step(_: int) -> dict:
        metrics = []
        for _ in range(spec.updates_per_iteration):
            context = to_device(per_task[rows, torch.randint(n, (n_tasks, spec.context_size))], device)
            batch = to_device(per_task[rows, torch.randint(n, (n_tasks, spec.batch_per_task))], device)
            loc, scale = encoder(context["observation"], context["action"], context["next", "reward"],
                                 context["next", "observation"])
            posterior = torch.distributions.Normal(loc, scale)
            kl = torch.distributions.kl_divergence(posterior, torch.distributions.Normal(0.0, 1.0)).sum(-1).mean()
            batch = with_task_embedding(batch, posterior.rsample()).reshape(-1)
            metrics.append(learner.update(batch, {"loss_task_kl": spec.task_kl * kl}))
        return {k: sum(m[k] for m in metrics) / len(metrics) for k in metrics[0]}

    torch.manual_seed(seed)
    meta_done = Stage("simpl-meta", directory, cfg.offline.hypernet_iterations, cfg.checkpoint_interval, logger,
                      progress, made_from=meta_made_from).run(
        {"learner": learner, "encoder": encoder}, meta_step)
    encoder.eval().requires_grad_(False)
    stages = {f"{directory.name}/simpl-skills": skills_done, f"{directory.name}/simpl-meta": meta_done}
    return SimplOffline(suite, dataset, spec, skills, encoder, learner, stats, splits, key,
                        {k: done["seconds"] for k, done in stages.items()},
                        {k: stage_provenance(done) for k, done in stages.items()})
