"""Terminal output shared by stages and the CLI: one stderr console and a standard progress bar.

Results go to stdout (the CLI prints them); logs and progress bars go to stderr, so piping a
command's output never captures a bar.
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)

console = Console(stderr=True)


def log(msg: str) -> None:
    console.print(f"[dim]{msg}[/dim]", highlight=False)


def progress(label: str = "") -> Progress:
    """A bar with count, elapsed and remaining time and a free `info` field (loss, rate, ...)."""
    return Progress(TextColumn(label or "{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TextColumn("eta"),
                    TimeRemainingColumn(), console=console, transient=False)
