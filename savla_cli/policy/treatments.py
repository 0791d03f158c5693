"""What the warp leaves out, and what a policy does about it: the diagnostic and candidate token
treatments of the warp-failure study (beyond the paper, which feeds the zero-filled warp as is).

warp(x, H(theta_hat)) samples the rotated render outside its frame for part of the canonical view:
a zero-filled wedge (13-22 % of the pixels at 15-30 degrees on LIBERO-Spatial). `coverage` is the
fraction of each output pixel the warp filled from inside the source image, and `token_coverage`
that fraction averaged over each third-person token's patch. The treatments:

    none            the view as the warp made it (the paper)
    mask-wedge      tokens whose patch is less than half covered are masked out of the head's
                    cross-attention (the backbone still sees the black pixels)
    fill-replicate  the wedge filled by the warp's replicate border (edge pixels stretched)
    fill-telea      the wedge filled by OpenCV's Telea inpainting from the covered pixels
    fill-true       ORACLE: the wedge filled from the true canonical render (parallax kept,
                    content the rotated camera did not see restored): bounds what a fill can gain
    wedge-only      ORACLE: the true canonical render with the same wedge zeroed (no parallax,
                    only the wedge)

Pure numpy and OpenCV: knows nothing of the simulator, the store or the models.
"""

from __future__ import annotations

import numpy as np

from savla_cli.canon.homography import PlaneCamera, warp

TREATMENTS = ("none", "mask-wedge", "fill-replicate", "fill-telea", "fill-true", "wedge-only")
ORACLE_TREATMENTS = ("fill-true", "wedge-only")  # need the true canonical render
MASK_BELOW = 0.5  # mask-wedge: a token whose patch is covered less than this is masked


def coverage(camera: PlaneCamera, theta_hat: float) -> np.ndarray:
    """(H, W) float32 in [0, 1]: how much of each pixel of warp(x, H(theta_hat)) came from inside x,
    with the warp's own bilinear weights (1 inside, 0 in the wedge, fractions along its edge)."""
    ones = np.ones((camera.height, camera.width), np.float32)
    return warp(ones, camera.homography(theta_hat))


def token_coverage(valid: np.ndarray, patch_centers: np.ndarray, patch_size: np.ndarray) -> np.ndarray:
    """(N_3p,) the mean of `valid` over each token's patch (centre (u, v) and extent (w, h) in
    pixels of the image, integer pixel centres): an integral image, one box sum per token."""
    H, W = valid.shape
    ii = np.zeros((H + 1, W + 1), np.float64)
    ii[1:, 1:] = np.cumsum(np.cumsum(valid, 0), 1)
    half = np.asarray(patch_size, float) / 2.0
    u0 = np.clip(np.round(patch_centers[:, 0] + 0.5 - half[0]).astype(int), 0, W)
    u1 = np.clip(np.round(patch_centers[:, 0] + 0.5 + half[0]).astype(int), 0, W)
    v0 = np.clip(np.round(patch_centers[:, 1] + 0.5 - half[1]).astype(int), 0, H)
    v1 = np.clip(np.round(patch_centers[:, 1] + 0.5 + half[1]).astype(int), 0, H)
    area = np.maximum((u1 - u0) * (v1 - v0), 1)
    return (ii[v1, u1] - ii[v0, u1] - ii[v1, u0] + ii[v0, u0]) / area


def treat_view(
    treatment: str,
    view: np.ndarray,
    valid: np.ndarray,
    *,
    image: np.ndarray | None = None,
    camera: PlaneCamera | None = None,
    theta_hat: float = 0.0,
    true_view: np.ndarray | None = None,
) -> np.ndarray:
    """The backbone's view under `treatment`: `view` is warp(image, H(theta_hat)) with zeros
    outside, `valid` its `coverage`; fill-replicate warps `image` again with a replicate border,
    the oracles need `true_view` (the canonical render of the same scene), uint8 (H, W, 3) out."""
    if treatment not in TREATMENTS:
        raise ValueError(f"treatment must be one of {TREATMENTS}, not {treatment!r}")
    if treatment in ("none", "mask-wedge"):
        return view
    if treatment in ORACLE_TREATMENTS and true_view is None:
        raise ValueError(f"treatment {treatment} needs the true canonical render")
    w = valid[..., None].astype(np.float32)
    if treatment == "fill-true":  # the warp's bilinear edge weights blend into the true render
        out = view.astype(np.float32) + (1.0 - w) * true_view.astype(np.float32)
    elif treatment == "wedge-only":
        out = true_view.astype(np.float32) * w
    elif treatment == "fill-replicate":
        import cv2

        if image is None or camera is None:
            raise ValueError("fill-replicate needs the source image and its camera")
        M = np.asarray(camera.homography(theta_hat), float)
        out = cv2.warpPerspective(
            image, M, (view.shape[1], view.shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        ).astype(np.float32)  # fmt: skip
    else:  # fill-telea
        import cv2

        hole = (valid < 0.5).astype(np.uint8)
        out = cv2.inpaint(np.ascontiguousarray(view), hole, 3, cv2.INPAINT_TELEA).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def token_keep(treatment: str, token_cov: np.ndarray) -> np.ndarray | None:
    """(N_3p,) bool: the third-person tokens the head may attend to (None: all of them)."""
    if treatment != "mask-wedge":
        return None
    return token_cov >= MASK_BELOW
