"""Multi-head attention with key masks that stay finite when every key is masked (empty scenes), and the
pre-norm transformer blocks built on it.

`dropout` is where the original's attention layers have theirs (OFMPNet core/models/TrajNet.py:16, 38-44,
159-167; the paper states 0.1): on the attention weights after the softmax, and after each of the
feed-forward network's two layers. Default 0: off."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def safe_key_mask(key_valid: torch.Tensor) -> torch.Tensor:
    """[..., L] bool key mask with fully masked rows opened to every key, so softmax never sees only -inf;
    callers zero those rows' outputs instead (see `MultiHeadAttention`)."""
    return key_valid | ~key_valid.any(dim=-1, keepdim=True)


class MultiHeadAttention(nn.Module):
    """Attention of queries [B, Lq, dim] over keys/values [B, Lk, kv_dim], with an optional key mask
    [B, Lk] bool. Queries whose keys are all masked get a zero output (their branch adds nothing)."""

    def __init__(self, dim: int, num_heads: int, kv_dim: int | None = None, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim or dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(
        self, query: torch.Tensor, key_value: torch.Tensor, key_valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        b, lq, d = query.shape
        q = self.q(query).view(b, lq, self.num_heads, -1).transpose(1, 2)
        k, v = self.kv(key_value).view(b, key_value.shape[1], 2, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        mask = None if key_valid is None else safe_key_mask(key_valid)[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        out = self.proj(out.transpose(1, 2).reshape(b, lq, d))
        if key_valid is not None:
            out = out * key_valid.any(dim=-1).to(out.dtype)[:, None, None]
        return out


class Mlp(nn.Sequential):
    """Linear-GELU-Linear feed-forward of a transformer block, with dropout after each layer."""

    def __init__(self, dim: int, hidden_dim: int, dropout: float = 0.0) -> None:
        super().__init__(nn.Linear(dim, hidden_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden_dim, dim),
                         nn.Dropout(dropout))


class TransformerBlock(nn.Module):
    """Pre-norm block: x + Attn(LN(x), LN(context)), then x + MLP(LN(x)). Self-attention when `context` is
    None; cross-attention (queries x, keys/values context [B, Lk, kv_dim]) otherwise."""

    def __init__(
        self, dim: int, num_heads: int, mlp_ratio: float = 4.0, kv_dim: int | None = None, norm_eps: float = 1e-5,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim, eps=norm_eps)
        self.norm_kv = nn.LayerNorm(kv_dim, eps=norm_eps) if kv_dim else None
        self.attn = MultiHeadAttention(dim, num_heads, kv_dim, dropout)
        self.norm_mlp = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dropout)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor | None = None, key_valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        q = self.norm_q(x)
        kv = q if context is None else (self.norm_kv or self.norm_q)(context)
        x = x + self.attn(q, kv, key_valid)
        return x + self.mlp(self.norm_mlp(x))


class GroupedLinear(nn.Module):
    """G independent linear maps applied at once: [B, G, L, in] -> [B, G, L, out] (one batched matmul,
    no loop over groups). Initialised like nn.Linear."""

    def __init__(self, groups: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = in_features ** -0.5
        self.weight = nn.Parameter(torch.empty(groups, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(groups, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.matmul(x, self.weight) + self.bias


class GroupedLayerNorm(nn.Module):
    """LayerNorm over the last dim of [B, G, L, dim] with a separate affine per group."""

    def __init__(self, groups: int, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(groups, 1, dim))
        self.bias = nn.Parameter(torch.zeros(groups, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, x.shape[-1:], eps=self.eps) * self.weight + self.bias


class WaypointCrossAttention(nn.Module):
    """K cross-attention blocks, one per waypoint, run as one batched computation: waypoint k's visual
    tokens [B, K, L, dim] query the agent tokens [B, N, context_dim] (shared by every waypoint):

        x_k + FFN_k(LN_k(Attn_k(LN_k(x_k), LN(agents))))

    with attention of inner width `attn_dim` and an FFN attn_dim -> hidden -> dim, the shape of OFMPNet's
    blocks (whose LayerNorm eps of 1e3 flattened every output to its bias; here eps is 1e-5). A scene with
    no valid agent gets no update.

    `recurrent=True` makes it an LSTM-based cross-attention (our reconstruction of the paper's CA-LSTM, see
    docs/fidelity.md): an LSTM runs over the waypoints on every token's attended vector, so that waypoint k's
    update knows what the token attended to at the waypoints before it, and LN_k, FFN_k read its hidden state.
    """

    def __init__(
        self, num_waypoints: int, dim: int, context_dim: int, attn_dim: int, num_heads: int, hidden_dim: int,
        norm_eps: float = 1e-5, dropout: float = 0.0, recurrent: bool = False,
    ) -> None:
        super().__init__()
        if attn_dim % num_heads:
            raise ValueError(f"attn_dim {attn_dim} is not divisible by {num_heads} heads")
        k = num_waypoints
        self.num_heads = num_heads
        self.dropout = dropout
        self.norm_q = GroupedLayerNorm(k, dim, norm_eps)
        self.norm_context = nn.LayerNorm(context_dim, eps=norm_eps)
        self.q = GroupedLinear(k, dim, attn_dim)
        self.kv = GroupedLinear(k, context_dim, 2 * attn_dim)
        self.recurrent = nn.LSTM(attn_dim, attn_dim, batch_first=True) if recurrent else None
        self.norm_out = GroupedLayerNorm(k, attn_dim, norm_eps)
        self.ffn = nn.Sequential(
            GroupedLinear(k, attn_dim, hidden_dim), nn.GELU(), nn.Dropout(dropout), GroupedLinear(k, hidden_dim, dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor, context: torch.Tensor, key_valid: torch.Tensor) -> torch.Tensor:
        b, k, length, _ = x.shape
        heads = self.num_heads
        # 4-D attention, waypoints folded into the batch (CPU's flash kernel and ONNX export want 4-D):
        # q [B K, heads, L, d], keys and values [B K, heads, N, d], mask [B K, 1, 1, N].
        q = self.q(self.norm_q(x)).unflatten(-1, (heads, -1)).transpose(2, 3).flatten(0, 1)
        kv = self.kv(self.norm_context(context)[:, None].expand(-1, k, -1, -1))  # [B, K, N, 2 attn_dim]
        key, value = kv.unflatten(-1, (2, heads, -1)).permute(3, 0, 1, 4, 2, 5).flatten(1, 2)
        mask = safe_key_mask(key_valid).repeat_interleave(k, dim=0)[:, None, None, :]
        attended = F.scaled_dot_product_attention(
            q, key, value, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        ).unflatten(0, (b, k)).transpose(2, 3).flatten(-2)  # [B, K, L, attn_dim]
        if self.recurrent is not None:
            sequences = attended.transpose(1, 2).flatten(0, 1)  # [B L, K, attn_dim]: one sequence per token
            attended = self.recurrent(sequences)[0].unflatten(0, (b, length)).transpose(1, 2)
        update = self.ffn(self.norm_out(attended))
        return x + update * key_valid.any(dim=-1).to(x.dtype)[:, None, None, None]
