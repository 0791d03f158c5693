"""The typer app behind `savla`, and the options every stage shares.

CLI functions only parse flags, call a stage in `stages/` and print; they hold no logic.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from savla_cli import ui
from savla_cli.store import Artifact, Store

app = typer.Typer(
    name="savla",
    help="Symmetry-aware VLA policies (SAVLA): staged training and evaluation on LIBERO.\n\n"
         "Stages pass artifacts through a content-hashed store (./data, --data-dir or SAVLA_DATA). "
         "A rerun with the same inputs and parameters is a cache hit.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
    context_settings={"help_option_names": ["-h", "--help"]},
)

out = Console()  # results
err = ui.console  # logs and progress

PIPELINE = "Pipeline stages (in order)"
STORE = "Artifact store"

DataDir = Annotated[Optional[Path], typer.Option(
    "--data-dir", envvar="SAVLA_DATA", show_default=False,
    help="Folder of the artifact store. Default: ./data (or $SAVLA_DATA).")]
Name = Annotated[Optional[str], typer.Option(
    "--name", show_default=False,
    help="Also record the result under this name (data/refs/NAME), usable wherever an artifact is asked for.")]
Force = Annotated[bool, typer.Option(
    "--force", help="Recompute even if an identical artifact is already in the store.")]


def get_store(data_dir: Path | None) -> Store:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # no model hub is reachable; never wait on one
    return Store(data_dir, log=ui.log)


def report(art: Artifact, store: Store) -> None:
    """The line a stage prints when it is done: what it made, where, and whether it was cached."""
    names = store.names_of(art.id)
    tag = "[yellow]cache hit[/yellow]" if art.cached else "[green]built[/green]"
    named = f"  name: {', '.join(names)}" if names else ""
    out.print(f"{art.stage} {art.id}  {tag}{named}\n  {art.path}", highlight=False)
