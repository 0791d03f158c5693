"""Where wall time goes: named phases timed with `time.perf_counter` (two clock reads per block,
cheap enough to stay on), and their totals and shares over many runs (eval's episodes).
It knows nothing of what the phases are: callers name them.
"""

from __future__ import annotations

import contextlib
import time

OTHER = "other"  # the time no named phase covers


class PhaseTimer:
    """Seconds per phase, summed over every `with timer("name"):` block since the timer was made.
    Blocks must not nest (each second is counted once)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._start = time.perf_counter()

    @contextlib.contextmanager
    def __call__(self, phase: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] = self.seconds.get(phase, 0.0) + time.perf_counter() - t0

    def split(self, phases: tuple[str, ...] = ()) -> dict[str, float]:
        """Seconds of each phase (those in `phases` first, 0 when never entered), then OTHER: the
        wall time since the timer was made that no phase covers. Rounded to microseconds."""
        total = time.perf_counter() - self._start
        out = {p: self.seconds.get(p, 0.0) for p in (*phases, *sorted(set(self.seconds) - set(phases)))}
        out[OTHER] = max(0.0, total - sum(out.values()))
        return {p: round(s, 6) for p, s in out.items()}


def untimed(phase: str) -> contextlib.nullcontext:
    """A stand-in for a PhaseTimer that times nothing."""
    return contextlib.nullcontext()


def breakdown(splits: list[dict[str, float] | None]) -> dict | None:
    """Totals over `splits` (PhaseTimer.split of each run; None for a run that has none): {"runs",
    "total_s", "seconds": per phase, "fraction": per phase, summing to 1}; None without any split."""
    splits = [s for s in splits if s]
    if not splits:
        return None
    seconds: dict[str, float] = {}
    for s in splits:
        for p, v in s.items():
            seconds[p] = seconds.get(p, 0.0) + float(v)
    total = sum(seconds.values())
    return {
        "runs": len(splits),
        "total_s": round(total, 3),
        "seconds": {p: round(v, 3) for p, v in seconds.items()},
        "fraction": {p: v / total if total > 0 else 0.0 for p, v in seconds.items()},
    }
