"""fit-head's optimisation settings (`TrainConfig`) and the one-line checks of its knobs, run
before any features are read.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from savla_cli.infra.errors import UserError


@dataclass
class TrainConfig:
    """Optimisation settings; defaults are the paper's (Sec. V) and GR00T N1.5's (docs/facts.md,
    "GR00T N1.5 training recipe")."""

    steps: int = 20000  # Sec. V screens 20K / 40K / 80K steps
    batch: int = 16  # Sec. V
    lr: float = 1e-4  # Sec. V
    weight_decay: float = 1e-5  # GR00T N1.5
    betas: tuple[float, float] = (0.95, 0.999)  # GR00T N1.5
    warmup: float = 0.05  # GR00T N1.5: 5 % linear warm-up, then cosine decay
    seed: int = 0
    checkpoints: list[int] = field(default_factory=list)  # extra steps to keep a checkpoint at
    log_every: int = 10  # steps per point of the loss curve
    save_every: int = 500  # steps between resume states
    # Validation (stages/fit_head.py); 0 = none, as the paper (the CLI defaults to 0.1).
    val_frac: float = 0.0  # share of each task's demos held out
    val_every: int = 250  # steps between validation points
    val_frames: int = 256  # held-out rows scored per point (fixed, seeded)
    val_seed: int = 0  # seed of the held-out split, its rows and noise (not --seed: heads of other seeds share it)

    def lr_at(self, step: int) -> float:
        warm = max(1, int(round(self.warmup * self.steps)))
        if step < warm:
            return self.lr * (step + 1) / warm
        progress = (step - warm) / max(1, self.steps - warm)
        return self.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


MAX_HORIZON = 256  # longest action chunk fit-head accepts (the paper's is 16)


DEVICE_HELP = "cpu, cuda or cuda:<index>"  # savla_cli.infra.device.DEVICE_HELP


def resolve_device(device: str | None) -> str:
    """The torch device to train on, as a string: the given one after checking it exists, or (None)
    cuda if available, else cpu (`savla_cli.infra.device.resolve_device` with default "auto")."""
    from savla_cli.infra.device import resolve_device as resolve

    return str(resolve(device, default="auto"))


def check_train_config(tc: TrainConfig) -> None:
    """One-line errors for settings no run can train with (before any work)."""
    finite = lambda x: isinstance(x, (int, float)) and math.isfinite(x)  # noqa: E731
    if tc.steps < 1:
        raise UserError(f"--steps: {tc.steps} must be at least 1")
    if tc.batch < 1:
        raise UserError(f"--batch: {tc.batch} must be at least 1")
    if not finite(tc.lr) or tc.lr <= 0:
        raise UserError(f"--lr: {tc.lr} must be a finite number above 0 (the paper's is 1e-4)")
    if not finite(tc.warmup) or not 0 <= tc.warmup < 1:
        raise UserError(f"--warmup: {tc.warmup} must be a fraction of the steps in [0, 1) (GR00T: 0.05)")
    if not finite(tc.weight_decay) or tc.weight_decay < 0:
        raise UserError(f"--weight-decay: {tc.weight_decay} must be a finite number of at least 0 (GR00T: 1e-5)")
    if not finite(tc.val_frac) or not 0 <= tc.val_frac < 1:
        raise UserError(
            f"--val-frac: {tc.val_frac} must be a fraction of each task's demos in [0, 1) (0 = no validation)"
        )
    if tc.val_every < 1:
        raise UserError(f"--val-every: {tc.val_every} must be at least 1 step")
    if tc.val_frames < 1:
        raise UserError(f"--val-frames: {tc.val_frames} must be at least 1")
    bad = [c for c in tc.checkpoints if not 1 <= c <= tc.steps]
    if bad:
        raise UserError(f"--checkpoints: {bad} outside 1-{tc.steps} (--steps)")


def check_head_config(cfg) -> None:
    """One-line errors for head sizes that cannot be built (before any work)."""
    for flag, v in (("--depth", cfg.depth), ("--c0", cfg.c0), ("--c1", cfg.c1), ("--heads", cfg.heads)):
        if v < 1:
            raise UserError(f"{flag}: {v} must be at least 1")
    if cfg.c0 % cfg.heads or cfg.c1 % cfg.heads:
        raise UserError(
            f"--heads {cfg.heads} must divide both --c0 ({cfg.c0}) and --c1 ({cfg.c1}): "
            f"the attention heads split both tracks"
        )
    if not 1 <= cfg.horizon <= MAX_HORIZON:
        raise UserError(f"--horizon: {cfg.horizon} must be 1-{MAX_HORIZON} action steps (the paper's is 16)")
    if cfg.groot_vl_layers < 0:
        raise UserError(f"--vl-layers: {cfg.groot_vl_layers} must be at least 0 (GR00T N1.5: 1)")
    if not (
        isinstance(cfg.groot_dropout, (int, float)) and math.isfinite(cfg.groot_dropout) and 0 <= cfg.groot_dropout < 1
    ):
        raise UserError(f"--dropout: {cfg.groot_dropout} must be a probability in [0, 1) (GR00T N1.5: 0.2)")
    if cfg.groot_heads < 1 or cfg.groot_head_dim < 1:
        raise UserError("the baseline's groot_heads and groot_head_dim must be at least 1")


def head_config(reader, overrides: dict, match_budget: bool | str = False):
    """HeadConfig with the paper's defaults, cond_dim from the features (`reader`, or an int), and
    the given overrides; with `match_budget` the baseline's head width is chosen from SAVLA's
    parameter count at this cond_dim: True or "total" matches the totals, as the paper does
    (100.8 M vs 103.3 M), "trunk" gives the baseline's DiT at least SAVLA's trunk
    (`models.budget_matched`)."""
    from savla_cli.policy.heads_io import config_from_dict
    from savla_cli.models import HeadConfig, budget_matched

    d = asdict(HeadConfig())
    d.update({k: v for k, v in overrides.items() if v is not None})
    d["cond_dim"] = reader if isinstance(reader, int) else reader.dim
    cfg = config_from_dict(d)
    check_head_config(cfg)
    if not match_budget:
        return cfg
    return budget_matched(cfg, "total" if match_budget is True else match_budget)


def check_run_args(head: str, state_frame: str, action_norm: str | None, match_budget) -> None:
    from savla_cli.models import HEADS, MATCH_SCOPES
    from savla_cli.policy.normalize import ACTION_NORMS

    if head not in HEADS:
        raise UserError(f"--head: '{head}' must be one of {', '.join(HEADS)}")
    if state_frame not in ("observed", "canonical"):
        raise UserError(f"--state-frame: '{state_frame}' must be observed or canonical")
    if state_frame == "canonical" and head != "groot":
        raise UserError(
            "--state-frame canonical is for the groot head; the SAVLA head is equivariant and "
            "takes the state in the observed frame with the rotated reference points"
        )
    if action_norm is not None and action_norm not in ACTION_NORMS:
        raise UserError(f"--action-norm: '{action_norm}' must be one of {', '.join(ACTION_NORMS)}")
    if head == "savla" and action_norm not in (None, "rms"):
        raise UserError(
            "--action-norm minmax is for the groot head: per-axis min-max scaling of the SAVLA "
            "head's action vectors would break its equivariance; use rms (its default)"
        )
    if match_budget not in (True, False) and match_budget not in MATCH_SCOPES:
        raise UserError(f"--match-scope: '{match_budget}' must be one of {', '.join(MATCH_SCOPES)}")
