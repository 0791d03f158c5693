"""The typer app behind `savla`, and the options every stage shares.

CLI functions only parse flags, call a stage in `stages/` and print; they hold no logic.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.text import Text

from savla_cli.infra import ui
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, Store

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

out = Console(markup=False)  # results; no markup parsed (savla_cli/infra/ui.py)
err = ui.console  # logs and progress

PIPELINE = "Pipeline stages (in order)"
STORE = "Artifact store"

DataDir = Annotated[
    Optional[Path],
    typer.Option(
        "--data-dir",
        envvar="SAVLA_DATA",
        show_default=False,
        help="Folder of the artifact store. Default: ./data (or $SAVLA_DATA).",
    ),
]
Name = Annotated[
    Optional[str],
    typer.Option(
        "--name",
        show_default=False,
        help="Also record the result under this name (data/refs/NAME), usable wherever an artifact is asked for.",
    ),
]
Force = Annotated[
    bool, typer.Option("--force", help="Recompute even if an identical artifact is already in the store.")
]


def warn(msg: str) -> None:
    """One warning line on stderr (never wrapped: a log reader sees one line per warning)."""
    err.print(Text.assemble(("warning:", "yellow"), f" {msg}"), highlight=False, soft_wrap=True)


def get_store(data_dir: Path | None) -> Store:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # no model hub is reachable; never wait on one
    return Store(data_dir, log=ui.log, warn=warn)


def report(art: Artifact, store: Store) -> None:
    """The line a stage prints when it is done: what it made, where, and whether it was cached."""
    names = store.names_of(art.id)
    tag = ("cache hit", "yellow") if art.cached else ("built", "green")
    named = f"  name: {', '.join(names)}" if names else ""
    out.print(Text.assemble(f"{art.stage} {art.id}  ", tag, f"{named}\n  {art.path}"), highlight=False)


# ---------------------------------------------------------------- flag checks (before any work)

MAX_SEED = 2**63 - 1  # numpy takes any seed >= 0, torch.manual_seed up to 2**64 - 1
MAX_THREADS = 256


def check_int(value: int | None, flag: str, lo: int, hi: int | None = None, hint: str = "") -> int | None:
    """`value` if lo <= value <= hi (None passes); else the one-line error naming `flag`."""
    if value is None:
        return None
    if value < lo or (hi is not None and value > hi):
        want = f"{lo}-{hi}" if hi is not None else f"at least {lo}"
        raise UserError(f"{flag}: {value} must be {want}{f' ({hint})' if hint else ''}")
    return value


def check_float(
    value: float | None,
    flag: str,
    lo: float,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    hint: str = "",
) -> float | None:
    """`value` if finite and in the interval from lo to hi (open ends as given); None passes."""
    if value is None:
        return None
    ok = math.isfinite(value) and (value > lo if lo_open else value >= lo)
    if hi is not None:
        ok = ok and (value < hi if hi_open else value <= hi)
    if not ok:
        if hi is None:
            want = f"{'above' if lo_open else 'at least'} {lo:g}"
        else:
            want = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise UserError(f"{flag}: {value:g} must be a finite number {want}{f' ({hint})' if hint else ''}")
    return value


def check_seed(value: int, flag: str = "--seed") -> int:
    return check_int(value, flag, 0, MAX_SEED)


def check_threads(value: int | None, flag: str = "--threads") -> int | None:
    return check_int(value, flag, 1, MAX_THREADS, "torch threads")
