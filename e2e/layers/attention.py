"""Transformer attention blocks used by the DeMo planner: self- or cross-attention followed by an FFN."""

from __future__ import annotations

import torch
from torch import nn


def feed_forward(d_model: int, ffn_dim: int, dropout: float = 0.0) -> nn.Sequential:
    """Transformer FFN: Linear -> GELU -> dropout -> Linear."""
    return nn.Sequential(nn.Linear(d_model, ffn_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_dim, d_model))


class AttentionBlock(nn.Module):
    """Self-attention, or with ``cross=True`` cross-attention to a ``memory``, + FFN, each with a residual.

    ``ffn_dim=0`` leaves the FFN out, for decoder layers that chain several attentions before one shared FFN.

    ``norm_first=True`` is the pre-norm layout DeMo uses (queries and memory normalised separately);
    ``False`` is TransFuser's post-norm layout.
    """

    def __init__(self, d_model: int, n_heads: int, ffn_dim: int, dropout: float = 0.0, norm_first: bool = True,
                 cross: bool = False):
        super().__init__()
        self.norm_first, self.cross = norm_first, cross
        self.attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.norm_attn = nn.LayerNorm(d_model)
        self.norm_memory = nn.LayerNorm(d_model) if cross and norm_first else None  # post-norm: memory as given
        self.norm_ffn = nn.LayerNorm(d_model) if ffn_dim else None
        self.ffn = feed_forward(d_model, ffn_dim, dropout) if ffn_dim else None
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor | None = None) -> torch.Tensor:
        if (memory is not None) != self.cross:
            raise ValueError("AttentionBlock: a cross-attention block needs a memory, a self-attention block none")
        if self.norm_first:
            q = self.norm_attn(x)
            kv = q if memory is None else self.norm_memory(memory)
            x = x + self.dropout(self.attn(q, kv, kv, need_weights=False)[0])
            return x if self.ffn is None else x + self.dropout(self.ffn(self.norm_ffn(x)))
        kv = x if memory is None else memory
        x = self.norm_attn(x + self.dropout(
            self.attn(x, kv, kv, need_weights=False)[0]))
        return x if self.ffn is None else self.norm_ffn(x + self.dropout(self.ffn(x)))
