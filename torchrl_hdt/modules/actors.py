"""Actors: the HDT networks wrapped as ``TensorDictModule`` / ``TensorDictSequential``.

Training-time actors read windows (``[*B, K, ...]`` entries) and write ``"action_pred"``:

* :func:`make_dt_actor`: the DT alone (pre-training; fine-tuning with injected adapters; full
  fine-tuning);
* :func:`make_hdt_actor`: ``hypernetwork(demo without actions) -> ("adapter", ...) -> DT`` with
  per-sample generated weights, so one batch mixes tasks and gradients reach the hypernetwork;
* :func:`make_pdt_actor`: Prompt-DT, the demo (without actions) as the prompt.

:class:`RolloutContext` turns a window actor into an env policy: it keeps the last K steps of every
running episode and writes ``"action"``. Keys are configurable through :class:`ActorKeys`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn

from torchrl_hdt.device import module_device
from torchrl_hdt.modules.decision_transformer import predict_last_step
from torchrl_hdt.precision import resolve_autocast

__all__ = ["ActorKeys", "HyperNetworkModule", "make_dt_actor", "make_hdt_actor", "make_pdt_actor",
           "RolloutContext"]


@dataclass(frozen=True)
class ActorKeys:
    """Tensordict keys of the actors (see the key table of docs/design.md); ``ActorKeys().set(...)`` returns a
    copy with some keys changed, like TorchRL's ``set_keys``."""

    observation: str = "observation"
    action: str = "action"
    return_to_go: str = "return_to_go"
    timestep: str = "timestep"
    mask: str = "mask"
    demo: str = "demo"
    adapter: str = "adapter"
    action_pred: str = "action_pred"
    step_count: str = "step_count"

    def set(self, **keys) -> "ActorKeys":
        return replace(self, **keys)

    def window_in_keys(self) -> dict:
        """``{forward kwarg: tensordict key}`` of a DT's window inputs."""
        return {"observation": self.observation, "action": self.action,
                "return_to_go": self.return_to_go, "timestep": self.timestep, "mask": self.mask}


class HyperNetworkModule(TensorDictModuleBase):
    """Runs a :class:`~torchrl_hdt.modules.HyperNetwork` on ``(demo, ...)`` entries and writes its
    weights under ``(adapter, name)``.

    Reads ``(demo, "observation")``, ``(demo, "return_to_go")``, ``(demo, "timestep")`` and, if
    present, ``(demo, "mask")`` and ``(demo, "id")``: samples sharing a demo id share one
    encoding, computed once. ``(demo, "action")`` is never read.
    """

    def __init__(self, hypernet: nn.Module, keys: ActorKeys = ActorKeys()):
        super().__init__()
        self.hypernet, self.keys = hypernet, keys
        self.in_keys = [(keys.demo, k) for k in ("observation", "return_to_go", "timestep")]
        self.out_keys = [(keys.adapter, name) for name in hypernet.out_names]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        demo = tensordict.get(self.keys.demo, None)
        if not isinstance(demo, TensorDictBase):
            raise ValueError(f"the hypernetwork reads a demonstration under {self.keys.demo!r}: a TensorDict "
                             f"with 'observation' [*B, H, obs_dim], 'return_to_go' [*B, H, 1] and 'timestep' "
                             f"[*B, H]; got {type(demo).__name__} (keys: {list(tensordict.keys())})")
        obs, rtg, t = (_entry(demo, self.keys.demo, k, n) for k, n in (("observation", 1), ("return_to_go", 1),
                                                                      ("timestep", 0)))
        if not obs.shape[:-1] == rtg.shape[:-1] == t.shape:
            raise ValueError(f"the entries of {self.keys.demo!r} disagree in their [*B, H] dims: observation "
                             f"{list(obs.shape)}, return_to_go {list(rtg.shape)} (expected [*B, H, 1]), "
                             f"timestep {list(t.shape)} (expected [*B, H])")
        mask, ids = demo.get("mask", None), demo.get("id", None)
        if ids is not None:  # one encoding per distinct demonstration
            batch = ids.shape
            ids = ids.reshape(-1)
            uniq, inverse = torch.unique(ids, return_inverse=True)
            first = torch.full((uniq.numel(),), ids.numel(), dtype=torch.long, device=ids.device)
            first.scatter_reduce_(0, inverse, torch.arange(ids.numel(), device=ids.device), "amin")
            h = obs.shape[len(batch)]
            flat = lambda x: x.reshape(ids.numel(), h, *x.shape[len(batch) + 1:])[first]  # noqa: E731
            outs = self.hypernet(flat(obs), flat(rtg), flat(t), None if mask is None else flat(mask))
            outs = [o[inverse].reshape(*batch, *o.shape[1:]) for o in outs]
        else:
            outs = self.hypernet(obs, rtg, t, mask)
        for key, out in zip(self.out_keys, outs):
            tensordict.set(key, out)
        return tensordict


def _entry(td: TensorDictBase, where: str, key: str, event_dims: int) -> torch.Tensor:
    """``td[key]``, a tensor with at least a batch and a time dim before ``event_dims`` more."""
    value = td.get(key, None)
    if not isinstance(value, torch.Tensor) or value.dim() < 2 + event_dims:
        got = "missing" if value is None else f"shape {list(getattr(value, 'shape', []))}"
        raise ValueError(f"{where!r} needs {key!r} of shape [*B, H{', D' * event_dims}], got {got}")
    return value


def make_dt_actor(backbone: nn.Module, keys: ActorKeys = ActorKeys()) -> TensorDictModule:
    """The DT (with whatever adapters are injected in it) as a ``TensorDictModule``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hdt.modules import DecisionTransformer
        >>> actor = make_dt_actor(DecisionTransformer(obs_dim=6, act_dim=2, embed_dim=32))
        >>> td = TensorDict(observation=torch.randn(4, 20, 6), action=torch.zeros(4, 20, 2),
        ...                 return_to_go=torch.ones(4, 20, 1), timestep=torch.arange(20).expand(4, 20),
        ...                 mask=torch.ones(4, 20, dtype=torch.bool), batch_size=[4])
        >>> actor(td)["action_pred"].shape
        torch.Size([4, 20, 2])
    """
    return TensorDictModule(backbone, in_keys=keys.window_in_keys(), out_keys=[keys.action_pred])


def make_hdt_actor(backbone: nn.Module, hypernet: nn.Module,
                   keys: ActorKeys = ActorKeys()) -> TensorDictSequential:
    """``hypernet(demo) -> (adapter, ...) -> DT``: HDT with per-sample generated weights.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hdt.modules import DecisionTransformer, HyperNetwork
        >>> dt = DecisionTransformer(obs_dim=6, act_dim=2, embed_dim=32, n_layers=2)
        >>> actor = make_hdt_actor(dt, HyperNetwork(6, 32, 2, bottleneck=4, embed_dim=16, z_dim=16))
        >>> td = TensorDict(observation=torch.randn(4, 20, 6), action=torch.zeros(4, 20, 2),
        ...                 return_to_go=torch.ones(4, 20, 1), timestep=torch.arange(20).expand(4, 20),
        ...                 mask=torch.ones(4, 20, dtype=torch.bool),
        ...                 demo=TensorDict(observation=torch.randn(4, 50, 6),
        ...                                 return_to_go=torch.ones(4, 50, 1),
        ...                                 timestep=torch.arange(50).expand(4, 50), batch_size=[4]),
        ...                 batch_size=[4])
        >>> out = actor(td)
        >>> out["action_pred"].shape, out["adapter", "down"].shape
        (torch.Size([4, 20, 2]), torch.Size([4, 2, 32, 4]))
    """
    kind = getattr(hypernet, "kind", "adapter")
    in_keys = {**keys.window_in_keys(), ("adapter" if kind == "adapter" else "ia3"): keys.adapter}
    dt = TensorDictModule(backbone, in_keys=in_keys, out_keys=[keys.action_pred])
    return TensorDictSequential(HyperNetworkModule(hypernet, keys), dt)


def make_pdt_actor(backbone: nn.Module, keys: ActorKeys = ActorKeys()) -> TensorDictModule:
    """Prompt-DT: reads ``(demo, observation|return_to_go|timestep|mask)`` as the prompt."""
    if getattr(backbone, "prompt_embed", None) is None:
        raise ValueError("make_pdt_actor needs a backbone built with prompt_length > 0")
    in_keys = {**keys.window_in_keys(), "prompt": keys.demo}
    return TensorDictModule(backbone, in_keys=in_keys, out_keys=[keys.action_pred])


class RolloutContext(TensorDictModuleBase):
    """An env policy from a window actor: keeps the last ``K`` steps of every running episode.

    Each call reads the current ``observation``, ``return_to_go`` (e.g. from TorchRL's
    ``TargetReturn`` transform) and ``step_count`` (TorchRL's ``StepCounter``) of a batch of envs,
    appends them to per-env histories (cleared where ``step_count == 0``), runs ``actor`` on the
    left-padded windows, writes the last step's prediction as ``"action"``, applies
    ``exploration`` (e.g. ε-greedy) if given, and records the action actually taken. All of it is
    batched over envs: no per-env Python work. The histories and the actor live on the actor's
    device (e.g. a GPU); the envs' tensordicts stay where they are (the CPU): observations are
    moved in, actions out.

    Args:
        actor: a window actor (e.g. :func:`make_dt_actor`) writing ``keys.action_pred``.
        context: K.
        obs_dim, act_dim: sizes.
        keys: :class:`ActorKeys`.
        exploration: optional ``TensorDictBase -> TensorDictBase`` that may change ``"action"``.
        autocast: run the actor under ``torch.autocast(device, torch.bfloat16)``: ``True``,
            ``False`` or ``"auto"`` (where bf16 is fast, see :mod:`torchrl_hdt.precision`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hdt.modules import DecisionTransformer
        >>> policy = RolloutContext(make_dt_actor(DecisionTransformer(6, 2, embed_dim=32)), 20, 6, 2)
        >>> td = TensorDict(observation=torch.randn(3, 6), return_to_go=torch.ones(3, 1),
        ...                 step_count=torch.zeros(3, 1, dtype=torch.long), batch_size=[3])
        >>> policy(td)["action"].shape
        torch.Size([3, 2])
    """

    def __init__(self, actor: Callable, context: int, obs_dim: int, act_dim: int,
                 keys: ActorKeys = ActorKeys(), exploration: Callable | None = None,
                 autocast: bool | str = False):
        super().__init__()
        self.actor, self.context, self.obs_dim, self.act_dim = actor, context, obs_dim, act_dim
        resolve_autocast(autocast)  # a clear error now rather than at the first step
        self.keys, self.exploration, self.autocast = keys, exploration, autocast
        self.in_keys = [keys.observation, keys.return_to_go, keys.step_count]
        self.out_keys = [keys.action]
        self._history: TensorDict | None = None

    def reset(self) -> None:
        """Forgets every running episode."""
        self._history = None

    def _device(self, default: torch.device) -> torch.device:
        return module_device(self.actor, default) if isinstance(self.actor, nn.Module) else default

    def _histories(self, n: int, device) -> TensorDict:
        h = self._history
        if h is None or h.batch_size[0] != n:
            k = self.context
            h = TensorDict({
                self.keys.observation: torch.zeros(n, k, self.obs_dim, device=device),
                self.keys.action: torch.zeros(n, k, self.act_dim, device=device),
                self.keys.return_to_go: torch.zeros(n, k, 1, device=device),
                self.keys.timestep: torch.zeros(n, k, dtype=torch.long, device=device),
                self.keys.mask: torch.zeros(n, k, dtype=torch.bool, device=device),
            }, batch_size=[n, k], device=device)
        return h

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.keys
        batch = tensordict.batch_size
        env_obs = tensordict.get(keys.observation)
        device = self._device(env_obs.device)
        obs = env_obs.reshape(-1, self.obs_dim).to(device)
        n = obs.shape[0]
        t = tensordict.get(keys.step_count).reshape(n).to(device)
        hist = self._histories(n, device)
        hist[t == 0] = 0  # new episodes start empty (mask False)
        step = TensorDict({
            keys.observation: obs.float(),
            keys.action: torch.zeros(n, self.act_dim, device=obs.device),
            keys.return_to_go: tensordict.get(keys.return_to_go).reshape(n, 1).float().to(device),
            keys.timestep: t.long(),
            keys.mask: torch.ones(n, dtype=torch.bool, device=obs.device),
        }, batch_size=[n])
        hist = torch.cat([hist[:, 1:], step.unsqueeze(1)], dim=1)
        with torch.autocast(obs.device.type, torch.bfloat16,
                            enabled=resolve_autocast(self.autocast, obs.device)):
            with predict_last_step(self.actor):  # the last step's action is the only one read
                pred = self.actor(_window_td(hist))
        action = pred.get(keys.action_pred)[:, -1].float()
        tensordict.set(keys.action, action.reshape(*batch, self.act_dim).to(env_obs.device))
        if self.exploration is not None:
            tensordict = self.exploration(tensordict)
        hist[keys.action][:, -1] = tensordict.get(keys.action).reshape(n, self.act_dim).to(device)
        self._history = hist
        return tensordict


def _window_td(hist: TensorDict) -> TensorDict:
    """The history ``[N, K]`` as a window batch ``[N]`` (the actor's expected layout)."""
    return TensorDict({k: hist.get(k) for k in hist.keys()}, batch_size=hist.batch_size[:1])
