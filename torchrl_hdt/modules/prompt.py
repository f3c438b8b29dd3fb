"""Prompt-DT (Xu et al., 2022), the PDT baseline: a demonstration without actions as a prompt.

The demonstration ``(R̂_i, s_i)`` is subsampled to ``prompt_length`` evenly spaced steps, embedded
with its own linear layers (as Prompt-DT does; the timestep embedding is the DT's own, which keeps
PDT's size at the paper's 13M) into two tokens per step, and prepended to the DT context; the causal mask lets every context token see the whole prompt.

Prompt-tuning (the PDT fine-tuning baseline) optimises only the prompt itself:
:class:`PromptTuner` holds the demonstration's observations and returns-to-go as trainable
parameters and writes them where the DT actor reads its prompt.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["PromptEmbedding", "PromptTuner", "subsample_indices"]


def subsample_indices(length: int, prompt_length: int, device=None) -> torch.Tensor:
    """``prompt_length`` evenly spaced step indices of a demonstration of ``length`` steps (all
    of them when it is shorter)."""
    if length <= prompt_length:
        return torch.arange(length, device=device)
    return torch.linspace(0, length - 1, prompt_length, device=device).round().long()


class PromptEmbedding(nn.Module):
    """Embeds an (already normalised) action-free demonstration into prompt tokens.

    Args:
        obs_dim: observation size.
        embed_dim: token size.
        prompt_length: number of demonstration steps kept (evenly spaced).

    Forward args: ``observation [N, H, obs]``, ``return_to_go [N, H, 1]``, ``timestep [N, H]``,
    ``timestep_embedding`` (the DT's ``nn.Embedding``), ``mask [N, H]`` (optional).

    Returns (forward): ``tokens [N, 2P, d]`` and ``mask [N, 2P]``.

    Examples:
        >>> import torch
        >>> emb = PromptEmbedding(obs_dim=4, embed_dim=32, prompt_length=5)
        >>> tokens, mask = emb(torch.randn(2, 50, 4), torch.randn(2, 50, 1),
        ...                    torch.arange(50).expand(2, 50), torch.nn.Embedding(100, 32))
        >>> tokens.shape, mask.shape
        (torch.Size([2, 10, 32]), torch.Size([2, 10]))
    """

    def __init__(self, obs_dim: int, embed_dim: int, prompt_length: int):
        super().__init__()
        self.prompt_length = prompt_length
        self.embed_state = nn.Linear(obs_dim, embed_dim)
        self.embed_return = nn.Linear(1, embed_dim)

    def forward(self, observation: torch.Tensor, return_to_go: torch.Tensor, timestep: torch.Tensor,
                timestep_embedding: nn.Embedding,
                mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        n, h = observation.shape[:2]
        idx = subsample_indices(h, self.prompt_length, observation.device)
        observation, return_to_go, timestep = observation[:, idx], return_to_go[:, idx], timestep[:, idx]
        mask = torch.ones(n, idx.numel(), dtype=torch.bool, device=observation.device) \
            if mask is None else mask[:, idx]
        te = timestep_embedding(timestep.long().clamp(0, timestep_embedding.num_embeddings - 1))
        tokens = torch.stack([self.embed_return(return_to_go) + te,
                              self.embed_state(observation) + te], dim=2)
        return tokens.reshape(n, 2 * idx.numel(), -1), mask.repeat_interleave(2, dim=1)


class PromptTuner(TensorDictModuleBase):
    """The tuned prompt of PDT's prompt-tuning: a demonstration's states and returns-to-go as
    parameters (nothing else is optimised).

    It writes ``(prompt_key, "observation")``, ``"return_to_go"``, ``"timestep"`` and ``"mask"``
    expanded to the input batch, so it goes in front of a PDT actor in a ``TensorDictSequential``.

    Args:
        demo: a tensordict ``[H]`` with ``observation``, ``return_to_go``, ``timestep`` (one
            demonstration, no batch dim); its ``action``, if any, is never read.
        prompt_length: steps kept (evenly spaced), as in the DT's ``prompt_length``.
        prompt_key: where the prompt is written (default ``"demo"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> demo = TensorDict(observation=torch.randn(200, 39), return_to_go=torch.rand(200, 1),
        ...                   timestep=torch.arange(200), batch_size=[200])
        >>> tuner = PromptTuner(demo, prompt_length=150)
        >>> sum(p.numel() for p in tuner.parameters())  # 150 * (39 + 1)
        6000
        >>> tuner(TensorDict(batch_size=[8]))["demo", "observation"].shape
        torch.Size([8, 150, 39])
    """

    def __init__(self, demo: TensorDictBase, prompt_length: int, prompt_key: str = "demo"):
        super().__init__()
        idx = subsample_indices(demo["observation"].shape[0], prompt_length)
        self.observation = nn.Parameter(demo["observation"][idx].detach().clone().float())
        self.return_to_go = nn.Parameter(demo["return_to_go"][idx].detach().clone().float())
        self.register_buffer("timestep", demo["timestep"][idx].detach().clone().long())
        self.prompt_key = prompt_key
        self.in_keys = []
        self.out_keys = [(prompt_key, k) for k in ("observation", "return_to_go", "timestep", "mask")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        b = tensordict.batch_size
        p = self.timestep.shape[0]
        values = {
            "observation": self.observation.expand(*b, *self.observation.shape),
            "return_to_go": self.return_to_go.expand(*b, *self.return_to_go.shape),
            "timestep": self.timestep.expand(*b, p),
            "mask": torch.ones(*b, p, dtype=torch.bool, device=self.timestep.device),
        }
        for k, v in values.items():
            tensordict.set((self.prompt_key, k), v)
        return tensordict
