"""The progress bar's plain-log fallback: a bar is invisible in a log file, so lines are written."""

from __future__ import annotations

from savla_cli.infra import ui


def test_progress_logs_every_tenth_when_not_a_terminal(capsys):
    with ui.progress("work") as bar:
        t = bar.add_task("t", total=40, info="")
        for i in range(40):
            bar.update(t, advance=1, info=f"loss {1 / (i + 1):.3f}")
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("work ") and "elapsed" in ln]
    assert [ln.split()[1] for ln in lines] == [f"{4 * k}/40" for k in range(1, 11)]
    assert "loss 0.025" in lines[-1]


def test_progress_without_total_writes_no_lines(capsys):
    with ui.progress("open") as bar:
        t = bar.add_task("t", total=None, info="")
        bar.advance(t, 3)
    assert not [ln for ln in capsys.readouterr().err.splitlines() if "elapsed" in ln]
