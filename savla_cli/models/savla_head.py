"""The SAVLA head: an SO(3)-equivariant flow-matching velocity field (paper Sec. IV-A).

Reads top to bottom next to the paper: typed embeddings, L blocks of equivariant
norm/modulation, attention and FFN (layers.py), and a typed output. It is equivariant to
rotations only: positions enter already relative to the workspace centre (p - c_ws, and
reference points relative to it), so no translation acts on the inputs.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from savla_cli.models.config import HeadConfig
from savla_cli.models.flow import FlowHead, sinusoidal_embedding
from savla_cli.models.layers import EqBlock, EqNormModulation, VNLinear


def _mlp(d_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.SiLU(), nn.Linear(d, d))


class SavlaHead(FlowHead):
    """v(rho_A(R) Z, rho_S(R) S, tau, rho_C(R) C) = rho_A(R) v(Z, S, tau, C) for all R in SO(3).

    Type-1 inputs (rotate as `v @ R.T`): z_vec (B, T_p, 2, 3) = [dp, omega] per step, s_vec
    (B, 4, 3) = [p - c_ws, r1, r2, g], c_vec (B, N, 3) reference points (0 for wrist/language
    tokens). Type-0 inputs: z_sca (B, T_p, 1), s_sca (B, 2), tau (B,), c_sca (B, N, cond_dim).
    Why it holds: type-0 inputs only ever meet invariants; type-1 inputs only meet VN maps,
    invariant rescalings and invariant attention weights (layers.py); no bias is ever added to a
    vector. The learned position embedding lives on the scalar track only for that reason.
    Tokens: 1 state token + T_p action tokens; conditions are attended in even blocks.
    """

    def __init__(self, cfg: HeadConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or HeadConfig()
        C0, C1 = cfg.c0, cfg.c1
        self.state_h, self.state_V = _mlp(2, C0), VNLinear(4, C1)  # rho0 by MLP, rho1 by VN
        self.action_h, self.action_V = _mlp(1, C0), VNLinear(2, C1)
        self.pos = nn.Parameter(torch.zeros(1 + cfg.horizon, C0))  # (1 + T_p, C0), scalars only
        self.time = _mlp(C0, C0)  # MLP of the sinusoidal embedding of tau
        self.cond_ln = nn.LayerNorm(cfg.cond_dim)
        self.cond_h, self.cond_V = nn.Linear(cfg.cond_dim, C0), VNLinear(1, C1)
        self.blocks = nn.ModuleList(
            EqBlock(C0, C1, cfg.heads, cfg.f0, cfg.f1, cfg.norm_eps, cross=(i % 2 == 0)) for i in range(cfg.depth)
        )
        self.norm_out = EqNormModulation(C0, C1, cfg.norm_eps)
        self.out_h, self.out_V = nn.Linear(C0, 1), VNLinear(C1, 2)

    def encode(self, s_vec, s_sca, c_sca, c_vec, c_mask):
        """State token and the blocks' condition keys/values, independent of (Z, tau): computed
        once per chunk, shared by the K Euler steps."""
        self._check_mask(c_mask)
        c_h = self.cond_h(self.cond_ln(c_sca))  # (B, N, C0) C^(0) embedded
        c_V = self.cond_V(c_vec.unsqueeze(-1))  # (B, N, 3, C1) C^(1) embedded from 1 channel
        return dict(
            s_h=self.state_h(s_sca).unsqueeze(1),  # (B, 1, C0)
            s_V=self.state_V(s_vec.transpose(-1, -2)).unsqueeze(1),  # (B, 1, 3, C1)
            c_kv=[b.attn.keys_values(c_h, c_V) if b.cross else None for b in self.blocks],
            c_mask=c_mask,
        )

    def velocity(self, z_vec, z_sca, tau, ctx):
        t_emb = self.time(sinusoidal_embedding(tau * self.cfg.time_scale, self.cfg.c0))  # (B, C0)
        h = torch.cat([ctx["s_h"], self.action_h(z_sca)], 1) + self.pos  # (B, 1 + T_p, C0)
        V = torch.cat([ctx["s_V"], self.action_V(z_vec.transpose(-1, -2))], 1)  # (B, 1 + T_p, 3, C1)
        for block, c_kv in zip(self.blocks, ctx["c_kv"]):
            h, V = block(h, V, t_emb, c_kv, ctx["c_mask"])
        h, V = self.norm_out(h[:, 1:], V[:, 1:], t_emb)  # action tokens only
        return self.out_V(V).transpose(-1, -2), self.out_h(h)  # (B, T_p, 2, 3), (B, T_p, 1)
