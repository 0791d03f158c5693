"""Pure rotation geometry and the typed state/action of the SAVLA paper (Sec. IV-A).

Convention, stated once for the whole project: a vector has a trailing axis of 3, and a rotation
matrix R acts on vectors as `v @ R.T` (i.e. v' = R v for a column vector). Quaternions follow
robosuite: x-y-z-w, scalar last. Axis-angle vectors are rotation vector omega = theta * axis.
All functions take numpy arrays, work in float64, batch over leading axes and broadcast R.
This module knows nothing of torch models, the simulator or the store.
"""

from __future__ import annotations

import numpy as np

GRAVITY_DIR = np.array([0.0, 0.0, 1.0])  # g_grav of the typed state (paper Sec. IV-A), world up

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


# ---------------------------------------------------------------------------------------------
# Raw LIBERO states/actions and the typed representation of the paper (Sec. IV-A).
# Raw state (8): [eef position p (3), eef orientation axis-angle (3), gripper joints (2)].
# Raw action (7): [delta position (3), delta axis-angle omega (3), gripper command (1)],
# both in the world frame (the Panda base is unrotated in LIBERO).
# ---------------------------------------------------------------------------------------------


def rotate_raw_state(state8, R, center) -> np.ndarray:
    """A rotation R about the point `center` acting on raw states: p' = c + R(p - c),
    R_eef' = R R_eef, gripper joints unchanged. (..., 8) -> (..., 8)."""
    state8, R, center = _f64(state8), _f64(R), _f64(center)
    p, aa, grip = state8[..., 0:3], state8[..., 3:6], state8[..., 6:8]
    p2 = center + _rotate(R, p - center)
    aa2 = matrix_to_axis_angle(R @ axis_angle_to_matrix(aa))
    return np.concatenate([p2, aa2, np.broadcast_to(grip, p2.shape[:-1] + (2,))], -1)


def rotate_raw_action(action7, R) -> np.ndarray:
    """A rotation R acting on raw world-frame actions: [R dp, R omega, gripper]. (..., 7).

    Rotating the axis of an incremental rotation is exact: R exp([w]) R^T = exp([R w]).
    """
    action7, R = _f64(action7), _f64(R)
    dp, w, grip = action7[..., 0:3], action7[..., 3:6], action7[..., 6:7]
    dp2 = _rotate(R, dp)
    return np.concatenate([dp2, _rotate(R, w), np.broadcast_to(grip, dp2.shape[:-1] + (1,))], -1)


def typed_state(state8, center):
    """Raw state -> typed state of signature 4 rho1 + 2 rho0.

    s_vec (..., 4, 3) = [p - c_ws, r1, r2, g] with r1, r2 the first two columns of R_eef and
    g = (0, 0, 1); s_sca (..., 2) = the gripper joints. g is a fixed direction: the typed state
    co-rotates with `rotate_raw_state` exactly for rotations about z (R g = g), the subgroup the
    paper's end-to-end equivariance concerns; the head itself treats all 4 rows as type-1.
    """
    state8, center = _f64(state8), _f64(center)
    p, aa, grip = state8[..., 0:3], state8[..., 3:6], state8[..., 6:8]
    R_eef = axis_angle_to_matrix(aa)
    g = np.broadcast_to(GRAVITY_DIR, p.shape)
    s_vec = np.stack([p - center, R_eef[..., :, 0], R_eef[..., :, 1], g], -2)  # (..., 4, 3)
    return s_vec, grip.copy()  # (..., 4, 3), (..., 2)


def untyped_state(s_vec, s_sca, center) -> np.ndarray:
    """Typed state -> raw 8-D state. r1, r2 are re-orthonormalised (Gram-Schmidt, a no-op on exact
    inputs) and r3 = r1 x r2; g is ignored."""
    s_vec, s_sca, center = _f64(s_vec), _f64(s_sca), _f64(center)
    r1 = s_vec[..., 1, :] / np.linalg.norm(s_vec[..., 1, :], axis=-1, keepdims=True)
    r2 = s_vec[..., 2, :] - np.sum(s_vec[..., 2, :] * r1, -1, keepdims=True) * r1
    r2 = r2 / np.linalg.norm(r2, axis=-1, keepdims=True)
    R_eef = np.stack([r1, r2, np.cross(r1, r2)], -1)  # columns
    return np.concatenate([s_vec[..., 0, :] + center, matrix_to_axis_angle(R_eef), s_sca], -1)


def typed_action(action7):
    """Raw action -> typed action of signature 2 rho1 + rho0: a_vec (..., 2, 3) = [dp, omega],
    a_sca (..., 1) = [gripper]."""
    action7 = _f64(action7)
    return np.stack([action7[..., 0:3], action7[..., 3:6]], -2), action7[..., 6:7].copy()


def untyped_action(a_vec, a_sca) -> np.ndarray:
    """Typed action -> raw 7-D action [dp, omega, gripper]; the exact inverse of typed_action."""
    a_vec, a_sca = _f64(a_vec), _f64(a_sca)
    return np.concatenate([a_vec[..., 0, :], a_vec[..., 1, :], a_sca], -1)
