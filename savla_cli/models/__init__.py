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


__all__ = ["HeadConfig", "SMALL_CPU", "SavlaHead", "GrootHead", "FlowHead", "HEADS", "euler_sample",
           "flow_matching_loss", "sample_tau", "param_count", "budget_matched"]


def budget_matched(cfg: HeadConfig) -> HeadConfig:
    """cfg with groot_head_dim chosen so GrootHead has as many parameters as SavlaHead (the
    paper's budget matching, for any cond_dim or width; the defaults are already matched)."""
    import dataclasses

    target = param_count(SavlaHead, cfg)
    lo, hi = 1, 1024  # GrootHead's count grows with its head width: bisect
    while lo < hi:
        mid = (lo + hi) // 2
        if param_count(GrootHead, dataclasses.replace(cfg, groot_head_dim=mid)) < target:
            lo = mid + 1
        else:
            hi = mid
    best = min((max(lo - 1, 1), lo), key=lambda d: abs(
        param_count(GrootHead, dataclasses.replace(cfg, groot_head_dim=d)) - target))
    return dataclasses.replace(cfg, groot_head_dim=best)
