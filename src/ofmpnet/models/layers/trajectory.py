"""Agent trajectory encoder: one token per agent from its history, then interaction among agents.

Per agent: the T states (x, y, vx, vy, yaw) are embedded with a learned time embedding, pass temporal
self-attention over the agent's valid steps (validity from the valid flags, not from x == 0, which would
drop the SDC at the origin) and are max-pooled over them; then projected to `dim` and given a type
embedding and, when `num_observed` is set, an embedding of the agent's group (observed agents first,
then those approaching from outside the view). The N agent tokens then attend to each other (valid
agents only). Everything is batched over B x N (no loop over agents), and a scene with no valid agent
gives zero tokens, not NaN.

`temporal="lstm"` swaps the temporal attention and pooling for STrajNet's `TrajEncoderLSTM` (STrajNet
trajNet.py:50-62: a pointwise ELU embedding, then an LSTM whose last hidden state is the agent's
feature), the encoder that the original keeps commented out in its place (OFMPNet
core/models/TrajNet.py:69). Invalid steps enter it as zero vectors (a valid step practically never does:
the embedding has a bias); the original fed them as they were. It is the model override
`trajectory_encoder="lstm"` of `OFMPNetSwin`, not a registered row: the paper's "LSTM" row has its LSTMs in
the decoder (`ofmpnet_lstm`). `dropout` as in `layers.attention`.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ofmpnet.model_inputs import AGENT_FEATURES, AGENT_TYPE_CHANNELS
from ofmpnet.models.layers.attention import TransformerBlock

TEMPORAL_ENCODERS = ("attention", "lstm")


class TrajectoryEncoder(nn.Module):
    """(agents [B, N, T, F], agent_types [B, N, 3], agent_valid [B, N, T] bool) -> (tokens [B, N, dim],
    agent_mask [B, N] bool: agents with at least one valid step). Invalid agents' tokens are zero.

    `temporal_dim`/`temporal_heads` size the per-agent temporal encoder (default `dim`/`num_heads`);
    `temporal` picks it: "attention" or "lstm" (STrajNet's TrajEncoderLSTM; `OFMPNetSwin`'s override
    `trajectory_encoder="lstm"`, in no registered model)."""

    def __init__(
        self, dim: int = 64, num_heads: int = 4, num_steps: int = 11, temporal_depth: int = 1, agent_depth: int = 1,
        mlp_ratio: float = 2.0, temporal_dim: int | None = None, temporal_heads: int | None = None,
        num_observed: int | None = None, temporal: str = "attention", dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if temporal not in TEMPORAL_ENCODERS:
            raise ValueError(f"temporal must be one of {', '.join(TEMPORAL_ENCODERS)}, not {temporal!r}")
        temporal_dim = temporal_dim or dim
        self.embed = nn.Linear(len(AGENT_FEATURES), temporal_dim)
        if temporal == "lstm":
            self.lstm = nn.LSTM(temporal_dim, temporal_dim, num_layers=temporal_depth, batch_first=True)
        else:
            self.lstm = None
            self.time_embed = nn.Parameter(torch.zeros(num_steps, temporal_dim))
            nn.init.trunc_normal_(self.time_embed, std=0.02)
            self.temporal = nn.ModuleList(
                TransformerBlock(temporal_dim, temporal_heads or num_heads, mlp_ratio, dropout=dropout)
                for _ in range(temporal_depth)
            )
        self.proj = nn.Linear(temporal_dim, dim) if temporal_dim != dim else nn.Identity()
        self.type_embed = nn.Linear(len(AGENT_TYPE_CHANNELS), dim, bias=False)
        self.num_observed = num_observed
        self.group_embed = nn.Parameter(torch.zeros(2, dim)) if num_observed is not None else None
        self.interaction = nn.ModuleList(
            TransformerBlock(dim, num_heads, mlp_ratio, dropout=dropout) for _ in range(agent_depth)
        )
        self.out_dim = dim

    def forward(
        self, agents: torch.Tensor, agent_types: torch.Tensor, agent_valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, _, _ = agents.shape
        step_valid = agent_valid.flatten(0, 1)  # [B*N, T]
        x = self._temporal(agents.flatten(0, 1), step_valid)  # [B*N, D]
        agent_mask = agent_valid.any(dim=-1)
        x = self.proj(x.view(b, n, -1).masked_fill(~agent_mask[..., None], 0.0)) + self.type_embed(agent_types)
        if self.group_embed is not None:
            group = (torch.arange(n, device=x.device) >= self.num_observed).long()
            x = x + self.group_embed[group]
        for block in self.interaction:
            x = block(x, key_valid=agent_mask)
        return x.masked_fill(~agent_mask[..., None], 0.0), agent_mask

    def _temporal(self, states: torch.Tensor, step_valid: torch.Tensor) -> torch.Tensor:
        """One feature per agent from its states [B*N, T, F] over its valid steps [B*N, T]."""
        if self.lstm is not None:
            x = F.elu(self.embed(states)) * step_valid[..., None]
            return self.lstm(x)[1][0][-1]  # the last layer's hidden state after the last step
        x = self.embed(states) + self.time_embed[: states.shape[1]]
        for block in self.temporal:
            x = block(x, key_valid=step_valid)
        return x.masked_fill(~step_valid[..., None], float("-inf")).amax(dim=1)
