"""Agent trajectory encoder: one token per agent from its history, then interaction among agents.

Per agent: the T states (x, y, vx, vy, yaw) are embedded with a learned time embedding, pass temporal
self-attention over the agent's valid steps (validity from the valid flags, not from x == 0, which would
drop the SDC at the origin) and are max-pooled over them; then projected to `dim` and given a type
embedding and, when `num_observed` is set, an embedding of the agent's group (observed agents first,
then those approaching from outside the view). The N agent tokens then attend to each other (valid
agents only). Everything is batched over B x N (no loop over agents), and a scene with no valid agent
gives zero tokens, not NaN.
"""

from __future__ import annotations

import torch
from torch import nn

from ofmpnet.features import AGENT_FEATURES, AGENT_TYPE_CHANNELS
from ofmpnet.models.layers.attention import TransformerBlock


class TrajectoryEncoder(nn.Module):
    """(agents [B, N, T, F], agent_types [B, N, 3], agent_valid [B, N, T] bool) -> (tokens [B, N, dim],
    agent_mask [B, N] bool: agents with at least one valid step). Invalid agents' tokens are zero.

    `temporal_dim`/`temporal_heads` size the per-agent temporal attention (default `dim`/`num_heads`)."""

    def __init__(
        self, dim: int = 64, num_heads: int = 4, num_steps: int = 11, temporal_depth: int = 1, agent_depth: int = 1,
        mlp_ratio: float = 2.0, temporal_dim: int | None = None, temporal_heads: int | None = None,
        num_observed: int | None = None,
    ) -> None:
        super().__init__()
        temporal_dim = temporal_dim or dim
        self.embed = nn.Linear(len(AGENT_FEATURES), temporal_dim)
        self.time_embed = nn.Parameter(torch.zeros(num_steps, temporal_dim))
        nn.init.trunc_normal_(self.time_embed, std=0.02)
        self.temporal = nn.ModuleList(
            TransformerBlock(temporal_dim, temporal_heads or num_heads, mlp_ratio) for _ in range(temporal_depth)
        )
        self.proj = nn.Linear(temporal_dim, dim) if temporal_dim != dim else nn.Identity()
        self.type_embed = nn.Linear(len(AGENT_TYPE_CHANNELS), dim, bias=False)
        self.num_observed = num_observed
        self.group_embed = nn.Parameter(torch.zeros(2, dim)) if num_observed is not None else None
        self.interaction = nn.ModuleList(TransformerBlock(dim, num_heads, mlp_ratio) for _ in range(agent_depth))
        self.out_dim = dim

    def forward(
        self, agents: torch.Tensor, agent_types: torch.Tensor, agent_valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, t, _ = agents.shape
        x = (self.embed(agents) + self.time_embed[:t]).flatten(0, 1)  # [B*N, T, D]
        step_valid = agent_valid.flatten(0, 1)
        for block in self.temporal:
            x = block(x, key_valid=step_valid)
        x = x.masked_fill(~step_valid[..., None], float("-inf")).amax(dim=1)
        agent_mask = agent_valid.any(dim=-1)
        x = self.proj(x.view(b, n, -1).masked_fill(~agent_mask[..., None], 0.0)) + self.type_embed(agent_types)
        if self.group_embed is not None:
            group = (torch.arange(n, device=x.device) >= self.num_observed).long()
            x = x + self.group_embed[group]
        for block in self.interaction:
            x = block(x, key_valid=agent_mask)
        return x.masked_fill(~agent_mask[..., None], 0.0), agent_mask
