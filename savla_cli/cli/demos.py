"""CLI for the demonstration stages that need no simulator: `import-demos` and `subset`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from savla_cli.cli.app import PIPELINE, DataDir, Force, Name, app, get_store, out, report


@app.command("import-demos", rich_help_panel=PIPELINE)
def import_demos(
    paths: Annotated[list[Path], typer.Argument(
        help="LIBERO demonstration files in the official HDF5 layout, one per task (*_demo.hdf5).",
        show_default=False)],
    data_dir: DataDir = None, name: Name = None, force: Force = False,
) -> None:
    """Register official-layout LIBERO demonstration files as a demos artifact (validated first)."""
    from stages import import_demos as stage

    store = get_store(data_dir)
    art = stage.run(store, paths, name=name, force=force)
    m = art.metrics
    out.print(f"imported {m['tasks']} task file(s), {m['demos']} demos, {m['frames']} frames")
    report(art, store)


@app.command("subset", rich_help_panel=PIPELINE)
def subset(
    demos: Annotated[str, typer.Option("--demos", help="Demos artifact (name, id or id prefix) to take the subset of.",
                                       show_default=False)],
    fraction: Annotated[float, typer.Option("--fraction", help="Fraction of each task's demos to keep, in (0, 1]; "
                                            "round(F*n), at least 1 per task. The paper uses 0.1 and 0.25.",
                                            show_default=False)],
    seed: Annotated[int, typer.Option("--seed", help="Seed of the per-task demo order; subsets at one seed are nested.")] = 0,
    data_dir: DataDir = None, name: Name = None, force: Force = False,
) -> None:
    """Make a data-efficiency subset: the same demos for every method, nested across fractions."""
    from stages import subset as stage

    store = get_store(data_dir)
    parent = store.resolve(demos, kind="demos", flag="--demos")
    art = stage.run(store, parent, fraction=fraction, seed=seed, name=name, force=force)
    m = art.metrics
    out.print(f"kept {m['demos']} of {m['parent_demos']} demos over {m['tasks']} task(s)")
    report(art, store)
