"""Parsing of the small argument languages shared by stages (rotation sweeps, index ranges).

Rotation specs are in degrees: `-30:30:5` is start:stop:step with the stop included
(13 angles), `-45,-35,35,45` is a list, a single number is one angle.
"""

from __future__ import annotations

import math

from savla_cli.errors import UserError


def _number(text: str, flag: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"{flag}: '{spec}' is not a number list or start:stop:step range "
                        f"(e.g. -30:30:5 or -45,-35,35,45)") from None
    if not math.isfinite(value):
        raise UserError(f"{flag}: '{spec}' contains a non-finite number")
    return value


def parse_rotations(spec: str, flag: str = "--rotations") -> list[float]:
    """Angles in degrees from `start:stop:step` (inclusive) or a comma list."""
    spec = spec.strip()
    if not spec:
        raise UserError(f"{flag}: empty rotation spec; give e.g. -30:30:5 or 0")
    if ":" in spec:
        parts = spec.split(":")
        if len(parts) != 3:
            raise UserError(f"{flag}: '{spec}' must be start:stop:step (degrees), e.g. -30:30:5")
        start, stop, step = (_number(p, flag, spec) for p in parts)
        if step <= 0:
            raise UserError(f"{flag}: step must be positive in '{spec}'")
        if start > stop:
            raise UserError(f"{flag}: start {start:g} is above stop {stop:g} in '{spec}'")
        n = int(math.floor((stop - start) / step + 1e-9)) + 1
        return [round(start + i * step, 10) for i in range(n)]
    return [_number(p.strip(), flag, spec) for p in spec.split(",")]


def parse_indices(spec: str, flag: str = "--tasks", upper: int | None = None) -> list[int]:
    """Integer indices from `0-9`, `0,3,5` or a mix (`0-2,7`); sorted, unique."""
    out: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1) if not part.startswith("-") else (part, "")
                lo_i, hi_i = int(lo), int(hi)
                if lo_i > hi_i:
                    raise UserError(f"{flag}: range '{part}' runs backwards")
                out.update(range(lo_i, hi_i + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise UserError(f"{flag}: '{spec}' is not an index list like 0-9 or 0,3,5") from None
    if any(i < 0 for i in out):
        raise UserError(f"{flag}: indices must be >= 0 in '{spec}'")
    if upper is not None and any(i >= upper for i in out):
        raise UserError(f"{flag}: index out of range in '{spec}' (valid: 0-{upper - 1})")
    return sorted(out)
