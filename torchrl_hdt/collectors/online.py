"""meta-LfO's online data: ε-greedy rollouts with TorchRL's ``Collector``, relabeled into a buffer.

The pieces, all standard TorchRL but the ε-greedy module and the window sampling:

* :func:`make_rollout_env`: a batch of envs of one task (the suite's vectorised env, or a
  ``SerialEnv`` / ``ParallelEnv``), with
  TorchRL's ``TargetReturn`` writing ``return_to_go`` (the demo's return, reduced by the rewards
  collected so far) for the DT to condition on, and TorchRL's ``RewardSum`` the return so far
  (:func:`episode_returns`);
* :class:`EpsilonGreedy`: TorchRL's ``EGreedyModule`` on the bounded continuous action, with
  per-env rates and the ``"explored"`` flags;
* :func:`make_collector`: TorchRL's ``Collector``, one batch = one whole episode of every env;
* :class:`OnlineEpisodeBuffer`: a ``TensorDictReplayBuffer`` over ``LazyTensorStorage`` with
  TorchRL's ``Reward2GoTransform`` relabeling every stored episode's ``return_to_go`` with its
  actual rewards; windows are drawn with the same left-padded gather as the offline datasets.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Compose, Reward2GoTransform, RewardSum, TargetReturn
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import EGreedyModule

from torchrl_hdt.data.dataset import EPISODE_KEYS
from torchrl_hdt.data.sampler import gather_windows
from torchrl_hdt.envs.suite import Suite

__all__ = ["EpsilonGreedy", "SeededExploration", "make_rollout_env", "episode_returns", "make_collector",
           "OnlineEpisodeBuffer", "ONLINE_KEYS", "RETURN_KEY"]

#: where TorchRL's ``RewardSum`` (in :func:`make_rollout_env`) writes the return so far
RETURN_KEY = "episode_reward"
#: what an online episode keeps: the dataset's :data:`~torchrl_hdt.data.dataset.EPISODE_KEYS` (but the
#: timestep, which the window sampler recomputes), the exploration flags, the return so far and the
#: env's end flags
ONLINE_KEYS = (*(k for k in EPISODE_KEYS if k != "timestep"), "explored", ("next", RETURN_KEY),
               ("next", "truncated"), ("next", "terminated"))


def per_env(values, name: str, upper: float | None) -> torch.Tensor:
    """An exploration scale (ε, a noise std), one for all envs or a 1-D sequence of one per env,
    as a float tensor, checked: in ``[0, upper]`` (``upper=None``: ``>= 0``)."""
    scales, top = torch.as_tensor(values, dtype=torch.float32), float("inf") if upper is None else upper
    if scales.dim() > 1 or not bool(((scales >= 0) & (scales <= top)).all()):
        raise ValueError(f"{name} must be in [0, {top:g}] or a 1-D sequence of such values, got {values}")
    return scales


def bounded_spec(low, high, spec: Bounded | None) -> Bounded:
    """``spec`` checked to be bounded, or a ``Bounded`` spec from ``low`` / ``high``."""
    if spec is None:
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        return Bounded(low, high, shape=torch.broadcast_shapes(low.shape, high.shape))
    if not hasattr(spec, "space") or not hasattr(spec.space, "low"):
        raise ValueError(f"spec must be a bounded (Bounded) action spec, got {type(spec).__name__}")
    return spec


class SeededExploration:
    """What :class:`EpsilonGreedy` and :class:`~torchrl_hdt.collectors.GaussianNoise` add to their
    TorchRL module: the spec's bounds as buffers, the ``"explored"`` flags' key, their own seeded
    ``torch.Generator`` (:meth:`set_seed`) and the check of per-env scales against the batch."""

    def _own_state(self, spec: Bounded, action_key: NestedKey, explored_key: NestedKey, seed: int) -> None:
        self.register_buffer("low", spec.space.low.detach().float().clone())
        self.register_buffer("high", spec.space.high.detach().float().clone())
        self.explored_key = explored_key
        self.out_keys = [action_key, explored_key]
        self.generator = torch.Generator()
        self.set_seed(seed)

    def set_seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    @staticmethod
    def _check_batch(scales: torch.Tensor, batch: torch.Size, what: str) -> None:
        if scales.dim() and scales.shape[0] != batch[-1:].numel():
            raise ValueError(f"{scales.shape[0]} per-env {what} for a batch of {tuple(batch)} actions")


class EpsilonGreedy(SeededExploration, EGreedyModule):
    """TorchRL's ``EGreedyModule`` on a bounded continuous action, with a rate per env of the batch
    and the ``"explored"`` flags (bool ``[..., 1]``) that training needs to leave random actions
    out of the imitation targets.

    With probability ``eps`` (independently for every env of the batch) ``"action"`` is replaced by
    a uniform draw in the spec's ``[low, high]``. As ``EGreedyModule``, it explores only under
    ``set_exploration_type(RANDOM)`` (TorchRL's collectors' default) or when no type is set; under
    ``DETERMINISTIC`` / ``MODE`` / ``MEAN`` the action is left alone and every flag is false.
    ``eps`` is a buffer (``step()`` anneals it towards ``eps_end`` as in TorchRL; the stages keep
    it constant). Two departures from ``EGreedyModule``, on purpose: the draws come from the
    module's own ``torch.Generator`` (seeded, see :meth:`set_seed`; ``spec.rand()`` would read the
    global RNG and tie rollouts to whatever ran before), and the action may live on another device
    than the module (rates, flags and random actions are moved to the action's device).

    Args:
        eps: exploration rate ε (paper: 0.2); a 1-D sequence gives every env of the batch its own
            rate (e.g. ``[0.0, 0.2, 0.2]``: the first env runs greedily).
        low, high: action bounds (scalars or tensors), when no ``spec`` is given.
        spec: a bounded action spec (e.g. ``env.action_spec``); its bounds win over ``low`` / ``high``.
        action_key: where the action is.
        explored_key: where the exploration flags go.
        seed: seeds the module's own generator.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> explore = EpsilonGreedy(eps=1.0, low=-1.0, high=1.0, seed=0)
        >>> td = explore(TensorDict(action=torch.zeros(1000, 2), batch_size=[1000]))
        >>> bool((td["action"] != 0).all()), bool((td["action"].abs() <= 1).all())
        (True, True)
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     td = explore(TensorDict(action=torch.zeros(3, 2), batch_size=[3]))
        >>> td["action"].abs().sum().item(), td["explored"].any().item()
        (0.0, False)
    """

    def __init__(self, eps, low=-1.0, high=1.0, *, spec: Bounded | None = None, action_key: NestedKey = "action",
                 explored_key: NestedKey = "explored", seed: int = 0):
        rates = per_env(eps, "eps", upper=1.0)
        spec = bounded_spec(low, high, spec)
        super().__init__(spec, eps_init=1.0, eps_end=1.0, action_key=action_key)
        self.eps_init, self.eps_end, self.eps = rates, rates.clone(), rates.clone()  # the buffers, per env
        self._own_state(spec, action_key, explored_key, seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch, device = action.shape[:-1], action.device
        self._check_batch(self.eps, batch, "exploration rates")
        explore = torch.zeros(batch, dtype=torch.bool, device=device)
        if exploration_type() in (ExplorationType.RANDOM, None) and bool(self.eps.any()):
            explore = torch.rand(batch, generator=self.generator).to(device) < self.eps.to(device)
            uniform = torch.rand(action.shape, generator=self.generator).to(device)
            low, high = self.low.to(device), self.high.to(device)
            random = (low + (high - low) * uniform).to(action.dtype)
            tensordict.set(self.action_key, torch.where(explore.unsqueeze(-1), random, action))
        tensordict.set(self.explored_key, explore.unsqueeze(-1))
        return tensordict


def make_rollout_env(suite: Suite, task, num_envs: int, target_return: float, seed: int = 0,
                     parallel: bool = False, **env_kwargs) -> TransformedEnv:
    """``num_envs`` envs of ``task`` stepping as one batch, with ``return_to_go`` from
    ``TargetReturn(target_return, mode="reduce")``.

    Args:
        suite: the task suite.
        task: task id, name or :class:`~torchrl_hdt.envs.suite.Task`.
        num_envs: batch size (meta-LfO: the 20 episodes of one iteration).
        target_return: the return to condition on (meta-LfO: the demonstration's return).
        seed: seeds the batch (env ``i`` gets ``seed + i``).
        parallel: one process per env (``ParallelEnv``); by default a vectorised suite steps the
            batch as one env (``suite.make_env(task, num_envs=...)``), others as a ``SerialEnv``.
        env_kwargs: passed to ``suite.make_env``.
    """
    if suite.vectorized and not parallel:
        batched = suite.make_env(task, num_envs=num_envs, **env_kwargs)
    else:
        batched = (ParallelEnv if parallel else SerialEnv)(num_envs, suite.env_factory(task, **env_kwargs))
    env = TransformedEnv(batched, Compose(TargetReturn(float(target_return), mode="reduce", out_keys=["return_to_go"]),
                                          RewardSum(in_keys=["reward"], out_keys=[RETURN_KEY])))
    env.set_seed(seed)
    return env


def episode_returns(episodes: TensorDictBase) -> torch.Tensor:
    """The return of every whole episode of ``episodes [*E, T]``: the last step's
    ``("next", "episode_reward")``, summed by TorchRL's ``RewardSum`` in :func:`make_rollout_env`.

    Examples:
        >>> td = TensorDict({("next", RETURN_KEY): torch.tensor([[[1.0], [3.0]], [[0.0], [2.5]]])}, [2, 2])
        >>> episode_returns(td).tolist()
        [3.0, 2.5]
    """
    total = episodes.get(("next", RETURN_KEY), None)
    if total is None:
        raise ValueError(f"episodes carry no ('next', {RETURN_KEY!r}): roll them out in an env with TorchRL's "
                         f"RewardSum (make_rollout_env); keys: {list(episodes.keys(True))}")
    return total[..., -1, 0]


def make_collector(env, policy, episode_length: int) -> Collector:
    """TorchRL's ``Collector`` yielding one whole episode of every env per batch
    (``[num_envs, episode_length]``).

    The policy finds new episodes from ``step_count`` (no ``InitTracker`` needed)."""
    return Collector(env, policy, frames_per_batch=env.batch_size.numel() * episode_length,
                     total_frames=-1, reset_at_each_iter=True, trust_policy=True,
                     auto_register_policy_transforms=False)


class OnlineEpisodeBuffer:
    """Collected episodes, relabeled with TorchRL's ``Reward2GoTransform`` on the way in.

    Args:
        capacity: most episodes kept (oldest dropped first).
        episode_length: T.
        relabel: ``False`` keeps the ``return_to_go`` the episodes were rolled out with (meta-LfO's
            ``lfo.returns_to_go="collected"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> buffer = OnlineEpisodeBuffer(capacity=10, episode_length=3)
        >>> done = torch.tensor([False, False, True]).expand(2, 3).unsqueeze(-1)
        >>> eps = TensorDict({"observation": torch.zeros(2, 3, 4), "action": torch.zeros(2, 3, 2),
        ...                   "return_to_go": torch.full((2, 3, 1), 99.0),
        ...                   ("next", "reward"): torch.ones(2, 3, 1), ("next", "done"): done},
        ...                  batch_size=[2, 3])
        >>> buffer.extend(eps)
        >>> buffer.episodes["return_to_go"][0, :, 0].tolist()  # relabeled: 99 -> actual returns
        [3.0, 2.0, 1.0]
        >>> buffer.sample_windows(5, context=2)["observation"].shape
        torch.Size([5, 2, 4])
    """

    def __init__(self, capacity: int, episode_length: int, relabel: bool = True):
        self.episode_length = episode_length
        relabeling = Reward2GoTransform(gamma=1.0, in_keys=[("next", "reward")], out_keys=["return_to_go"],
                                        done_key="done") if relabel else None
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), transform=relabeling)

    def __len__(self) -> int:
        return len(self.buffer)

    def extend(self, episodes: TensorDictBase) -> None:
        """Stores whole episodes ``[E, T]`` (relabeling their ``return_to_go`` unless ``relabel=False``)."""
        if episodes.batch_dims != 2 or episodes.shape[1] != self.episode_length:
            raise ValueError(f"expected whole episodes [E, {self.episode_length}], got {tuple(episodes.shape)}")
        keep = [k for k in ONLINE_KEYS if k in episodes.keys(include_nested=True)]
        self.buffer.extend(episodes.select(*keep).to_tensordict())

    @property
    def episodes(self) -> TensorDictBase:
        """Every stored episode ``[E, T]``."""
        return self.buffer.storage[: len(self.buffer)]

    def sample_windows(self, batch_size: int, context: int, generator: torch.Generator | None = None,
                       where: torch.Tensor | None = None, targets: torch.Tensor | None = None) -> TensorDict:
        """``batch_size`` left-padded windows of ``context`` steps, uniform over stored steps (of the
        episodes flagged by ``where``, a bool ``[len(self)]``, if given: e.g. the selected ones).

        Besides the DT's inputs, windows carry ``"target_mask"``: valid steps whose action is an
        imitation target, ``targets`` (bool ``[len(self), T]``, e.g. from
        :func:`~torchrl_hdt.train.selection.imitation_mask`) or by default the steps whose action
        came from the policy, not from ε-greedy exploration (random actions stay in the context:
        they were executed).
        """
        if len(self) == 0:
            raise RuntimeError("the buffer is empty: collect episodes first")
        if where is None:
            episode = torch.randint(len(self), (batch_size,), generator=generator)
        else:
            if where.shape != (len(self),):
                raise ValueError(f"where must be a bool [{len(self)}] over stored episodes, "
                                 f"got {tuple(where.shape)}")
            pool = where.nonzero().squeeze(-1)
            if pool.numel() == 0:
                raise RuntimeError("no stored episode is flagged by `where`")
            episode = pool[torch.randint(pool.numel(), (batch_size,), generator=generator)]
        end = torch.randint(self.episode_length, (batch_size,), generator=generator)
        stored = self.episodes
        episodes = stored.select(*(k for k in ("observation", "action", "return_to_go") if k in stored.keys()))
        if targets is None:
            explored = stored.get("explored", None)
            targets = (torch.ones(episodes.shape, dtype=torch.bool) if explored is None
                       else ~explored.reshape(episodes.shape))
        elif targets.shape != episodes.shape:
            raise ValueError(f"targets must be a bool {tuple(episodes.shape)} over stored steps, "
                             f"got {tuple(targets.shape)}")
        episodes.set("target_mask", targets)
        windows = gather_windows(episodes, episode, end, context)
        windows.batch_size = windows.batch_size[:1]
        windows.set("target_mask", windows["target_mask"] & windows["mask"])
        return windows

    def state_dict(self) -> dict:
        return self.buffer.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.buffer.load_state_dict(state)
