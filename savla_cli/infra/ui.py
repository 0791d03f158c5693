"""Terminal output shared by stages and the CLI: one stderr console and a standard progress bar.

Results go to stdout (the CLI prints them); logs and progress bars go to stderr, so piping a
command's output never captures a bar. Neither console parses rich markup: messages interpolate
names, paths and flags a user typed, and text like `x[/bold]` must print as it is (colour comes
from `style=`, never from brackets in the text).
"""

from __future__ import annotations

import time

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True, markup=False)


def log(msg: str) -> None:
    console.print(msg, style="dim", highlight=False)


class _Progress(Progress):
    """A rich Progress that, when stderr is not a terminal (a log file, CI), also writes a plain
    line at every tenth of a task's total and at least once a minute: a bar is invisible there."""

    EVERY_S = 60.0

    def __init__(self, *columns, label: str = "", **kw):
        super().__init__(*columns, **kw)
        self._label, self._logged = label, {}

    def update(self, task_id, **kw) -> None:
        super().update(task_id, **kw)
        if not self.console.is_terminal:
            self._log_line(task_id)

    def advance(self, task_id, advance: float = 1) -> None:
        super().advance(task_id, advance)
        if not self.console.is_terminal:
            self._log_line(task_id)

    def _log_line(self, task_id) -> None:
        task = self._tasks[task_id]
        if not task.total:
            return
        tenth = int(10 * task.completed // task.total)
        now = time.monotonic()
        last_tenth, last_t = self._logged.get(task_id, (0, task.start_time or now))
        if tenth > last_tenth or now - last_t >= self.EVERY_S:
            self._logged[task_id] = (tenth, now)
            el = int(task.elapsed or 0)
            info = task.fields.get("info", "")
            log(
                f"{self._label or task.description} {task.completed:g}/{task.total:g}  {info}  "
                f"elapsed {el // 60}:{el % 60:02d}"
            )


def progress(label: str = "") -> Progress:
    """A bar with count, elapsed and remaining time and a free `info` field (loss, rate, ...);
    in a log file, a plain line every tenth of the way and every minute."""
    return _Progress(
        TextColumn(label or "{task.description}", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}", markup=False),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
        label=label,
    )
