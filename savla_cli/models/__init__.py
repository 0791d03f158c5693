"""Action heads: the SO(3)-equivariant SAVLA head, the GR00T N1.5-style baseline, and the flow
matching they share. Tensor functions only: nothing here knows the simulator, the store or the CLI.

    from savla_cli.models import HeadConfig, SavlaHead, GrootHead
    head = SavlaHead(HeadConfig())          # or GrootHead(cfg): same call / sample / loss
    loss = head.loss(a_vec, a_sca, s_vec, s_sca, c_sca, c_vec, c_mask)        # training
    a_vec, a_sca = head.sample(s_vec, s_sca, c_sca, c_vec, c_mask, noise=(n_vec, n_sca))
"""

from savla_cli.models.config import SMALL_CPU, HeadConfig
from savla_cli.models.flow import FlowHead, euler_sample, flow_matching_loss, sample_tau
from savla_cli.models.groot_head import GrootHead
from savla_cli.models.savla_head import SavlaHead

HEADS = {"savla": SavlaHead, "groot": GrootHead}  # for a --head flag


def param_count(head_cls, cfg: HeadConfig) -> int:
    """Trainable parameters of head_cls(cfg), counted on the meta device (no memory, instant)."""
    import torch

    with torch.device("meta"):
        return sum(p.numel() for p in head_cls(cfg).parameters() if p.requires_grad)


__all__ = [
    "HeadConfig",
    "SMALL_CPU",
    "SavlaHead",
    "GrootHead",
    "FlowHead",
    "HEADS",
    "euler_sample",
    "flow_matching_loss",
    "sample_tau",
    "param_count",
    "param_split",
    "budget_matched",
    "MATCH_SCOPES",
    "CONDITION_MODULES",
]


CONDITION_MODULES = {"SavlaHead": ("cond_ln", "cond_h", "cond_V"), "GrootHead": ("vl_ln", "vl_enc")}
"""Per head class, the submodules that only encode the condition tokens before the action trunk
reads them: SAVLA's LayerNorm and C^(0)/C^(1) embeddings; the baseline's VL self-attention encoder
(GR00T N1.5 counts it apart from its DiT). Everything else is the action trunk: state, action and
time embeddings, the L blocks (their cross-attention keys/values included) and the output."""


def param_split(head_cls, cfg: HeadConfig) -> dict[str, int]:
    """{"trunk", "condition", "total"} trainable parameters of head_cls(cfg) (meta device)."""
    import torch

    with torch.device("meta"):
        head = head_cls(cfg)
    total = sum(p.numel() for p in head.parameters() if p.requires_grad)
    cond = sum(
        p.numel()
        for name in CONDITION_MODULES[head_cls.__name__]
        for p in getattr(head, name).parameters()
        if p.requires_grad
    )
    return {"trunk": total - cond, "condition": cond, "total": total}


MATCH_SCOPES = ("total", "trunk")


def budget_matched(cfg: HeadConfig, scope: str = "total") -> HeadConfig:
    """cfg with groot_head_dim chosen from SAVLA's parameter count at this cond_dim and width.

    scope "total" (the paper's budget matching): GrootHead's total count as close as possible to
    SavlaHead's. scope "trunk": the smallest width whose action trunk (the DiT, see param_split) has
    at least as many parameters as SAVLA's trunk, the VL encoder counted on top, as GR00T N1.5
    budgets them separately. The two differ at every size because the VL encoder runs at
    cond_dim whatever the width: at the paper's config "total" gives a DiT of half SAVLA's trunk
    (51.3 M vs 100.4 M), at cond_dim 384 and the cpu preset's width only a sixth (0.36 M vs
    2.09 M); "trunk" gives at least SAVLA's trunk at any size (HeadConfig explains the choice)."""
    import dataclasses

    if scope not in MATCH_SCOPES:
        raise ValueError(f"scope must be one of {MATCH_SCOPES}, not {scope!r}")
    at = lambda d: dataclasses.replace(cfg, groot_head_dim=d)  # noqa: E731
    if scope == "total":
        count = lambda d: param_count(GrootHead, at(d))  # noqa: E731
        target = param_count(SavlaHead, cfg)
    else:
        count = lambda d: param_split(GrootHead, at(d))["trunk"]  # noqa: E731
        target = param_split(SavlaHead, cfg)["trunk"]
    lo, hi = 1, 1024  # GrootHead's count grows with its head width: bisect
    while lo < hi:
        mid = (lo + hi) // 2
        if count(mid) < target:
            lo = mid + 1
        else:
            hi = mid
    if scope == "trunk":
        return at(lo)  # the smallest width with at least SAVLA's trunk
    best = min((max(lo - 1, 1), lo), key=lambda d: abs(count(d) - target))
    return at(best)
