"""The baseline: a GR00T N1.5-style flow-matching DiT head, budget-matched to SAVLA (Sec. V).

Built from docs/facts.md, "GR00T N1.5 action head": sequence [state token | 32 learned future tokens | T_p
action tokens], adaptive LayerNorm on the time embedding, blocks alternating cross-attention to
the condition tokens (even) and self-attention (odd), a LayerNorm and a one-layer self-attention
encoder over the condition tokens first, final AdaLN and output projection. Unlike GR00T's code
the condition padding mask is applied. It is not equivariant, by design: it sees the typed inputs
as one flat, untyped vector.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from savla_cli.models.config import HeadConfig
from savla_cli.models.flow import FlowHead, sinusoidal_embedding

STATE_DIM = 4 * 3 + 2  # the typed state flattened: [p - c_ws, r1, r2, g] (12) + gripper (2)
ACTION_DIM = 2 * 3 + 1  # the raw 7-D action [dp, omega, gripper]
TIME_FREQS = 256  # diffusers' Timesteps(256) in GR00T's DiT timestep encoder


class Attention(nn.Module):
    """Multi-head attention with biases (diffusers' Attention as GR00T configures it)."""

    def __init__(self, dim: int, kv_dim: int, heads: int, head_dim: int, dropout: float):
        super().__init__()
        self.heads, self.head_dim, inner = heads, head_dim, heads * head_dim
        self.q, self.k, self.v = nn.Linear(dim, inner), nn.Linear(kv_dim, inner), nn.Linear(kv_dim, inner)
        self.o, self.drop = nn.Linear(inner, dim), nn.Dropout(dropout)

    def keys_values(self, c):
        """Per-head keys and values (B, H, N, d) each of c (B, N, kv_dim); cross-attention computes
        them once per chunk, shared by the K Euler steps."""
        B, N = c.shape[:2]
        k = self.k(c).view(B, N, self.heads, self.head_dim).transpose(1, 2)  # (B, H, N, d)
        v = self.v(c).view(B, N, self.heads, self.head_dim).transpose(1, 2)  # (B, H, N, d)
        return k, v

    def forward(self, x, kv, mask=None):
        # x (B, T, dim), kv = keys_values(...), mask (B, N) True = keep
        B, T = x.shape[:2]
        q = self.q(x).view(B, T, self.heads, self.head_dim).transpose(1, 2)  # (B, H, T, d)
        k, v = kv
        m = None if mask is None else mask[:, None, None, :]  # (B, 1, 1, N)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=m).transpose(1, 2).reshape(B, T, -1)
        return self.drop(self.o(o))  # (B, T, dim)


def _ff(dim: int, dropout: float) -> nn.Sequential:
    """GELU feed-forward, 4x wide (diffusers' FeedForward, gelu-approximate as in GR00T)."""
    return nn.Sequential(
        nn.Linear(dim, 4 * dim), nn.GELU(approximate="tanh"), nn.Linear(4 * dim, dim), nn.Dropout(dropout)
    )


class VLBlock(nn.Module):
    """Pre-norm self-attention block over the condition tokens at the backbone width."""

    def __init__(self, dim: int, head_dim: int, dropout: float):
        super().__init__()
        heads = dim // head_dim if dim % head_dim == 0 else 1
        self.norm1, self.attn = nn.LayerNorm(dim), Attention(dim, dim, heads, dim // heads, dropout)
        self.norm2, self.ff = nn.LayerNorm(dim), _ff(dim, dropout)

    def forward(self, x, mask):
        y = self.norm1(x)
        x = x + self.attn(y, self.attn.keys_values(y), mask)
        return x + self.ff(self.norm2(x))


class DiTBlock(nn.Module):
    """AdaLN(t) -> (cross- or self-)attention -> residual; LayerNorm -> GELU FFN -> residual."""

    def __init__(self, dim: int, cond_dim: int, heads: int, head_dim: int, dropout: float, cross: bool):
        super().__init__()
        self.cross = cross
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ada = nn.Linear(dim, 2 * dim)  # (scale, shift) from SiLU(t_emb)
        self.attn = Attention(dim, cond_dim if cross else dim, heads, head_dim, dropout)
        self.norm2, self.ff = nn.LayerNorm(dim, elementwise_affine=False), _ff(dim, dropout)

    def forward(self, x, t_emb, c_kv, c_mask):
        # x (B, T, dim); c_kv = attn.keys_values(condition) in cross blocks (else unused)
        scale, shift = self.ada(F.silu(t_emb)).unsqueeze(1).chunk(2, -1)  # (B, 1, dim) each
        y = self.norm1(x) * (1 + scale) + shift
        x = x + (self.attn(y, c_kv, c_mask) if self.cross else self.attn(y, self.attn.keys_values(y)))
        return x + self.ff(self.norm2(x))


class GrootHead(FlowHead):
    """GR00T N1.5-style velocity field with SavlaHead's interface, on untyped inputs.

    The state is the flat 14-vector [s_vec.flatten(), s_sca] and each action step the flat
    7-vector [z_vec.flatten(), z_sca] = [dp, omega, gripper]. c_vec is accepted and ignored, as
    GR00T has no geometric condition (SAVLA's reference points are its contribution). Sizes:
    width = groot_heads x groot_head_dim (7 x 60 = 420 at the defaults, see HeadConfig), depth
    cfg.depth, cross-attention keys/values from cond_dim, VL encoder at cond_dim.
    """

    def __init__(self, cfg: HeadConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or HeadConfig()
        D, hid, p = cfg.groot_heads * cfg.groot_head_dim, cfg.groot_mlp_hidden, cfg.groot_dropout
        self.state_enc = nn.Sequential(nn.Linear(STATE_DIM, hid), nn.ReLU(), nn.Linear(hid, D))
        self.future = nn.Parameter(torch.randn(cfg.groot_future_tokens, D) * 0.02)  # (32, D)
        self.act_w1, self.act_w2, self.act_w3 = nn.Linear(ACTION_DIM, D), nn.Linear(2 * D, D), nn.Linear(D, D)
        self.pos = nn.Parameter(torch.randn(cfg.horizon, D) * 0.02)  # (T_p, D) learned positions
        self.time = nn.Sequential(nn.Linear(TIME_FREQS, D), nn.SiLU(), nn.Linear(D, D))
        self.vl_ln = nn.LayerNorm(cfg.cond_dim)
        self.vl_enc = nn.ModuleList(VLBlock(cfg.cond_dim, cfg.groot_vl_head_dim, p) for _ in range(cfg.groot_vl_layers))
        self.blocks = nn.ModuleList(
            DiTBlock(D, cfg.cond_dim, cfg.groot_heads, cfg.groot_head_dim, p, cross=(i % 2 == 0))
            for i in range(cfg.depth)
        )
        self.norm_out = nn.LayerNorm(D, elementwise_affine=False)
        self.ada_out = nn.Linear(D, 2 * D)
        self.out = nn.Linear(D, D)
        self.decoder = nn.Sequential(nn.Linear(D, hid), nn.ReLU(), nn.Linear(hid, ACTION_DIM))

    def encode(self, s_vec, s_sca, c_sca, c_vec, c_mask):
        self._check_mask(c_mask)
        c = self.vl_ln(c_sca)  # (B, N, cond_dim)
        for block in self.vl_enc:
            c = block(c, c_mask)
        state = torch.cat([s_vec.flatten(1), s_sca], -1)  # (B, 14) untyped
        return dict(
            s=self.state_enc(state).unsqueeze(1),  # (B, 1, D)
            c_kv=[b.attn.keys_values(c) if b.cross else None for b in self.blocks],
            c_mask=c_mask,
        )

    def velocity(self, z_vec, z_sca, tau, ctx):
        B, T = z_vec.shape[:2]
        D = self.pos.shape[1]
        t = torch.trunc(tau * self.cfg.time_scale)  # (B,) GR00T's discretised timestep (.long())
        a = torch.cat([z_vec.flatten(2), z_sca], -1)  # (B, T_p, 7) untyped action
        a_t = sinusoidal_embedding(t, D).unsqueeze(1).expand(B, T, D)  # (B, T_p, D)
        a = self.act_w3(F.silu(self.act_w2(torch.cat([self.act_w1(a), a_t], -1)))) + self.pos
        x = torch.cat([ctx["s"], self.future.expand(B, -1, -1), a], 1)  # (B, 1 + 32 + T_p, D)
        t_emb = self.time(sinusoidal_embedding(t, TIME_FREQS))  # (B, D)
        for block, c_kv in zip(self.blocks, ctx["c_kv"]):
            x = block(x, t_emb, c_kv, ctx["c_mask"])
        shift, scale = self.ada_out(F.silu(t_emb)).unsqueeze(1).chunk(2, -1)
        x = self.out(self.norm_out(x[:, -T:]) * (1 + scale) + shift)  # (B, T_p, D)
        v = self.decoder(x)  # (B, T_p, 7)
        return v[..., :6].unflatten(-1, (2, 3)), v[..., 6:]  # (B, T_p, 2, 3), (B, T_p, 1)
