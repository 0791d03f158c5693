"""Which way up a frame's rows run, handled in one place: upright (row 0 the top: every image savla
computes with), bottom-up (LIBERO's HDF5 files and raw MuJoCo renders) and a LeRobot dataset's
(docs/facts.md, "LeRobot LIBERO datasets"). Below both `formats.demos` and `sim.env`, which read
and render frames.
"""

from __future__ import annotations

import numpy as np

from savla_cli.infra.errors import UserError


# How a LeRobot dataset's frames are oriented (docs/facts.md, "LeRobot LIBERO datasets"); the first is
# the convention of the public LIBERO datasets, the others are for datasets converted otherwise.
LEROBOT_ORIENTATIONS = ("rotated-180", "bottom-up", "upright")


def upright(frames: np.ndarray) -> np.ndarray:
    """Upright image(s) (row 0 = top) from bottom-up rows, the order of LIBERO's HDF5 files and of
    raw MuJoCo renders: (..., H, W, 3) with the rows flipped (a view). The one reader-side flip."""
    return frames[..., ::-1, :, :]


def bottom_up(frames: np.ndarray) -> np.ndarray:
    """Upright image(s) (..., H, W, 3) in the bottom-up row order LIBERO stores (a view): the one
    writer-side flip, for files in the LIBERO layout (`collect`, `rerender`)."""
    return frames[..., ::-1, :, :]


def lerobot_to_bottom_up(frames: np.ndarray, orientation: str = "rotated-180") -> np.ndarray:
    """LeRobot dataset frames (..., H, W, 3) in the bottom-up row order LIBERO's files store (a
    view): the one place a LeRobot frame's orientation is handled. The public LeRobot LIBERO
    datasets store each frame rotated 180 degrees from the raw render (rows and columns reversed),
    so their frames are upright but mirrored left-right (docs/facts.md, "LeRobot LIBERO datasets")."""
    if orientation == "rotated-180":
        return frames[..., ::-1, ::-1, :]
    if orientation == "bottom-up":
        return frames
    if orientation == "upright":
        return bottom_up(frames)
    raise UserError(f"--orientation: unknown '{orientation}'; choose one of {', '.join(LEROBOT_ORIENTATIONS)}")
