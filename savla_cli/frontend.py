"""The canonicalization front end that eval meets, in one place: theta_hat of an upright
third-person image, then the view the frozen backbone is fed, warp(x, H(theta_hat)).

`Policy` (test time) and `cache-features` (the consistent-training recipe and `--canon`) both
call `front_end`, so training rows and eval queries go through the same code. Knows nothing of
the simulator, the store or the backbone.
"""

from __future__ import annotations

import numpy as np

from savla_cli.canon.geometry import PlaneCamera, warp

# learned: the fitted canonicalizer; none: theta_hat = 0, no warp; oracle-angle: the true angle,
# image warped; oracle-view: the true angle, image NOT warped (it already is the canonical render)
CANON_MODES = ("learned", "none", "oracle-angle", "oracle-view")


def estimate_theta(mode: str, canonicalizer, image: np.ndarray, camera: PlaneCamera, theta_true: float) -> float:
    """theta_hat (radians) of one upright uint8 image (H, W, 3) seen by the canonical `camera`."""
    if mode == "learned":
        return float(canonicalizer.theta_hat(image, camera))
    if mode == "none":
        return 0.0
    return float(theta_true)


def canonical_image(mode: str, image: np.ndarray, theta_hat: float, camera: PlaneCamera) -> np.ndarray:
    """The view the backbone gets: warp(x, H(theta_hat)), or x itself for `none` / `oracle-view`."""
    if mode in ("none", "oracle-view"):
        return image
    return warp(image, camera.homography(theta_hat))


def front_end(image: np.ndarray, camera: PlaneCamera, *, mode: str, canonicalizer=None,
              theta_true: float = 0.0) -> tuple[np.ndarray, float]:
    """(backbone view (H, W, 3), theta_hat) of one upright image: estimate, then warp."""
    if mode not in CANON_MODES:
        raise ValueError(f"canon mode must be one of {CANON_MODES}, not {mode!r}")
    theta_hat = estimate_theta(mode, canonicalizer, image, camera, theta_true)
    return canonical_image(mode, image, theta_hat, camera), theta_hat
