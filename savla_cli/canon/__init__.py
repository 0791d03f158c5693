"""The canonicalizer (Sec. IV-B/C): plane homographies, reference points, the 0.09 M scorer.

Geometry and its conventions live in `homography`; the scorer, training and inference in `scorer`.
Knows nothing of the simulator, the store or the CLI (`require_canonicalizer` only reads an
artifact's kind and folder).
"""

from savla_cli.canon.homography import (
    PlaneCamera,
    patch_centres,
    reference_points,
    rotate_reference_points,
    warp,
    warp_torch,
)
from savla_cli.canon.scorer import CanonConfig, Canonicalizer, circular_mean, count_params, load

KIND = "canon"  # the kind of a fit-canon artifact
META = "canon.json"  # what `scorer.save` writes next to the weights


def is_canonicalizer(art) -> bool:
    """Whether a store artifact is a canonicalizer: a "canon" artifact whose folder has canon.json."""
    return art.kind == KIND and (art.path / META).is_file()


def require_canonicalizer(art, flag: str = "--canon"):
    """`art` if it is a canonicalizer, else the one-line UserError naming `flag`: the one check of
    "is this a canonicalizer" for every command and stage that takes one."""
    from savla_cli.infra.errors import UserError

    if not is_canonicalizer(art):
        why = f"a {art.kind} artifact" if art.kind != KIND else f"no {META}"
        raise UserError(f"{flag}: {art.stage}/{art.id[:12]} is not a canonicalizer ({why}); give a fit-canon artifact")
    return art


__all__ = [
    "PlaneCamera",
    "patch_centres",
    "reference_points",
    "rotate_reference_points",
    "warp",
    "warp_torch",
    "CanonConfig",
    "Canonicalizer",
    "circular_mean",
    "count_params",
    "load",
    "KIND",
    "META",
    "is_canonicalizer",
    "require_canonicalizer",
]
