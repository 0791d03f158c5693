"""CLI for `fit-head`: train the SAVLA head or the GR00T-style baseline on cached features."""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.table import Table

from savla_cli.cli.app import PIPELINE, DataDir, Force, Name, app, get_store, out, report
from savla_cli.cli.features import DEVICE_HELP, DTYPE_HELP, check_device_dtype

PRESETS = {
    "paper": {},  # HeadConfig defaults: L = 16, C0 = C1 = 256, 8 heads, T_p = 16 (Sec. V)
    # trains on a laptop CPU (~2 M parameters at the default backbone's D0 = 384)
    "cpu": {
        "depth": 4,
        "c0": 128,
        "c1": 128,
        "heads": 4,
        "ffn_mult": 2.0,
        "groot_heads": 4,
        "groot_head_dim": 16,
        "groot_mlp_hidden": 256,
    },
}
# The same sizes, but the baseline's width matched on the action trunk alone, its VL encoder on top
# (models.budget_matched; HeadConfig's docstring says why). "match_scope" is read by fit_head.run
# (and so by quickstart), not a HeadConfig field; presets without it match totals, as the paper.
PRESETS["cpu-fair"] = {**PRESETS["cpu"], "match_scope": "trunk"}


def _int_list(spec: str | None, flag: str) -> list[int]:
    from savla_cli.infra.errors import UserError

    if not spec:
        return []
    try:
        return sorted({int(x) for x in spec.split(",") if x.strip()})
    except ValueError:
        raise UserError(f"{flag}: '{spec}' must be a comma list of step numbers, e.g. 20000,40000") from None


@app.command("fit-head", rich_help_panel=PIPELINE)
def fit_head(
    features: Annotated[
        Optional[str],
        typer.Option(
            "--features",
            help="features artifact from cache-features (name, id or prefix). Not needed with --dry-run.",
            show_default=False,
        ),
    ] = None,
    head: Annotated[
        str,
        typer.Option(
            "--head", help="savla (the SO(3)-equivariant head) or groot (the budget-matched GR00T N1.5-style baseline)."
        ),
    ] = "savla",
    preset: Annotated[
        str,
        typer.Option(
            "--preset",
            help="Head sizes: paper (L=16, C0=C1=256, 8 heads, ~100 M "
            "parameters each, totals matched); cpu (L=4, C0=C1=128, 4 heads, FFN x2; "
            "baseline 4 heads, totals matched: ~2.1 M each at D0=384, of which the "
            "baseline's VL encoder takes 1.78 M and its DiT 0.36 M); cpu-fair (the same, "
            "but the baseline's DiT gets at least SAVLA's 2.09 M action trunk and the VL "
            "encoder comes on top: 3.94 M at D0=384). --dry-run prints the "
            "split.",
        ),
    ] = "paper",
    match_scope: Annotated[
        Optional[str],
        typer.Option(
            "--match-scope",
            help="With --match-budget: total (both "
            "heads' totals equal, as the paper) or trunk (the baseline's "
            "DiT at least SAVLA's action trunk, its VL encoder on top). "
            "Default: the preset's (total for paper and cpu, trunk for "
            "cpu-fair).",
            show_default=False,
        ),
    ] = None,
    vl_layers: Annotated[
        Optional[int],
        typer.Option(
            "--vl-layers",
            help="groot only: layers of the baseline's "
            "VL self-attention encoder over the condition tokens (default 1, "
            "Sec. V; 0 = LayerNorm only).",
            show_default=False,
        ),
    ] = None,
    dropout: Annotated[
        Optional[float],
        typer.Option(
            "--dropout",
            help="groot only: dropout probability after "
            "every attention and FFN output of the baseline, in [0, 1) "
            "(default 0.2, GR00T N1.5's).",
            show_default=False,
        ),
    ] = None,
    action_norm: Annotated[
        Optional[str],
        typer.Option(
            "--action-norm",
            help="Scaling of the action vectors "
            "(dp, omega) the head regresses: rms (one RMS per vector, "
            "SAVLA's rule and its only choice) or minmax (per number to "
            "[-1, 1], GR00T's). The gripper is min-max in both. "
            "Default: rms for savla, minmax for groot.",
            show_default=False,
        ),
    ] = None,
    depth: Annotated[
        Optional[int], typer.Option("--depth", help="Blocks L (overrides the preset).", show_default=False)
    ] = None,
    c0: Annotated[
        Optional[int], typer.Option("--c0", help="Scalar channels C0 (overrides the preset).", show_default=False)
    ] = None,
    c1: Annotated[
        Optional[int], typer.Option("--c1", help="Vector channels C1 (overrides the preset).", show_default=False)
    ] = None,
    heads: Annotated[
        Optional[int], typer.Option("--heads", help="Attention heads (overrides the preset).", show_default=False)
    ] = None,
    horizon: Annotated[
        Optional[int],
        typer.Option("--horizon", help="Action chunk length T_p in steps, 1-256 (default 16).", show_default=False),
    ] = None,
    steps: Annotated[int, typer.Option("--steps", help="Optimizer steps (the paper screens 20K/40K/80K).")] = 20000,
    batch: Annotated[int, typer.Option("--batch", help="Batch size in frames (paper: 16).")] = 16,
    lr: Annotated[
        float, typer.Option("--lr", help="Peak learning rate of AdamW, finite and > 0 (paper: 1e-4).")
    ] = 1e-4,
    weight_decay: Annotated[
        float, typer.Option("--weight-decay", help="AdamW weight decay, >= 0 (GR00T: 1e-5).")
    ] = 1e-5,
    warmup: Annotated[
        float,
        typer.Option(
            "--warmup", help="Fraction of the steps, in [0, 1), of linear warm-up before cosine decay (GR00T: 0.05)."
        ),
    ] = 0.05,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the initial weights, batches, noise and dropout.")] = 0,
    checkpoints: Annotated[
        Optional[str],
        typer.Option(
            "--checkpoints",
            help="Also keep checkpoints at these steps, e.g. 20000,40000 (the last step is always kept).",
            show_default=False,
        ),
    ] = None,
    val_frac: Annotated[
        float,
        typer.Option(
            "--val-frac",
            help="Share of each task's demos held out from "
            "training for validation, in [0, 1): round(share x demos), at least "
            "one per task that has 2 or more, seeded by --val-seed. 0 = train on "
            "all, no validation.",
        ),
    ] = 0.1,
    val_every: Annotated[
        int,
        typer.Option(
            "--val-every",
            help="Steps between validation points (also at step 0 "
            "and at the last step): the open-loop error of sampled action chunks "
            "on held-out frames, mean |a - a_demo| in LIBERO action units, with "
            "a zero and a mean-action predictor's for scale.",
        ),
    ] = 250,
    val_frames: Annotated[
        int,
        typer.Option(
            "--val-frames",
            help="Held-out frames (rows) scored at every validation point (a fixed seeded set; all if fewer).",
        ),
    ] = 256,
    val_seed: Annotated[
        int,
        typer.Option(
            "--val-seed",
            help="Seed of the held-out split, its frames and the "
            "sampling noise (apart from --seed, so heads of different seeds hold "
            "out the same demos).",
        ),
    ] = 0,
    match_budget: Annotated[
        bool,
        typer.Option(
            "--match-budget/--no-match-budget",
            help="Choose the baseline's "
            "per-head width from SAVLA's parameter count at the features' "
            "width (see --match-scope), as the paper does.",
        ),
    ] = True,
    state_frame: Annotated[
        str,
        typer.Option(
            "--state-frame",
            help="groot only: observed (train on the rows' "
            "state and actions as recorded or augmented) or canonical (rotate "
            "them by Rz(-theta_hat) first: the full canonicalization wrapper, for "
            "features whose front end was the canonicalizer).",
        ),
    ] = "observed",
    device: Annotated[
        Optional[str],
        typer.Option(
            "--device",
            help=f"{DEVICE_HELP}, or auto. Default: cuda if available (auto). Not part of the artifact id.",
            show_default=False,
        ),
    ] = None,
    dtype: Annotated[
        str,
        typer.Option(
            "--dtype",
            help=f"Training precision: {DTYPE_HELP}; bfloat16 autocasts the "
            f"forward pass (weights and optimizer state stay float32) and changes the "
            f"artifact id.",
        ),
    ] = "float32",
    compile_: Annotated[
        bool,
        typer.Option(
            "--compile",
            help="Run the training forward pass through torch.compile (one process; "
            "the first steps compile, ~1-1.5 min on one CPU core). Measured on this project's "
            "CPU: SAVLA's step 1.5x faster, the baseline's unchanged (docs/bench/README.md). "
            "Losses agree with eager ones to ~1e-7, so it changes the artifact id. Default: off.",
        ),
    ] = False,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run",
            help="Only print both heads' parameter counts at this "
            "config (and at the paper's), split into action trunk and condition "
            "encoder, and exit without training.",
        ),
    ] = False,
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Train an action head by flow matching on cached features (resumable, seeded)."""
    from savla_cli.infra.errors import UserError
    from stages import fit_head as stage

    if preset not in PRESETS:
        raise UserError(f"--preset: '{preset}' must be one of {', '.join(PRESETS)}")
    overrides = dict(PRESETS[preset])
    overrides.update(
        {
            k: v
            for k, v in dict(
                depth=depth,
                c0=c0,
                c1=c1,
                heads=heads,
                horizon=horizon,
                groot_vl_layers=vl_layers,
                groot_dropout=dropout,
            ).items()
            if v is not None
        }
    )
    scope = match_scope or overrides.pop("match_scope", "total")
    overrides.pop("match_scope", None)
    match = scope if match_budget else False
    tc = stage.TrainConfig(
        steps=steps,
        batch=batch,
        lr=lr,
        weight_decay=weight_decay,
        warmup=warmup,
        seed=seed,
        checkpoints=_int_list(checkpoints, "--checkpoints"),
        save_every=max(1, min(500, steps // 10 or 1)),
        val_frac=val_frac,
        val_every=val_every,
        val_frames=val_frames,
        val_seed=val_seed,
    )
    # checks every knob and the sizes before anything is read; "total" is the old boolean default:
    # pass True so that runs made before scopes existed keep their ids
    if not dry_run:  # --dry-run trains nothing, so it runs anywhere
        check_device_dtype(device, dtype, default_device="auto")
    opts = stage.Options(
        head=head,
        config=overrides,
        train_config=tc,
        match_budget=True if match == "total" else match,
        state_frame=state_frame,
        action_norm=action_norm,
        device=None if dry_run else device,
        dtype="float32" if dry_run else dtype,
        compile=compile_ and not dry_run,
    )
    store = get_store(data_dir)
    feats = store.resolve(features, kind="features", flag="--features") if features else None
    if dry_run:
        print_param_counts(overrides, feats, store, match)
        return
    if feats is None:
        raise UserError("--features: required (a features artifact from cache-features)")
    art = stage.run(store, feats, opts, name=name, force=force)
    if art is None:  # a non-zero torchrun rank: rank 0 reports
        return
    m = art.metrics
    out.print(
        f"{m['head']} head, {m['params'] / 1e6:.2f} M parameters, {m['steps']} steps, "
        f"final loss {m['final_loss']:.4f}, {m['steps_per_s']:.2f} steps/s, "
        f"{100 * m['compute_fraction']:.1f} % of step time in forward+backward"
    )
    out.print(f"loss curve: {art.path / 'loss.png'}")
    if m.get("val_curve"):
        v = m["val_curve"][-1]
        out.print(
            f"validation at step {v['step']} on {m['val']['frames']} held-out frames of "
            f"{m['val']['val_demos']} demos: open-loop error {v['val_err']:.4f} (zero predictor "
            f"{v['zero_err']:.4f}, mean action {v['mean_err']:.4f}); curves: {art.path / 'curves.png'}"
        )
        if "val_err_xyz" in v:
            out.print(
                "  by part: "
                + ", ".join(
                    f"{k} {v[f'val_err_{k}']:.4f} (zero {v[f'zero_err_{k}']:.4f})" for k in ("xyz", "rot", "grip")
                )
            )
    report(art, store)


def print_param_counts(overrides: dict, feats, store, match_budget) -> None:
    """Both heads' trainable parameters, split into action trunk and condition encoder, at the
    paper's config and at this run's (match_budget: False, True / "total" or "trunk")."""
    from dataclasses import asdict

    from savla_cli.policy.heads_io import config_from_dict
    from savla_cli.models import HEADS, HeadConfig, budget_matched, param_split

    cond_dim = 384  # the default backbone's D0 (DINOv2 ViT-S / MiniLM)
    if feats is not None:
        from savla_cli.formats.features import FeatureReader

        cond_dim = FeatureReader(feats.path).dim
    this = config_from_dict({**asdict(HeadConfig()), **overrides, "cond_dim": cond_dim})
    scope = "total" if match_budget is True else match_budget
    label = f"this run (cond_dim {cond_dim}, {'matched: ' + scope if scope else 'not matched'})"
    rows = [("paper (cond_dim 2048)", HeadConfig()), (label, budget_matched(this, scope) if scope else this)]
    t = Table(title="trainable parameters (M): action trunk + condition encoder = total", title_justify="left")
    t.add_column("config")
    for h in HEADS:
        t.add_column(f"{h} head", justify="right")
    t.add_column("groot/savla: trunk, total", justify="right")
    t.add_column("groot width", justify="right")
    for name, cfg in rows:
        n = {h: param_split(cls, cfg) for h, cls in HEADS.items()}
        cell = lambda d: f"{d['trunk'] / 1e6:.3f} + {d['condition'] / 1e6:.3f} = {d['total'] / 1e6:.3f}"  # noqa: E731
        t.add_row(
            name,
            *[cell(n[h]) for h in HEADS],
            f"{n['groot']['trunk'] / n['savla']['trunk']:.3f}, {n['groot']['total'] / n['savla']['total']:.3f}",
            f"{cfg.groot_heads} x {cfg.groot_head_dim}",
        )
    out.print(t)
