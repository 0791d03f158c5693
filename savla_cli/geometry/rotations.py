"""3-D rotations, pure numpy, and the conventions the whole project follows for them.

Convention, stated once for the whole project: a vector has a trailing axis of 3, and a rotation
matrix R acts on vectors as `v @ R.T` (i.e. v' = R v for a column vector). Quaternions follow
robosuite: x-y-z-w, scalar last. Axis-angle vectors are rotation vector omega = theta * axis.
All functions take numpy arrays, work in float64, batch over leading axes and broadcast R.
This module knows nothing of torch models, the simulator or the store.
"""

from __future__ import annotations

import numpy as np

# Below this angle (rad) the Taylor series are used: their truncation error is < 1e-16 there.
_SMALL = 1e-4


def _f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _rotate(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v' = R v on the trailing axis (the `v @ R.T` convention), broadcasting batch axes."""
    return np.einsum("...ij,...j->...i", R, v)


def rz(theta) -> np.ndarray:
    """Rotation about +z (gravity axis) by `theta` radians, counter-clockwise seen from above."""
    theta = _f64(theta)
    c, s = np.cos(theta), np.sin(theta)
    o, i = np.zeros_like(theta), np.ones_like(theta)
    return np.stack([np.stack([c, -s, o], -1), np.stack([s, c, o], -1), np.stack([o, o, i], -1)], -2)  # (..., 3, 3)


def random_rotation(generator, shape=()) -> np.ndarray:
    """Haar-uniform random rotations of shape (*shape, 3, 3) drawn from `generator`.

    `generator` is a `numpy.random.Generator` or a `torch.Generator` (so a test seeded through
    torch stays reproducible); the result is always a float64 numpy array. A normalised 4-D
    Gaussian is a uniform unit quaternion, whose matrix is Haar-distributed on SO(3).
    """
    shape = (shape,) if isinstance(shape, (int, np.integer)) else tuple(shape)
    if isinstance(generator, np.random.Generator):
        q = generator.standard_normal((*shape, 4))
    else:
        import torch  # only to draw from a torch generator

        q = torch.randn((*shape, 4), generator=generator, dtype=torch.float64).numpy()
    return quat_xyzw_to_matrix(q)


def skew(v) -> np.ndarray:
    """The cross-product matrix [v]_x, so that skew(v) @ u = v x u; (..., 3) -> (..., 3, 3)."""
    v = _f64(v)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)


def axis_angle_to_matrix(aa) -> np.ndarray:
    """Rodrigues' formula R = I + a [w]_x + b [w]_x^2, a = sin t / t, b = (1 - cos t) / t^2.

    Stable near 0 (Taylor series of a and b) and valid up to and beyond pi. (..., 3) -> (..., 3, 3).
    """
    aa = _f64(aa)
    t2 = np.sum(aa * aa, axis=-1)
    t = np.sqrt(t2)
    small = t < _SMALL
    ts = np.where(small, 1.0, t)  # avoid 0/0 in the branch that is not taken
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / (ts * ts))
    K = skew(aa)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_quat_xyzw(R) -> np.ndarray:
    """Rotation matrix -> unit quaternion x-y-z-w with w >= 0 (Shepperd's method, stable for all
    angles including pi: it divides by the largest of 4|w|, 4|x|, 4|y|, 4|z|)."""
    R = _f64(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # 4 q_i^2 for i = w, x, y, z; pick the largest to divide by.
    cand = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s21, s02, s10 = R[..., 2, 1] + R[..., 1, 2], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 0] + R[..., 0, 1]
    # Rows: unnormalised (x, y, z, w) * 4 q_k for each choice of k.
    opts = np.stack(
        [
            np.stack([d21, d02, d10, cand[..., 0]], -1),
            np.stack([cand[..., 1], s10, s02, d21], -1),
            np.stack([s10, cand[..., 2], s21, d02], -1),
            np.stack([s02, s21, cand[..., 3], d10], -1),
        ],
        -2,
    )  # (..., 4, 4)
    q = np.take_along_axis(opts, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_xyzw_to_matrix(q) -> np.ndarray:
    """Quaternion x-y-z-w (normalised here, so any non-zero scale is accepted) -> (..., 3, 3)."""
    q = _f64(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_xyzw_to_axis_angle(q) -> np.ndarray:
    """Quaternion x-y-z-w -> rotation vector with angle in [0, pi] (q and -q give the same).

    theta = 2 atan2(|q_v|, w); the factor theta / |q_v| uses its Taylor series near |q_v| = 0.
    """
    q = _f64(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., 3:4] < 0, -q, q)
    qv, w = q[..., :3], q[..., 3]
    n = np.linalg.norm(qv, axis=-1)
    small = n < _SMALL
    ns = np.where(small, 1.0, n)
    # For w -> 1 and n -> 0: 2 atan2(n, w) / n = (2 / w) (1 - n^2 / (3 w^2) + n^4 / (5 w^4)).
    r = (n / np.where(small, 1.0, w)) ** 2
    f = np.where(small, 2.0 / w * (1 - r / 3 + r * r / 5), 2.0 * np.arctan2(ns, w) / ns)
    return qv * f[..., None]


def axis_angle_to_quat_xyzw(aa) -> np.ndarray:
    """Rotation vector -> quaternion x-y-z-w (w >= 0 for angles up to pi)."""
    aa = _f64(aa)
    t2 = np.sum(aa * aa, axis=-1)
    t = np.sqrt(t2)
    small = t < _SMALL
    ts = np.where(small, 1.0, t)
    f = np.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, np.sin(ts / 2) / ts)  # sin(t/2)/t
    return np.concatenate([aa * f[..., None], np.cos(t / 2)[..., None]], -1)


def matrix_to_axis_angle(R) -> np.ndarray:
    """Rotation matrix -> rotation vector, angle in [0, pi]; stable near 0 and pi (via Shepperd's
    quaternion). At exactly pi, omega and -omega are the same rotation; either may be returned."""
    return quat_xyzw_to_axis_angle(matrix_to_quat_xyzw(R))
