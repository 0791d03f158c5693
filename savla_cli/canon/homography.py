"""Plane-induced homographies, image warps and reference points of the canonicalizer (Sec. IV-B/C).

CONVENTIONS (the one place they are stated for savla.canon; every function below obeys them):
- Images are UPRIGHT (row 0 is the top), (H, W, 3) uint8 RGB in numpy, (B, 3, H, W) in torch.
  Official LIBERO HDF5 images are bottom-up: flip rows (`img[::-1]`) before anything here.
- Pixels are (u, v) = (column, row) with pixel CENTRES AT INTEGER coordinates (OpenCV), so the
  principal point of a W x H image is ((W-1)/2, (H-1)/2), as in `savla_cli.sim`'s K. For torch's
  `grid_sample(align_corners=False)` a pixel u maps to x_n = (2u + 1) / W - 1 (`_to_grid`).
- Camera axes are OpenCV (x right, y down, z forward); R_wc is camera-to-world; world z is up.
- Rotation direction: a scene rotation theta (radians) turns the scene COUNTER-CLOCKWISE about +z
  seen from above, about the vertical axis through c_ws; the simulator implements it by orbiting
  the camera by -theta about that axis. x_theta is the image at scene rotation theta, x_0 canonical.
- H(theta) maps a canonical pixel to the pixel where the same support-plane point appears in
  x_theta (u_theta ~ H(theta) u_0). warp(x, H)(u) = x(H u) samples the source at H u (inverse
  sampling; cv2.warpPerspective with WARP_INVERSE_MAP). Hence warp(x_theta, H(theta)) ~ x_0 and
  warp(x_0, H(theta)^-1) = warp(x_0, H(-theta)) ~ x_theta, exactly on the plane.
This module is numpy/cv2/torch geometry only: it knows nothing of the simulator, models or store.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from savla_cli.geometry.rotations import rz

_EPS_W = 1e-9  # homogeneous w below this: the sampled point is behind the camera (masked out)


@dataclass(frozen=True)
class PlaneCamera:
    """The canonical (unrotated) pinhole camera and the horizontal support plane z = plane_z.

    K: (3, 3) intrinsics of the W x H upright image (integer pixel centres); R_wc: (3, 3)
    camera-to-world in OpenCV axes; position: (3,) camera centre; c_ws: (3,) rotation centre on
    the plane. All in world metres. Build from the sim with `from_geometry(env.camera_geometry())`
    taken at theta = 0: H(theta) is defined relative to the canonical camera, never an orbited one.
    """

    K: np.ndarray
    R_wc: np.ndarray
    position: np.ndarray
    plane_z: float
    c_ws: np.ndarray
    width: int
    height: int

    @classmethod
    def from_geometry(cls, g) -> PlaneCamera:
        """From anything with K, R_wc, position, plane_z, c_ws, width, height (the sim's CameraGeometry)."""
        return cls(
            K=np.asarray(g.K, float),
            R_wc=np.asarray(g.R_wc, float),
            position=np.asarray(g.position, float),
            plane_z=float(g.plane_z),
            c_ws=np.asarray(g.c_ws, float),
            width=int(g.width),
            height=int(g.height),
        )

    def to_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> PlaneCamera:
        return cls(
            K=np.asarray(d["K"], float),
            R_wc=np.asarray(d["R_wc"], float),
            position=np.asarray(d["position"], float),
            plane_z=float(d["plane_z"]),
            c_ws=np.asarray(d["c_ws"], float),
            width=int(d["width"]),
            height=int(d["height"]),
        )

    def resized(self, width: int, height: int | None = None) -> PlaneCamera:
        """The same camera for the image resized to width x height: u' = s (u + 1/2) - 1/2."""
        height = width if height is None else height
        sx, sy = width / self.width, height / self.height
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
        return PlaneCamera(S @ self.K, self.R_wc, self.position, self.plane_z, self.c_ws, int(width), int(height))

    # --- points -----------------------------------------------------------------------------
    def project(self, X) -> np.ndarray:
        """Pixels (..., 2) of world points (..., 3)."""
        x = (np.asarray(X, float) - self.position) @ self.R_wc @ self.K.T
        return x[..., :2] / x[..., 2:3]

    def back_project(self, uv) -> np.ndarray:
        """World points (..., 3) where the rays of pixels (..., 2) meet the plane; NaN above the horizon."""
        uv = np.asarray(uv, float)
        rays = np.concatenate([uv, np.ones_like(uv[..., :1])], -1) @ np.linalg.inv(self.K).T @ self.R_wc.T
        lam = (self.plane_z - self.position[2]) / rays[..., 2]
        lam = np.where(lam > 0, lam, np.nan)
        return self.position + lam[..., None] * rays

    def plane_in_camera(self) -> tuple[np.ndarray, float]:
        """(n, d), n . X = d > 0 for camera-frame points X on the plane, |n| = 1."""
        n = np.array([0.0, 0.0, 1.0]) @ self.R_wc
        d = float(n @ ((np.array([0.0, 0.0, self.plane_z]) - self.position) @ self.R_wc))
        return (n, d) if d > 0 else (-n, -d)

    # --- the homography of Eq. (homography) --------------------------------------------------
    def motion(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """(R_theta (..., 3, 3), t_theta (..., 3)): the camera-frame motion X' = R X + t that a scene
        rotation theta about the vertical axis through c_ws induces on canonical-camera points."""
        Rz = rz(theta)  # (..., 3, 3)
        R = self.R_wc.T @ Rz @ self.R_wc
        t = np.einsum("ij,...jk,k->...i", self.R_wc.T, Rz - np.eye(3), self.position - self.c_ws)
        return R, t

    def homography(self, theta) -> np.ndarray:
        """H(theta) = K (R_theta + t_theta n^T / d) K^-1, (..., 3, 3), at its natural scale (w > 0 on
        visible plane points); maps canonical pixels to pixels of x_theta."""
        R, t = self.motion(theta)
        n, d = self.plane_in_camera()
        return self.K @ (R + t[..., :, None] * n[None, :] / d) @ np.linalg.inv(self.K)

    def pixel_grid(self) -> np.ndarray:
        """(H, W, 2) integer pixel centres (u, v)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(float)
        return np.stack([u, v], -1)


# --- reference points (Eq. anchors) -----------------------------------------------------------


def patch_centres(
    image_size: tuple[int, int],
    input_size: int | tuple[int, int],
    patch_size: int,
    crop: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """Pixel centres (N, 2) of the backbone's ViT patches in the upright image, row-major (the
    order a ViT flattens its tokens in).

    image_size: (W, H) of the third-person image; crop: (u0, v0, w, h), the box of the image (in
    pixel edges, default the whole image) that the backbone resizes to input_size (S or (Sw, Sh))
    and cuts into patch_size-pixel patches.
    """
    W, H = image_size
    Sw, Sh = (input_size, input_size) if isinstance(input_size, int) else input_size
    u0, v0, cw, ch = crop if crop is not None else (0.0, 0.0, float(W), float(H))
    nx, ny = Sw // patch_size, Sh // patch_size
    cx = np.arange(nx) * patch_size + patch_size / 2  # patch centres in input-pixel *edge* units
    cy = np.arange(ny) * patch_size + patch_size / 2
    u = u0 + cx * (cw / Sw) - 0.5  # edge units -> integer-centre pixels of the image
    v = v0 + cy * (ch / Sh) - 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], -1)


def reference_points(camera: PlaneCamera, centres_uv) -> np.ndarray:
    """xi^0 (N, 3): patch centres back-projected onto the plane, in world axes relative to c_ws
    (z = 0). A centre above the horizon has no plane point: it gets the zero vector (no anchor)."""
    X = camera.back_project(centres_uv) - camera.c_ws
    return np.nan_to_num(X, nan=0.0)


def rotate_reference_points(xi0, theta_hat) -> np.ndarray:
    """xi_i(theta_hat) = R_z(theta_hat) xi_i^0: (N, 3), theta_hat (...) -> (..., N, 3)."""
    R = rz(np.asarray(theta_hat, float))
    return np.einsum("...ij,nj->...ni", R, np.asarray(xi0, float))


# --- warps -------------------------------------------------------------------------------------


def warp(x: np.ndarray, H: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """warp(x, H)(u) = x(H u) for one (h, w, C) image (bilinear, zeros outside and where H u is
    behind the camera). size: (W, H) of the output, default the input's; H maps output pixels to
    input pixels."""
    import cv2

    h, w = x.shape[:2]
    W, Hh = size or (w, h)
    out = cv2.warpPerspective(
        x,
        np.asarray(H, float),
        (W, Hh),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    v, u = np.mgrid[0:Hh, 0:W]
    behind = (H[2, 0] * u + H[2, 1] * v + H[2, 2]) <= _EPS_W
    if behind.any():
        out[behind] = 0
    return out


def _to_grid(H, height: int, width: int, src_height: int, src_width: int):
    """grid_sample grid (B, h, w, 2) that samples the source at H u for every output pixel u."""
    import torch

    v, u = torch.meshgrid(
        torch.arange(height, dtype=H.dtype, device=H.device),
        torch.arange(width, dtype=H.dtype, device=H.device),
        indexing="ij",
    )
    uv1 = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)  # (h*w, 3)
    src = uv1 @ H.transpose(-1, -2)  # (B, h*w, 3)
    w = src[..., 2:3]
    ok = w > _EPS_W
    xy = src[..., :2] / torch.where(ok, w, torch.ones_like(w))
    gx = (2 * xy[..., 0] + 1) / src_width - 1  # integer pixel centres -> align_corners=False
    gy = (2 * xy[..., 1] + 1) / src_height - 1
    g = torch.stack([gx, gy], -1)
    g = torch.where(ok, g, torch.full_like(g, 4.0))  # behind the camera: sample outside (zeros)
    return g.reshape(H.shape[0], height, width, 2)


def warp_torch(x, H, size: tuple[int, int] | None = None):
    """Batched warp(x, H)(u) = x(H u): x (B, C, h, w) float, H (B, 3, 3) -> (B, C, H', W')."""
    import torch.nn.functional as F

    B, _, h, w = x.shape
    W, Hh = size or (w, h)
    grid = _to_grid(H.to(x.dtype), Hh, W, h, w)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def plane_disk_mask(camera: PlaneCamera, radius: float) -> np.ndarray:
    """(H, W) bool: pixels whose plane point lies within `radius` of c_ws. The disk maps onto
    itself under every scene rotation, so where it is in view its content never leaves the image."""
    X = camera.back_project(camera.pixel_grid())
    r = np.linalg.norm((X - camera.c_ws)[..., :2], axis=-1)
    return np.nan_to_num(r, nan=np.inf) <= radius


def max_disk_radius(camera: PlaneCamera, margin_px: float = 1.0) -> float:
    """The largest radius about c_ws whose plane disk is entirely in view (all rotations stay visible)."""
    phi = np.linspace(0, 2 * math.pi, 360, endpoint=False)
    lo, hi = 0.0, 5.0
    for _ in range(40):
        r = 0.5 * (lo + hi)
        X = camera.c_ws + r * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1)
        z = ((X - camera.position) @ camera.R_wc)[:, 2]
        uv = camera.project(X)
        inside = (
            (z > 0).all()
            and (uv >= margin_px - 0.5).all()
            and (uv[:, 0] <= camera.width - 0.5 - margin_px).all()
            and (uv[:, 1] <= camera.height - 0.5 - margin_px).all()
        )
        lo, hi = (r, hi) if inside else (lo, r)
    return lo
