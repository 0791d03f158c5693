"""CLI for `probe`: the open-loop robustness probe of a head on held-out rotated renders."""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.table import Table

from savla_cli.cli.app import PIPELINE, DataDir, Force, Name, app, get_store, out, report
from savla_cli.cli.evaluate import CanonRef


def print_probe_table(probe: dict, title: str) -> None:
    t = Table(title=title, title_justify="left")
    for c in ("angle (deg)", "n", "translation err", "zero predictor", "rotation err", "gripper err",
              "direction err (deg)", "|theta_hat - theta| (deg)"):  # fmt: skip
        t.add_column(c, justify="right")

    def cell(v, fmt="{:.4f}"):
        return "-" if v is None else fmt.format(v)

    rows = [(a, b) for a, b in sorted(probe["by_angle"].items(), key=lambda kv: float(kv[0]))]
    rows += [(f"all but 0 ({k})", b) for k, b in (("nonzero", probe["rotated"]),)]
    for a, b in rows:
        t.add_row(a, str(b["n"]), cell(b["err_xyz"]), cell(b["zero_xyz"]), cell(b["err_rot"]), cell(b["err_grip"]),
                  cell(b["dir_err_deg"], "{:.1f}"), cell(b["theta_err_deg"], "{:.2f}"))  # fmt: skip
    out.print(t)


@app.command("probe", rich_help_panel=PIPELINE)
def probe(
    head: Annotated[
        str, typer.Option("--head", help="fit-head artifact (name, id or prefix) to probe.", show_default=False)
    ],
    rerendered: Annotated[
        str,
        typer.Option(
            "--rerendered",
            help="rerender artifact of demos the head never trained on, at swept angles with 0 among them "
            "(e.g. savla collect --seed 1 --demos-per-task 2, then savla rerender --rotations -30:30:5 "
            "--frame-stride 8). Its 0-degree renders are the true canonical views of the oracles.",
            show_default=False,
        ),
    ],
    canon_mode: Annotated[
        str,
        typer.Option(
            "--canon-mode",
            help="The front end, as eval's: learned (the fitted canonicalizer), none (raw view, theta_hat = 0), "
            "oracle-angle (the true angle, view warped), oracle-view (the true canonical render).",
        ),
    ] = "learned",
    canon: CanonRef = None,
    treatment: Annotated[
        str,
        typer.Option(
            "--treatment",
            help="What is done about the warp's zero-filled wedge (beyond the paper; needs --canon-mode learned "
            "or oracle-angle): none (the paper), mask-wedge (tokens whose patch is under half covered are masked "
            "in the head's cross-attention), fill-replicate, fill-telea (filled from the image itself), "
            "fill-true (ORACLE: filled from the true canonical render, parallax kept), wedge-only (ORACLE: the "
            "true canonical render with the same wedge zeroed).",
        ),
    ] = "none",
    checkpoint: Annotated[
        Optional[int],
        typer.Option(
            "--checkpoint",
            help="Probe the head's checkpoint at this step (fit-head --checkpoints). Default: its final weights.",
            show_default=False,
        ),
    ] = None,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the flow noise (one per frame, paired across angles).")
    ] = 0,
    allow_frontend_mismatch: Annotated[
        bool,
        typer.Option(
            "--allow-frontend-mismatch",
            help="Run a front end the head was not trained for (as eval's flag). Default: refuse.",
        ),
    ] = False,
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Open-loop robustness probe: sampled action chunks on held-out rotated renders against the
    demos' own rotated actions, per angle (minutes; no physics)."""
    from savla_cli.canon import require_canonicalizer
    from stages import probe as stage

    opts = stage.Options(
        canon_mode=canon_mode,
        treatment=treatment,
        checkpoint=checkpoint,
        seed=seed,
        allow_frontend_mismatch=allow_frontend_mismatch,
    )
    store = get_store(data_dir)
    head_art = store.resolve(head, kind="head", flag="--head")
    rr_art = store.resolve(rerendered, kind="rerender", flag="--rerendered")
    canon_art = require_canonicalizer(store.resolve(canon, flag="--canon")) if canon else None
    art = stage.run(store, head_art, rr_art, opts, canon=canon_art, name=name, force=force)
    import json

    p = json.loads((art.path / "probe.json").read_text())
    m = art.metrics
    out.print(f"front end: {p['frontend']['eval']['text']} ({p['frontend']['relation']})", highlight=False)
    print_probe_table(p, f"probe of {head_art.id[:12]}, canon {canon_mode}, treatment {treatment}")
    if m.get("queries_per_s"):
        out.print(f"{m['queries']} queries, {m['queries_per_s']:.1f} per second this run")
    out.print(f"plot: {art.path / 'probe.png'}")
    report(art, store)
