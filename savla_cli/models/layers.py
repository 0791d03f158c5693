"""The SO(3)-equivariant layers of the SAVLA head (paper Sec. IV-A), one small class each.

A token carries a scalar track h (..., C0) and a vector track V. Inside these layers V is stored
channels-last as (..., 3, C1) -- the 3 spatial axes before the channels -- so that every
Vector-Neuron map is one plain GEMM over channels, with no loop over channels or axes. A rotation
R acts on this layout as V -> R V on axis -2 (the same map as `v @ R.T` on the public (..., C1, 3)
layout; the head transposes at its entry and exit). Every docstring says why its layer commutes
with R; tests/test_heads.py checks each one numerically.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class VNLinear(nn.Module):
    """Vector-Neuron linear map V' = W V on the channel axis: (..., 3, C_in) -> (..., 3, C_out).

    Equivariant: W mixes channels and R mixes the 3 spatial axes, so W (R V) = R (W V). It has no
    bias: a constant vector b would not rotate (R W V + b != R (W V + b)).
    """

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(c_out, c_in))  # (C_out, C_in)
        nn.init.kaiming_uniform_(self.weight, a=5**0.5)  # as nn.Linear

    def forward(self, V: torch.Tensor) -> torch.Tensor:
        return F.linear(V, self.weight)


def vector_norms(V: torch.Tensor, eps: float) -> torch.Tensor:
    """Per-channel invariant norms Inv(V) = sqrt(|v_c|^2 + eps): (..., 3, C) -> (..., C).

    |R v| = |v|, and eps is added to an invariant, so the guard keeps exact invariance while
    keeping the gradient finite at v = 0.
    """
    return torch.sqrt(torch.linalg.vecdot(V, V, dim=-2) + eps)


class EqNormModulation(nn.Module):
    """Normalisation and modulation (Eqs. eqmod, scalarmod), with gates from the time embedding.

    h' = LN(h) (1 + gamma0) + beta0;  V' = (1 + g) V / q with q = sqrt(mean_m |v_m|^2 + eps).
    gamma0, beta0, g = Linear(SiLU(t_emb)) are invariant (tau is a scalar), q is invariant, so V'
    is an invariant rescaling of V, hence equivariant. Zero-initialised, so it starts as identity
    modulation (as DiT's adaLN-zero).
    """

    def __init__(self, c0: int, c1: int, eps: float):
        super().__init__()
        self.c0, self.c1, self.eps = c0, c1, eps
        self.ln = nn.LayerNorm(c0, elementwise_affine=False, eps=eps)
        self.mod = nn.Linear(c0, 2 * c0 + c1)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def forward(self, h, V, t_emb):
        # h (B, T, C0), V (B, T, 3, C1), t_emb (B, C0)
        gamma0, beta0, g = self.mod(F.silu(t_emb)).unsqueeze(1).split([self.c0, self.c0, self.c1], -1)
        flat = V.flatten(-2)  # (B, T, 3 C1)
        q = torch.sqrt(torch.linalg.vecdot(flat, flat) / self.c1 + self.eps)  # (B, T) invariant scale
        h = self.ln(h) * (1 + gamma0) + beta0  # (B, T, C0)
        V = V * ((1 + g) / q.unsqueeze(-1)).unsqueeze(-2)  # (B, T, 3, C1)
        return h, V


class EqAttention(nn.Module):
    """Equivariant multi-head attention (Eq. eqattn), self- or cross-attention.

    score_ij = <q^s_i, k^s_j>/sqrt(d_s) + lambda_h sum_m <q^V,m_i, k^V,m_j>/sqrt(3 d_v). Inner
    products of co-rotated vectors are invariant, so the softmax weights alpha are invariant; the
    same alpha sums invariant scalar values (invariant) and equivariant vector values
    (equivariant). Heads split the channels of both tracks. The summed score is one dot product of
    [q^s/sqrt(d_s), lambda_h q^V/sqrt(3 d_v)] with [k^s, k^V] (the 3 d_v vector numbers of a head
    flattened), so both tracks go through one scaled_dot_product_attention call.
    """

    def __init__(self, c0: int, c1: int, heads: int):
        super().__init__()
        if c0 % heads or c1 % heads:
            raise ValueError(f"heads={heads} must divide c0={c0} and c1={c1}")
        self.c0, self.c1, self.heads = c0, c1, heads
        self.d_s, self.d_v = c0 // heads, c1 // heads
        self.q_s, self.kv_s, self.o_s = nn.Linear(c0, c0), nn.Linear(c0, 2 * c0), nn.Linear(c0, c0)
        self.q_V, self.kv_V, self.o_V = VNLinear(c1, c1), VNLinear(c1, 2 * c1), VNLinear(c1, c1)
        self.lam = nn.Parameter(torch.ones(heads))  # lambda_h, one per head

    def _split(self, s, V):
        """(B, T, C0), (B, T, 3, C1) -> (B, H, T, d_s + 3 d_v): per head [scalar | x | y | z], the
        vector rows as strided views, so a single cat copies the data once."""
        B, T, _ = s.shape
        rows = V.view(B, T, 3, self.heads, self.d_v).unbind(2)  # 3 x (B, T, H, d_v)
        return torch.cat([s.view(B, T, self.heads, self.d_s), *rows], -1).transpose(1, 2)

    def keys_values(self, h_kv, V_kv):
        """Joint per-head keys and values, each (B, H, N, d_s + 3 d_v), from h_kv (B, N, C0) and
        V_kv (B, N, 3, C1). Cross-attention computes them once per chunk: the condition tokens do
        not depend on (Z, tau), so the K Euler steps share them."""
        k_s, v_s = self.kv_s(h_kv).chunk(2, -1)  # (B, N, C0) each
        k_V, v_V = self.kv_V(V_kv).chunk(2, -1)  # (B, N, 3, C1) each
        return self._split(k_s, k_V), self._split(v_s, v_V)

    def forward(self, h, V, kv, mask=None):
        # h (B, T, C0), V (B, T, 3, C1); kv = keys_values(...); mask (B, N) True = keep
        B, T, _ = h.shape
        d_s, d_v = self.d_s, self.d_v
        q = self._split(
            self.q_s(h) * d_s**-0.5,  # (B, H, T, d_s + 3 d_v), pre-scaled parts
            self.q_V(V) * (self.lam.repeat_interleave(d_v) * (3 * d_v) ** -0.5),
        )
        k, v = kv  # (B, H, N, d_s + 3 d_v) each
        attn_mask = None if mask is None else mask[:, None, None, :]  # (B, 1, 1, N)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, scale=1.0)
        o = o.transpose(1, 2)  # (B, T, H, d_s + 3 d_v)
        o_s = o[..., :d_s].reshape(B, T, self.c0)  # (B, T, C0)
        o_V = o[..., d_s:].unflatten(-1, (3, d_v)).transpose(2, 3).reshape(B, T, 3, self.c1)
        return self.o_s(o_s), self.o_V(o_V)


class EqFFN(nn.Module):
    """Equivariant FFN with cross-track exchange (Eq. eqffn and "Cross-track interaction").

    Scalars: MLP with GELU on [h, Inv(V)] -- vector -> scalar through invariant norms.
    Vectors: U = W_up V; k = W_k U; with k_hat = k/|k| (guarded) each channel becomes
    GELU(<u, k_hat>) k_hat + (u - <u, k_hat> k_hat) = u + (GELU(x) - x) k_hat, x = <u, k_hat>;
    then scalar -> vector: a gate sigmoid(W_g h) rescales each channel; then W_down.
    U, k rotate with V (VN maps), x and |k| are invariant, the gate is invariant: equivariant.
    """

    def __init__(self, c0: int, c1: int, f0: int, f1: int, eps: float):
        super().__init__()
        self.eps = eps
        self.up_s, self.down_s = nn.Linear(c0 + c1, f0), nn.Linear(f0, c0)
        self.up_V, self.k_V, self.down_V = VNLinear(c1, f1), VNLinear(f1, f1), VNLinear(f1, c1)
        self.gate = nn.Linear(c0, f1)

    def forward(self, h, V):
        # h (B, T, C0), V (B, T, 3, C1)
        s = self.down_s(F.gelu(self.up_s(torch.cat([h, vector_norms(V, self.eps)], -1))))  # (B, T, C0)
        U = self.up_V(V)  # (B, T, 3, F1)
        k = self.k_V(U)  # (B, T, 3, F1) learned directions k_c
        inv_n = torch.rsqrt(torch.linalg.vecdot(k, k, dim=-2) + self.eps)  # (B, T, F1) 1/|k_c|
        x = torch.linalg.vecdot(U, k, dim=-2) * inv_n  # (B, T, F1) <u_c, k_hat_c>
        gate = torch.sigmoid(self.gate(h))  # (B, T, F1) invariant gate per channel
        # gate * (u + (GELU(x) - x) k_hat): one addcmul over the (B, T, 3, F1) tensors
        U = torch.addcmul(U * gate.unsqueeze(-2), ((F.gelu(x) - x) * inv_n * gate).unsqueeze(-2), k)
        return s, self.down_V(U)  # (B, T, C0), (B, T, 3, C1)


class EqBlock(nn.Module):
    """One block: norm+modulation -> attention -> residual; norm+modulation -> FFN -> residual.

    Attention is cross-attention to the condition tokens in even blocks and self-attention among
    the state + action tokens in odd blocks, alternating as in GR00T's DiT, which SAVLA builds on.
    Residual sums of equivariant terms are equivariant.
    """

    def __init__(self, c0: int, c1: int, heads: int, f0: int, f1: int, eps: float, cross: bool):
        super().__init__()
        self.cross = cross
        self.norm1, self.attn = EqNormModulation(c0, c1, eps), EqAttention(c0, c1, heads)
        self.norm2, self.ffn = EqNormModulation(c0, c1, eps), EqFFN(c0, c1, f0, f1, eps)

    def forward(self, h, V, t_emb, c_kv, c_mask):
        # h (B, T, C0), V (B, T, 3, C1); c_kv = attn.keys_values(condition) in cross blocks
        # (else unused), c_mask (B, N) or None
        a_h, a_V = self.norm1(h, V, t_emb)
        if self.cross:
            a_h, a_V = self.attn(a_h, a_V, c_kv, c_mask)
        else:
            a_h, a_V = self.attn(a_h, a_V, self.attn.keys_values(a_h, a_V))
        h, V = h + a_h, V + a_V
        f_h, f_V = self.ffn(*self.norm2(h, V, t_emb))
        return h + f_h, V + f_V
