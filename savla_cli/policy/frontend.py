"""The canonicalization front end that eval meets, in one place: theta_hat of an upright
third-person image, then the view the frozen backbone is fed, warp(x, H(theta_hat)).

`Policy` (test time) and `cache-features` (the consistent-training recipe and `--canon`) both
call `front_end`, so training rows and eval queries go through the same code; `front_end_batch`
is the same for B images in one canonicalizer pass. The canonicalizer runs where it was placed
(`canon.load(..., device=, dtype=)` or `Canonicalizer.set_device`); the warps run on the CPU, and
every result is numpy as before. Knows nothing of the simulator, the store or the backbone.
"""

from __future__ import annotations

import numpy as np

from savla_cli.canon.homography import PlaneCamera, warp

# learned: the fitted canonicalizer; none: theta_hat = 0, no warp; oracle-angle: the true angle,
# image warped; oracle-view: the true angle, image NOT warped (it already is the canonical render)
CANON_MODES = ("learned", "none", "oracle-angle", "oracle-view")
WARPING_MODES = ("learned", "oracle-angle")  # the modes whose view is a warp (with its wedge)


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


def front_end(
    image: np.ndarray, camera: PlaneCamera, *, mode: str, canonicalizer=None, theta_true: float = 0.0
) -> tuple[np.ndarray, float]:
    """(backbone view (H, W, 3), theta_hat) of one upright image: estimate, then warp."""
    if mode not in CANON_MODES:
        raise ValueError(f"canon mode must be one of {CANON_MODES}, not {mode!r}")
    theta_hat = estimate_theta(mode, canonicalizer, image, camera, theta_true)
    return canonical_image(mode, image, theta_hat, camera), theta_hat


def front_end_batch(
    images: np.ndarray, cameras, *, mode: str, canonicalizer=None, theta_true=0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(backbone views (B, H, W, 3) uint8, theta_hat (B,) float64) of B upright images: `front_end`
    per image, with the learned estimate in ONE batched canonicalizer pass. cameras: one
    PlaneCamera or B of them; theta_true: a scalar or (B,). A batch's estimates agree with
    `front_end`'s one-image ones to float rounding (a batched convolution may sum in another
    order), not necessarily bit for bit."""
    if mode not in CANON_MODES:
        raise ValueError(f"canon mode must be one of {CANON_MODES}, not {mode!r}")
    images = np.asarray(images)
    B = len(images)
    cams = list(cameras) if isinstance(cameras, (list, tuple)) else [cameras] * B
    if len(cams) != B:
        raise ValueError(f"{len(cams)} cameras for {B} images")
    if mode == "learned":
        theta = np.asarray(canonicalizer.theta_hat(images, cams), np.float64).reshape(B)
    elif mode == "none":
        theta = np.zeros(B)
    else:
        theta = np.broadcast_to(np.asarray(theta_true, np.float64), (B,)).copy()
    views = [canonical_image(mode, im, float(t), c) for im, t, c in zip(images, theta, cams)]
    return (np.stack(views) if views else images.copy()), theta


# ------------------------------------------------------------------ training vs. evaluation front end
# A head's training front end (what `eval` reads from its features' provenance):
#   raw:        the recorded frames (with or without rotation-augmentation copies), no canonicalizer
#   canonical:  every frame through canonicalizer X (cache-features --canon X, the paper's recipe)
#   consistent: re-renders through X (--recipe consistent), or warped by the true angle (X = None,
#               --consistent-angle true)
TRAIN_KINDS = ("raw", "canonical", "consistent")
# How an eval's front end relates to the head's: see `relation` and the table in stages/evaluate.py.
RELATIONS = ("matched", "ablation", "oracle", "wrapper", "mismatch")


def relation(
    train_kind: str, train_canon: str | None, head_kind: str, mode: str, eval_canon: str | None
) -> tuple[str, str]:
    """(relation, why) of an eval front end (`mode`, canonicalizer `eval_canon`) to the training
    front end of a head of `head_kind`; relation is one of RELATIONS, "mismatch" the one `eval`
    refuses unless asked. Pure: ids in, words out."""
    if train_kind not in TRAIN_KINDS:
        raise ValueError(f"train_kind must be one of {TRAIN_KINDS}, not {train_kind!r}")
    if mode not in CANON_MODES:
        raise ValueError(f"canon mode must be one of {CANON_MODES}, not {mode!r}")
    if train_kind == "raw":
        if mode == "none":
            return "matched", "raw views, as in training"
        if mode == "learned":
            return "wrapper", "the canonicalization wrapper around a head trained without one"
        return "oracle", "an oracle of the canonicalization wrapper"
    if mode == "none":
        if head_kind == "savla":
            return "ablation", "SAVLA without canonicalization (theta_hat = 0) on its own head"
        return "mismatch", "raw views to a baseline trained on canonical views"
    if mode == "learned":
        if train_canon is None:  # consistent training warped by the true angle
            return "wrapper", "the canonicalizer's theta_hat in place of the true angle of training"
        if eval_canon == train_canon:
            return "matched", "the canonicalizer of training"
        return "mismatch", "a canonicalizer other than the one the head was trained through"
    if mode == "oracle-angle" and train_kind == "consistent" and train_canon is None:
        return "matched", "warped by the true angle, as in training"
    return "oracle", "the true angle or view in place of the canonicalizer of training"
