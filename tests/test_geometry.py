"""Rotations, quaternion/axis-angle conversions and typed state/action: round trips to 1e-12."""

import numpy as np
import torch

from savla_cli.geometry import rotations as G, state_action as SA

TOL = 1e-12


def _rng(seed=0):
    return np.random.default_rng(seed)


def _is_rotation(R):
    I = np.eye(3)
    return np.abs(R @ np.swapaxes(R, -1, -2) - I).max() < TOL and np.abs(np.linalg.det(R) - 1).max() < TOL


def _aa_with_angles(rng, angles):
    axis = rng.standard_normal((len(angles), 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * np.asarray(angles)[:, None]


# Angles that stress the series and the pi branch.
ANGLES = [0.0, 1e-12, 1e-8, 1e-5, 9.9e-5, 1.01e-4, 1e-3, 0.3, 1.0, 2.0, 3.0, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9]


def test_rz_direction_and_convention():
    R = G.rz(np.pi / 2)
    # counter-clockwise seen from above: +x goes to +y; vectors act as v @ R.T
    assert np.allclose(np.array([1.0, 0, 0]) @ R.T, [0, 1, 0], atol=TOL)
    assert np.allclose(G.rz([0.1, 0.2]) @ G.rz([0.3, -0.2]), G.rz([0.4, 0.0]), atol=TOL)
    assert G.rz(np.zeros((2, 5))).shape == (2, 5, 3, 3)
    assert np.allclose(G.rz(0.7) @ SA.GRAVITY_DIR, SA.GRAVITY_DIR, atol=TOL)


def test_random_rotation_numpy_and_torch_generators():
    Rn = G.random_rotation(_rng(1), (100,))
    Rt = G.random_rotation(torch.Generator().manual_seed(1), 100)
    assert Rn.shape == Rt.shape == (100, 3, 3) and Rt.dtype == np.float64
    assert _is_rotation(Rn) and _is_rotation(Rt)
    assert np.allclose(Rt, G.random_rotation(torch.Generator().manual_seed(1), 100))
    # Haar measure: the mean of R over SO(3) is 0.
    assert np.abs(G.random_rotation(_rng(2), 20000).mean(0)).max() < 0.03
    assert G.random_rotation(_rng(3)).shape == (3, 3)


def test_axis_angle_matrix_round_trip_small_and_near_pi():
    aa = _aa_with_angles(_rng(4), ANGLES)
    R = G.axis_angle_to_matrix(aa)
    assert _is_rotation(R)
    # against an independent reference: the matrix exponential of the skew matrix
    ref = np.stack([_expm(G.skew(a)) for a in aa])
    assert np.abs(R - ref).max() < TOL
    back = G.matrix_to_axis_angle(R)
    assert np.abs(G.axis_angle_to_matrix(back) - R).max() < TOL
    ok = np.asarray(ANGLES) < np.pi - 1e-5  # near pi, omega and -omega are the same rotation
    assert np.abs(back[ok] - aa[ok]).max() < TOL
    assert np.abs(np.linalg.norm(back, axis=-1) - ANGLES).max() < 1e-8


def test_exactly_pi_and_identity():
    for axis in np.eye(3):
        R = G.axis_angle_to_matrix(np.pi * axis)
        back = G.matrix_to_axis_angle(R)
        assert np.allclose(np.abs(back), np.pi * axis, atol=TOL)
    assert np.allclose(G.matrix_to_axis_angle(np.eye(3)), 0, atol=0)


def test_quaternion_xyzw_round_trips():
    rng = _rng(5)
    q = rng.standard_normal((500, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[:, 3:] < 0, -q, q)
    R = G.quat_xyzw_to_matrix(q)
    assert _is_rotation(R)
    assert np.abs(G.matrix_to_quat_xyzw(R) - q).max() < TOL
    # scalar last: a rotation of pi/2 about z is (0, 0, sin pi/4, cos pi/4)
    qz = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    assert np.abs(G.quat_xyzw_to_matrix(qz) - G.rz(np.pi / 2)).max() < TOL
    aa = _aa_with_angles(rng, ANGLES)
    assert np.abs(G.quat_xyzw_to_matrix(G.axis_angle_to_quat_xyzw(aa)) - G.axis_angle_to_matrix(aa)).max() < TOL


def _random_states(rng, n):
    p = rng.uniform(-0.5, 0.5, (n, 3)) + [0.0, 0.0, 1.0]
    aa = G.matrix_to_axis_angle(G.random_rotation(rng, n))
    return np.concatenate([p, aa, rng.uniform(-0.04, 0.04, (n, 2))], -1)


def test_typed_state_and_action_round_trip():
    rng = _rng(6)
    c = np.array([0.1, -0.2, 0.9])
    s = _random_states(rng, 200)
    s_vec, s_sca = SA.typed_state(s, c)
    assert s_vec.shape == (200, 4, 3) and s_sca.shape == (200, 2)
    assert np.allclose(s_vec[:, 3], [0, 0, 1])
    back = SA.untyped_state(s_vec, s_sca, c)
    assert np.abs(G.axis_angle_to_matrix(back[:, 3:6]) - G.axis_angle_to_matrix(s[:, 3:6])).max() < TOL
    assert np.abs(back[:, [0, 1, 2, 6, 7]] - s[:, [0, 1, 2, 6, 7]]).max() < TOL
    a = rng.uniform(-1, 1, (3, 16, 7))
    a_vec, a_sca = SA.typed_action(a)
    assert a_vec.shape == (3, 16, 2, 3) and a_sca.shape == (3, 16, 1)
    assert np.array_equal(SA.untyped_action(a_vec, a_sca), a)


def test_rotation_about_centre_on_raw_state_and_action():
    rng = _rng(7)
    c = np.array([0.1, -0.2, 0.9])
    s = _random_states(rng, 50)
    a = rng.uniform(-1, 1, (50, 7))
    R = G.random_rotation(rng, 50)
    s2 = SA.rotate_raw_state(s, R, c)
    # centre is fixed, distances to it preserved, and the inverse rotation restores the state
    assert np.allclose(SA.rotate_raw_state(np.r_[c, 0.3, 0, 0, 0.01, 0.02], R[0], c)[:3], c, atol=TOL)
    back = SA.rotate_raw_state(s2, np.swapaxes(R, -1, -2), c)
    assert np.abs(back[:, :3] - s[:, :3]).max() < TOL
    assert np.abs(G.axis_angle_to_matrix(back[:, 3:6]) - G.axis_angle_to_matrix(s[:, 3:6])).max() < TOL
    assert np.array_equal(s2[:, 6:], s[:, 6:])
    a2 = SA.rotate_raw_action(a, R)
    assert np.abs(SA.rotate_raw_action(a2, np.swapaxes(R, -1, -2)) - a).max() < TOL
    # the rotation of an incremental axis-angle: R exp(w) R^T = exp(R w)
    Rw = G.axis_angle_to_matrix(a[:, 3:6])
    assert np.abs(R @ Rw @ np.swapaxes(R, -1, -2) - G.axis_angle_to_matrix(a2[:, 3:6])).max() < TOL
    # one R broadcasts over a batch
    assert SA.rotate_raw_action(a, R[0]).shape == (50, 7)


def test_typed_features_co_rotate():
    """Raw rotation then typing == typing then rotating the type-1 rows (g fixed: exact for Rz)."""
    rng = _rng(8)
    c = np.array([0.0, 0.0, 0.9])
    s = _random_states(rng, 20)
    a = rng.uniform(-1, 1, (20, 7))
    R = G.random_rotation(rng, 20)
    v1, s1 = SA.typed_state(SA.rotate_raw_state(s, R, c), c)
    v0, s0 = SA.typed_state(s, c)
    rot = np.einsum("bij,bkj->bki", R, v0)
    assert np.abs(v1[:, :3] - rot[:, :3]).max() < TOL and np.array_equal(s1, s0)
    Rz = G.rz(rng.uniform(-np.pi, np.pi, 20))
    vz, _ = SA.typed_state(SA.rotate_raw_state(s, Rz, c), c)
    assert np.abs(vz - np.einsum("bij,bkj->bki", Rz, v0)).max() < TOL
    av1, as1 = SA.typed_action(SA.rotate_raw_action(a, R))
    av0, as0 = SA.typed_action(a)
    assert np.abs(av1 - np.einsum("bij,bkj->bki", R, av0)).max() < TOL and np.array_equal(as1, as0)


def _expm(A, terms=40):
    """Matrix exponential by scaling and squaring of a Taylor series (independent reference)."""
    s = max(0, int(np.ceil(np.log2(max(np.abs(A).max(), 1e-300)))) + 1)
    X = A / 2.0**s
    E, term = np.eye(3), np.eye(3)
    for k in range(1, terms):
        term = term @ X / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E
