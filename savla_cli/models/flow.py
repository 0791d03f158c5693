"""Flow matching shared by both heads (paper Eqs. 1-2): interpolant, flow-time sampling, loss,
K-step Euler sampler, and `FlowHead`, the interface both heads implement.

An action chunk is a pair of tensors A = (a_vec (B, T_p, 2, 3), a_sca (B, T_p, 1)); every flow
operation acts on both tracks alike. Z_tau = tau A + (1 - tau) eps, so tau = 0 is pure noise and
tau = 1 the data; the target velocity is A - eps.

Training entry point for a fit-head loop: `loss = head.loss(a_vec, a_sca, s_vec, s_sca, c_sca,
c_vec, c_mask, generator=g)`, then `loss.backward()`. Inference: `head.sample(...)`.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer sinusoidal embedding of a (B,) time: (B,) -> (B, dim), [sin | cos]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=t.dtype, device=t.device) / half)
    args = t[:, None] * freqs[None]  # (B, half)
    emb = torch.cat([torch.sin(args), torch.cos(args)], -1)  # (B, 2 half)
    return nn.functional.pad(emb, (0, dim - 2 * half))  # (B, dim)


def sample_tau(
    batch: int,
    dist: str = "beta",
    alpha: float = 1.5,
    s: float = 0.999,
    generator=None,
    dtype=torch.float32,
    device=None,
) -> torch.Tensor:
    """Training flow times (B,).

    "beta" is GR00T N1.5's rule (docs/facts.md, "GR00T N1.5 flow matching"): tau = (s - x) / s with
    x ~ Beta(alpha, 1), alpha = 1.5, s = 0.999. x leans toward 1, so tau leans toward 0 (noisy
    inputs); tau lies in [(s - 1)/s, 1], i.e. can be -0.001. Beta(alpha, 1) is drawn by inverse
    CDF, x = U^(1/alpha), so it honours `generator`. "uniform" is tau ~ U(0, 1).
    """
    u = torch.rand(batch, generator=generator, dtype=dtype, device=device)  # (B,)
    if dist == "uniform":
        return u
    if dist == "beta":
        return (s - u ** (1.0 / alpha)) / s
    raise ValueError(f"tau_dist must be 'beta' or 'uniform', not {dist!r} (HeadConfig.tau_dist)")


def interpolate(a: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Z_tau = tau A + (1 - tau) eps, tau (B,) broadcast over the trailing axes of one track."""
    t = tau.view(-1, *([1] * (a.dim() - 1)))
    return t * a + (1 - t) * eps


def euler_sample(velocity, noise, steps: int):
    """Z_{k+1} = Z_k + v(Z_k, tau_k) / K, tau_k = k / K, from Z_0 = noise = (n_vec, n_sca).

    `velocity(z_vec, z_sca, tau)` -> (v_vec, v_sca). If v is equivariant and the noise is rotated,
    every iterate is rotated (Eq. eqflow). Returns Z_K = (a_vec, a_sca).
    """
    z_vec, z_sca = noise
    B = z_vec.shape[0]
    for k in range(steps):
        tau = torch.full((B,), k / steps, dtype=z_vec.dtype, device=z_vec.device)  # (B,)
        v_vec, v_sca = velocity(z_vec, z_sca, tau)
        z_vec, z_sca = z_vec + v_vec / steps, z_sca + v_sca / steps
    return z_vec, z_sca


class FlowHead(nn.Module):
    """A velocity field v(Z_tau, S, tau, C) with the shared call, sample and loss interface.

    Subclasses implement `encode` (everything that does not depend on Z or tau, computed once per
    chunk when sampling) and `velocity`. Shapes: z_vec (B, T_p, 2, 3), z_sca (B, T_p, 1), tau (B,),
    s_vec (B, 4, 3), s_sca (B, 2), c_sca (B, N, cond_dim), c_vec (B, N, 3), c_mask (B, N) bool with
    True = keep (None = keep all); outputs are shaped like (z_vec, z_sca).
    """

    def encode(self, s_vec, s_sca, c_sca, c_vec, c_mask):
        raise NotImplementedError

    def velocity(self, z_vec, z_sca, tau, ctx):
        raise NotImplementedError

    @staticmethod
    def _check_mask(c_mask):
        if c_mask is not None and not bool(c_mask.any(-1).all()):
            raise ValueError(
                "c_mask keeps no condition token for some sample: every row of c_mask "
                "(True = keep) needs at least one True"
            )

    def forward(self, z_vec, z_sca, tau, s_vec, s_sca, c_sca, c_vec, c_mask=None):
        """The velocity v(Z_tau, S, tau, C) -> (v_vec (B, T_p, 2, 3), v_sca (B, T_p, 1))."""
        return self.velocity(z_vec, z_sca, tau, self.encode(s_vec, s_sca, c_sca, c_vec, c_mask))

    @torch.no_grad()
    def sample(self, s_vec, s_sca, c_sca, c_vec, c_mask=None, noise=None, steps=None, generator=None):
        """An action chunk (a_vec, a_sca) by K Euler steps from Z_0 = noise (drawn from N(0, I)
        with `generator` if not given). steps defaults to config K. Call `.eval()` first."""
        ctx = self.encode(s_vec, s_sca, c_sca, c_vec, c_mask)
        if noise is None:
            B, T, kw = s_vec.shape[0], self.cfg.horizon, dict(dtype=s_vec.dtype, device=s_vec.device)
            noise = (
                torch.randn(B, T, 2, 3, generator=generator, **kw),
                torch.randn(B, T, 1, generator=generator, **kw),
            )
        return euler_sample(
            lambda zv, zs, tau: self.velocity(zv, zs, tau, ctx), noise, self.cfg.steps if steps is None else steps
        )

    def loss(self, a_vec, a_sca, s_vec, s_sca, c_sca, c_vec, c_mask=None, generator=None):
        """The training loss of Eq. (1): the flow-matching MSE for one batch of ground-truth chunks."""
        return flow_matching_loss(self, a_vec, a_sca, s_vec, s_sca, c_sca, c_vec, c_mask, generator)


def flow_matching_loss(
    head: FlowHead, a_vec, a_sca, s_vec, s_sca, c_sca, c_vec, c_mask=None, generator=None
) -> torch.Tensor:
    """Eq. (1): mean over all 7 action numbers per step of |v(Z_tau, S, tau, C) - (A - eps)|^2.

    eps ~ N(0, I) and tau ~ head.cfg.tau_dist are drawn from `generator` (reproducible batches).
    The squared error sums both tracks, so it is rotation invariant for an equivariant head.
    """
    cfg = head.cfg
    B, kw = a_vec.shape[0], dict(dtype=a_vec.dtype, device=a_vec.device)
    tau = sample_tau(B, cfg.tau_dist, cfg.tau_alpha, cfg.tau_s, generator, **kw)  # (B,)
    e_vec = torch.randn(a_vec.shape, generator=generator, **kw)  # (B, T_p, 2, 3)
    e_sca = torch.randn(a_sca.shape, generator=generator, **kw)  # (B, T_p, 1)
    v_vec, v_sca = head(
        interpolate(a_vec, e_vec, tau), interpolate(a_sca, e_sca, tau), tau, s_vec, s_sca, c_sca, c_vec, c_mask
    )
    sq = (v_vec - (a_vec - e_vec)).square().sum() + (v_sca - (a_sca - e_sca)).square().sum()
    return sq / (a_vec.numel() + a_sca.numel())
