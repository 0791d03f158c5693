"""CLI for `report`: the paper's tables and the success-vs-angle figure from eval artifacts."""

from __future__ import annotations

from typing import Annotated

import typer

from savla_cli.cli.app import PIPELINE, DataDir, Force, Name, app, get_store, out, report


@app.command("report", rich_help_panel=PIPELINE)
def report_cmd(
    evals: Annotated[list[str], typer.Argument(help="eval artifacts (names, ids or prefixes); shards of one "
                                               "evaluation are merged.", show_default=False)],
    data_dir: DataDir = None, name: Name = None, force: Force = False,
) -> None:
    """Paper-style tables (markdown + JSON) and one success-vs-angle curve per evaluation."""
    from stages import report as stage

    store = get_store(data_dir)
    arts = [store.resolve(e, kind="eval", flag="EVAL") for e in evals]
    art = stage.run(store, arts, name=name, force=force)
    out.print((art.path / "report.md").read_text(), highlight=False, markup=False)
    out.print(f"figure: {art.path / 'success_vs_angle.png'}")
    report(art, store)
