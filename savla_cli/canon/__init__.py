"""The canonicalizer (Sec. IV-B/C): plane homographies, reference points, the 0.09 M scorer.

Geometry and its conventions live in `geometry`; the scorer, training and inference in `scorer`.
Knows nothing of the simulator, the store or the CLI.
"""

from savla_cli.canon.geometry import (
    PlaneCamera, patch_centres, reference_points, rotate_reference_points, warp, warp_torch,
)
from savla_cli.canon.scorer import CanonConfig, Canonicalizer, circular_mean, count_params, load

__all__ = ["PlaneCamera", "patch_centres", "reference_points", "rotate_reference_points", "warp", "warp_torch",
           "CanonConfig", "Canonicalizer", "circular_mean", "count_params", "load"]
