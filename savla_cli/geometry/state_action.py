"""Raw LIBERO states and actions under a rotation, and the typed state/action of the paper (Sec.
IV-A), on `savla_cli.geometry.rotations`' conventions.

Raw state (8): [eef position p (3), eef orientation axis-angle (3), gripper joints (2)]; raw
action (7): [delta position (3), delta axis-angle omega (3), gripper command (1)], both in the
world frame (the Panda base is unrotated in LIBERO). numpy only.
"""

from __future__ import annotations

import numpy as np

from savla_cli.geometry.rotations import _f64, _rotate, axis_angle_to_matrix, matrix_to_axis_angle

GRAVITY_DIR = np.array([0.0, 0.0, 1.0])  # g_grav of the typed state (paper Sec. IV-A), world up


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
