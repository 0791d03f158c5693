"""Parsing of the small argument languages shared by stages (rotation sweeps, index ranges).

Rotation specs are in degrees: `-30:30:5` is start:stop:step with the stop included
(13 angles), `-45,-35,35,45` is a list, a single number is one angle. Angles must lie in
[-180, 180], be distinct after rounding to 1e-6 deg (`angle_key`), and number at most
`MAX_ANGLES`. Index specs are `0-9`, `0,3,5` or a mix; one range spans at most `MAX_RANGE`
indices (checked before the range is expanded).
"""

from __future__ import annotations

import math

from savla_cli.infra.errors import UserError

MAX_ANGLES = 361  # one per degree over [-180, 180]
MAX_RANGE = 10_000  # indices one range of an index spec may span
ANGLE_DECIMALS = 6  # angles closer than 1e-6 deg are the same angle


def angle_key(angle: float) -> str:
    """The text form of an angle that identifies it: rounded to 1e-6 deg, no trailing zeros
    ('30', '-2.5', '12.345678'); equal to `f"{angle:g}"` for angles of up to 6 significant digits."""
    text = f"{round(float(angle), ANGLE_DECIMALS) + 0.0:.{ANGLE_DECIMALS}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def _number(text: str, flag: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UserError(
            f"{flag}: '{spec}' is not a number list or start:stop:step range (e.g. -30:30:5 or -45,-35,35,45)"
        ) from None
    if not math.isfinite(value):
        raise UserError(f"{flag}: '{spec}' contains a non-finite number")
    return value


def parse_rotations(spec: str, flag: str = "--rotations") -> list[float]:
    """Angles in degrees from `start:stop:step` (inclusive) or a comma list; each in [-180, 180],
    no two within 1e-6 deg of each other, at most `MAX_ANGLES` of them."""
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
        if n > MAX_ANGLES:  # before building the list
            raise UserError(f"{flag}: '{spec}' gives {n} angles; at most {MAX_ANGLES} (use a larger step)")
        angles = [round(start + i * step, 10) for i in range(n)]
    else:
        angles = [_number(p.strip(), flag, spec) for p in spec.split(",")]
    return check_angles(angles, flag, spec)


def check_angles(angles: list[float], flag: str = "--rotations", spec: str | None = None) -> list[float]:
    """`angles` if each is in [-180, 180], no two are within 1e-6 deg and there are 1-MAX_ANGLES."""
    spec = spec if spec is not None else ",".join(f"{a:g}" for a in angles)
    if not angles:
        raise UserError(f"{flag}: no angles; give e.g. -30:30:5 or 0")
    if len(angles) > MAX_ANGLES:
        raise UserError(f"{flag}: '{spec}' lists {len(angles)} angles; at most {MAX_ANGLES}")
    out = [a for a in angles if not abs(a) <= 180]
    if out:
        raise UserError(f"{flag}: angle {out[0]:g} in '{spec}' is outside [-180, 180] degrees")
    seen: dict[str, float] = {}
    for a in angles:
        k = angle_key(a)
        if k in seen:
            raise UserError(
                f"{flag}: angle {a!r} in '{spec}' repeats {seen[k]!r} (angles closer than 1e-6 deg "
                f"are the same); give each angle once"
            )
        seen[k] = a
    return list(angles)


def parse_indices(
    spec: str,
    flag: str = "--tasks",
    upper: int | None = None,
    *,
    duplicates: bool = True,
    max_count: int | None = None,
    upper_text: str | None = None,
) -> list[int]:
    """Integer indices from `0-9`, `0,3,5` or a mix (`0-2,7`); sorted, unique.

    duplicates=False rejects an index given twice (instead of keeping it once); `max_count`
    bounds how many indices the spec may give. Each part is checked against `upper` (indices
    must be below it) before it is expanded, then a range spanning more than `MAX_RANGE`
    indices is rejected before it is expanded. `upper_text` says what bounds them in the
    out-of-range error (e.g. "libero_spatial has 10 tasks (0-9)")."""
    out: set[int] = set()
    if not spec.strip():
        raise UserError(f"{flag}: empty index list; give e.g. 0-9 or 0,3,5")
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1) if not part.startswith("-") else (part, "")
                lo_i, hi_i = int(lo), int(hi)
                if lo_i > hi_i:
                    raise UserError(f"{flag}: range '{part}' runs backwards")
                if upper is not None and hi_i >= upper:
                    _out_of_range(flag, spec, upper, upper_text)
                if hi_i - lo_i + 1 > MAX_RANGE:
                    raise UserError(f"{flag}: range '{part}' spans {hi_i - lo_i + 1} indices; at most {MAX_RANGE}")
                new = range(lo_i, hi_i + 1)
            else:
                new = range(int(part), int(part) + 1)
        except ValueError:
            raise UserError(f"{flag}: '{spec}' is not an index list like 0-9 or 0,3,5") from None
        if not duplicates:
            twice = next((i for i in new if i in out), None)
            if twice is not None:
                raise UserError(f"{flag}: index {twice} is given twice in '{spec}'; give each index once")
        out.update(new)
        if len(out) > MAX_RANGE:
            raise UserError(f"{flag}: '{spec}' gives more than {MAX_RANGE} indices")
    if any(i < 0 for i in out):
        raise UserError(f"{flag}: indices must be >= 0 in '{spec}'")
    if upper is not None and any(i >= upper for i in out):
        _out_of_range(flag, spec, upper, upper_text)
    if max_count is not None and len(out) > max_count:
        raise UserError(f"{flag}: '{spec}' gives {len(out)} indices; at most {max_count}")
    return sorted(out)


def _out_of_range(flag: str, spec: str, upper: int, upper_text: str | None):
    if upper_text is not None:
        raise UserError(f"{flag}: '{spec}' is out of range: {upper_text}")
    raise UserError(f"{flag}: index out of range in '{spec}' (valid: 0-{upper - 1})")
