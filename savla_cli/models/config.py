"""HeadConfig: the sizes of both action heads; defaults are the paper's (Sec. V, setup paragraph).

Fields prefixed `groot_` size only the GR00T N1.5-style baseline (docs/facts.md, "GR00T N1.5 action head");
the rest are the SAVLA head's and the shared flow-matching settings.

Budget matching, from the paper's scale to a small one. Each head is an action trunk (SAVLA: its
embeddings, L equivariant blocks and output; the baseline: the DiT with its state/action encoders
and decoder) plus a condition encoder (SAVLA: a LayerNorm and two linear embeddings of C^(0),
C^(1); the baseline: GR00T's VL self-attention encoder, `groot_vl_layers` blocks at the
backbone's width cond_dim). The paper matches totals at cond_dim 2048: SAVLA 100.97 M (trunk
100.44 M) against the baseline's 103.14 M at these defaults, which splits evenly into VL encoder
50.36 M and DiT 52.78 M. The VL encoder's size is set by cond_dim alone (about 12 cond_dim^2
per layer), so at the default backbone's cond_dim 384 the same total matching (`fit-head --preset cpu`) leaves the
baseline's DiT 0.36 M of its 2.14 M (width 4 x 15 = 60) against SAVLA's 2.09 M trunk: the ratio
DiT / SAVLA trunk falls from 0.53 to 0.17. GR00T N1.5 sizes its VL encoder and its DiT as
separate budgets, so `--preset cpu-fair` (`models.budget_matched(cfg, "trunk")`) gives the
baseline's DiT at least SAVLA's trunk (2.17 M, width 4 x 43 = 172) with the VL encoder (1.78 M)
on top: 3.94 M in all against SAVLA's 2.14 M. It is more generous to the baseline than the
paper's matching (DiT / SAVLA trunk 1.03 instead of 0.53), so a SAVLA advantage under it is not
a matter of the baseline's action capacity.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class HeadConfig:
    depth: int = 16  # L blocks (Sec. V: "L = 16 blocks"); the baseline's DiT depth too (GR00T: 16)
    c0: int = 256  # C0 scalar channels (Sec. V: "typed widths C0 = C1 = 256")
    c1: int = 256  # C1 vector channels, each a 3-vector (Sec. V)
    heads: int = 8  # N_h attention heads, splitting both tracks (Sec. V: "8 attention heads")
    horizon: int = 16  # T_p action steps per chunk (Sec. V: "action horizon T_p = 16")
    cond_dim: int = 2048  # D0, width of the backbone's scalar condition tokens C^(0) (GR00T N1.5: 2048)
    steps: int = 4  # K Euler steps of the sampler (Sec. V: "K = 4 flow-integration steps")
    # FFN hidden width / C for both tracks. Not stated in the paper; 6.5 (1664 channels) gives
    # 100.97 M parameters at the defaults, the paper's 103.3 M within 2.3 % (Sec. V).
    ffn_mult: float = 6.5
    norm_eps: float = 1e-6  # eps inside every sqrt of a norm: keeps exact equivariance, finite grads
    # Flow time during training (docs/facts.md, "GR00T N1.5 flow matching"): "beta" is tau = (s - Beta(alpha, 1)) / s,
    # skewed toward noisy inputs (tau near 0, since Z_tau = tau A + (1 - tau) eps); or "uniform".
    tau_dist: str = "beta"
    tau_alpha: float = 1.5  # GR00T N1.5 Beta(alpha=1.5, beta=1)
    tau_s: float = 0.999  # GR00T N1.5 noise_s: tau in [(s - 1)/s, 1] = [-0.001, 1]
    time_scale: float = 1000.0  # tau is embedded as tau * 1000 (GR00T: 1000 timestep buckets)
    # --- baseline only (GR00T N1.5 flow-matching DiT, reduced as in Sec. V) ---
    groot_heads: int = 7  # Sec. V: "7 attention heads"
    # Per-head width. Sec. V says "hidden width of 192", but 7 x 192 = 1344 gives 486 M
    # parameters, far from the reported 100.8 M, so the width is chosen to match the budget as the
    # paper intends: 7 x 60 = 420 gives 103.14 M vs SAVLA's 100.97 M at the defaults (+2.2 %).
    # About half of it is the VL encoder, which runs at cond_dim = 2048 as in GR00T.
    groot_head_dim: int = 60
    groot_future_tokens: int = 32  # 32 learned "future" tokens (docs/facts.md, "GR00T N1.5 action head")
    groot_vl_layers: int = 1  # Sec. V: "a single-layer VLM-feature self-attention encoder"; 0 = LayerNorm only
    groot_vl_head_dim: int = 64  # GR00T's VL encoder heads: 64 wide over cond_dim (1 head if not divisible)
    groot_mlp_hidden: int = 1024  # state encoder state -> 1024 -> width, decoder likewise (docs/facts.md, same)
    groot_dropout: float = 0.2  # N1.5 dropout 0.2 (attention and FFN outputs, train mode; docs/facts.md); in [0, 1)

    @property
    def f0(self) -> int:
        """Scalar FFN hidden width."""
        return int(round(self.ffn_mult * self.c0))

    @property
    def f1(self) -> int:
        """Vector FFN hidden channels."""
        return int(round(self.ffn_mult * self.c1))


# A CPU-sized config for benches and smoke runs (not from the paper): both heads ~1.6 M
# parameters, the baseline's width (4 x 26) budget-matched as at the paper config.
SMALL_CPU = HeadConfig(
    depth=4, c0=64, c1=64, heads=4, cond_dim=256, groot_heads=4, groot_head_dim=26, groot_mlp_hidden=256
)
