"""CLI for `report`: the paper's tables and the success-vs-angle figure from eval artifacts."""

from __future__ import annotations

import json

from typing import Annotated, Optional

import typer

from savla_cli.cli.app import PIPELINE, DataDir, Force, Name, app, get_store, out, report


@app.command("report", rich_help_panel=PIPELINE)
def report_cmd(
    evals: Annotated[
        list[str],
        typer.Argument(
            help="eval artifacts (names, ids or prefixes); evals of one method "
            "(shards, other angles or init states) are merged by episode; two "
            "holding the same episode are refused.",
            show_default=False,
        ),
    ],
    screening: Annotated[
        Optional[list[str]],
        typer.Option(
            "--screening",
            help="A screening eval (name, id or prefix); repeat the flag for each, e.g. --screening s-1500 "
            "--screening s-3000: evals of several checkpoints of one head (eval --checkpoint) on init states "
            "(eval --init-states) apart from the reported ones. Per head the checkpoint with the highest screening "
            "success rate is chosen (ties: the later step); every reported eval of that head must run it on "
            "disjoint init states. Default: no screening.",
            show_default=False,
        ),
    ] = None,
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Paper-style tables (markdown + JSON) beside the paper's means, head seeds labelled and
    pooled, paired comparisons on matched episodes (every method against GR00T N1.5, SAVLA's
    ablations and oracles against SAVLA, SAVLA against the canonicalization wrapper: ratio,
    difference, exact McNemar p), and success-vs-angle figures (one curve per row; one per method,
    seeds pooled)."""
    from stages import report as stage

    store = get_store(data_dir)
    arts = [store.resolve(e, kind="eval", flag="EVAL") for e in evals]
    screens = [store.resolve(e, kind="eval", flag="--screening") for e in screening or []]
    art = stage.run(store, arts, screening=screens, name=name, force=force)
    for head_id, s in json.loads((art.path / "report.json").read_text()).get("screening", {}).items():
        cands = ", ".join(f"step {t['step']}: {t['successes']}/{t['n']}" for t in s["candidates"])
        out.print(f"screening: head {head_id[:12]} -> step {s['chosen_step']} ({cands}; {s['rule']})", highlight=False)
    out.print((art.path / "report.md").read_text(), highlight=False, markup=False)
    out.print(f"figure: {art.path / 'success_vs_angle.png'}")
    if (art.path / "success_vs_angle_pooled.png").is_file():
        out.print(f"figure, head seeds pooled: {art.path / 'success_vs_angle_pooled.png'}")
    report(art, store)
