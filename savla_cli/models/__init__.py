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
           "flow_matching_loss", "sample_tau", "param_count"]
