"""CLI for `fit-head`: train the SAVLA head or the GR00T-style baseline on cached features."""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.table import Table

from savla_cli.cli.app import PIPELINE, DataDir, Force, Name, app, get_store, out, report

PRESETS = {
    "paper": {},  # HeadConfig defaults: L = 16, C0 = C1 = 256, 8 heads, T_p = 16 (Sec. V)
    # trains on a laptop CPU (~2 M parameters at the default backbone's D0 = 384)
    "cpu": {"depth": 4, "c0": 128, "c1": 128, "heads": 4, "ffn_mult": 2.0,
            "groot_heads": 4, "groot_head_dim": 16, "groot_mlp_hidden": 256},
}


def _int_list(spec: str | None, flag: str) -> list[int]:
    from savla_cli.errors import UserError

    if not spec:
        return []
    try:
        return sorted({int(x) for x in spec.split(",") if x.strip()})
    except ValueError:
        raise UserError(f"{flag}: '{spec}' must be a comma list of step numbers, e.g. 20000,40000") from None


@app.command("fit-head", rich_help_panel=PIPELINE)
def fit_head(
    features: Annotated[Optional[str], typer.Option("--features", help="features artifact from cache-features "
                                                    "(name, id or prefix). Not needed with --dry-run.",
                                                    show_default=False)] = None,
    head: Annotated[str, typer.Option("--head", help="savla (the SO(3)-equivariant head) or groot (the "
                                      "budget-matched GR00T N1.5-style baseline).")] = "savla",
    preset: Annotated[str, typer.Option("--preset", help="Head sizes: paper (L=16, C0=C1=256, 8 heads, ~100 M "
                                        "parameters) or cpu (L=4, C0=C1=128, 4 heads, FFN x2; baseline 4 heads x 16, ~2 M each).")] = "paper",
    depth: Annotated[Optional[int], typer.Option("--depth", help="Blocks L (overrides the preset).",
                                                 show_default=False)] = None,
    c0: Annotated[Optional[int], typer.Option("--c0", help="Scalar channels C0 (overrides the preset).",
                                              show_default=False)] = None,
    c1: Annotated[Optional[int], typer.Option("--c1", help="Vector channels C1 (overrides the preset).",
                                              show_default=False)] = None,
    heads: Annotated[Optional[int], typer.Option("--heads", help="Attention heads (overrides the preset).",
                                                 show_default=False)] = None,
    horizon: Annotated[Optional[int], typer.Option("--horizon", help="Action chunk length T_p in steps "
                                                   "(default 16).", show_default=False)] = None,
    steps: Annotated[int, typer.Option("--steps", help="Optimizer steps (the paper screens 20K/40K/80K).")] = 20000,
    batch: Annotated[int, typer.Option("--batch", help="Batch size in frames (paper: 16).")] = 16,
    lr: Annotated[float, typer.Option("--lr", help="Peak learning rate of AdamW (paper: 1e-4).")] = 1e-4,
    weight_decay: Annotated[float, typer.Option("--weight-decay", help="AdamW weight decay (GR00T: 1e-5).")] = 1e-5,
    warmup: Annotated[float, typer.Option("--warmup", help="Fraction of steps of linear warm-up before cosine "
                                          "decay (GR00T: 0.05).")] = 0.05,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the initial weights, batches, noise and dropout.")] = 0,
    checkpoints: Annotated[Optional[str], typer.Option("--checkpoints", help="Also keep checkpoints at these steps, "
                                                       "e.g. 20000,40000 (the last step is always kept).",
                                                       show_default=False)] = None,
    match_budget: Annotated[bool, typer.Option("--match-budget/--no-match-budget", help="Choose the baseline's "
                                               "per-head width so both heads have the same parameter count at "
                                               "the features' width, as the paper does.")] = True,
    state_frame: Annotated[str, typer.Option("--state-frame", help="groot only: observed (train on the rows' "
                                             "state and actions as recorded or augmented) or canonical (rotate "
                                             "them by Rz(-theta_hat) first: the full canonicalization wrapper, for "
                                             "features whose front end was the canonicalizer).")] = "observed",
    device: Annotated[Optional[str], typer.Option("--device", help="cpu or cuda. Default: cuda if available.",
                                                  show_default=False)] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Only print both heads' parameter counts at this "
                                          "config (and at the paper's) and exit.")] = False,
    data_dir: DataDir = None, name: Name = None, force: Force = False,
) -> None:
    """Train an action head by flow matching on cached features (resumable, seeded)."""
    from savla_cli.errors import UserError
    from stages import fit_head as stage

    if preset not in PRESETS:
        raise UserError(f"--preset: '{preset}' must be one of {', '.join(PRESETS)}")
    overrides = dict(PRESETS[preset])
    overrides.update({k: v for k, v in dict(depth=depth, c0=c0, c1=c1, heads=heads, horizon=horizon).items()
                      if v is not None})
    store = get_store(data_dir)
    feats = store.resolve(features, kind="features", flag="--features") if features else None
    if dry_run:
        print_param_counts(overrides, feats, store, match_budget)
        return
    if feats is None:
        raise UserError("--features: required (a features artifact from cache-features)")
    tc = stage.TrainConfig(steps=steps, batch=batch, lr=lr, weight_decay=weight_decay, warmup=warmup, seed=seed,
                           checkpoints=_int_list(checkpoints, "--checkpoints"),
                           save_every=max(1, min(500, steps // 10 or 1)))
    art = stage.run(store, feats, head=head, config=overrides, train_config=tc, match_budget=match_budget,
                    state_frame=state_frame, device=device, name=name, force=force)
    if art is None:  # a non-zero torchrun rank: rank 0 reports
        return
    m = art.metrics
    out.print(f"{m['head']} head, {m['params'] / 1e6:.2f} M parameters, {m['steps']} steps, "
              f"final loss {m['final_loss']:.4f}, {m['steps_per_s']:.2f} steps/s, "
              f"{100 * m['compute_fraction']:.1f} % of step time in forward+backward")
    out.print(f"loss curve: {art.path / 'loss.png'}")
    report(art, store)


def print_param_counts(overrides: dict, feats, store, match_budget: bool) -> None:
    from savla_cli.heads_io import config_from_dict
    from savla_cli.models import HEADS, HeadConfig, budget_matched, param_count

    cond_dim = 384  # the default backbone's D0 (DINOv2 ViT-S / MiniLM)
    if feats is not None:
        from savla_cli.features import FeatureReader

        cond_dim = FeatureReader(feats.path).dim
    from dataclasses import asdict

    t = Table(title="trainable parameters (M)", title_justify="left")
    t.add_column("config")
    for h in HEADS:
        t.add_column(f"{h} head", justify="right")
    t.add_column("ratio groot/savla", justify="right")
    this = config_from_dict({**asdict(HeadConfig()), **overrides, "cond_dim": cond_dim})
    rows = [("paper (cond_dim 2048)", HeadConfig()),
            (f"this run (cond_dim {cond_dim})", budget_matched(this) if match_budget else this)]
    for label, cfg in rows:
        n = {h: param_count(cls, cfg) for h, cls in HEADS.items()}
        t.add_row(label, *[f"{n[h] / 1e6:.2f}" for h in HEADS], f"{n['groot'] / n['savla']:.3f}")
    out.print(t)
