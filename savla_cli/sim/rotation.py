"""Virtual scene rotation (paper Sec. V-C): the scene as seen rotated by theta about the vertical
axis through c_ws, implemented by orbiting agentview by -theta, with the state given in the
rotated frame and the policy's actions mapped back to the simulator frame before stepping.

A world point p of the simulator appears to the policy at p' = c_ws + Rz(theta)(p - c_ws): the
orbited camera images p exactly where the original camera would image p'. The wrist camera is
untouched (it rides on the arm). theta = 0 is the identity to the last bit (nothing is touched).
Actions: the policy's [dp', omega', g] become [Rz(-theta) dp', Rz(-theta) omega', g]; robosuite
clips each component to [-1, 1] as usual.
"""

from __future__ import annotations

import math

import numpy as np

from savla_cli.geometry.rotations import matrix_to_quat_xyzw, quat_xyzw_to_matrix, rz
from savla_cli.geometry.state_action import rotate_raw_action, rotate_raw_state
from savla_cli.sim.env import AGENTVIEW, CameraGeometry, LiberoEnv, Observation


def orbit_pose(pos: np.ndarray, quat_wxyz: np.ndarray, pivot: np.ndarray, phi: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera pose orbited by `phi` radians about the vertical axis through `pivot`:
    pos' = pivot + Rz(phi)(pos - pivot), orientation Rz(phi) R. MuJoCo quaternions are w-x-y-z."""
    R = rz(phi)
    new_pos = pivot + R @ (np.asarray(pos, dtype=np.float64) - pivot)
    q = np.asarray(quat_wxyz, dtype=np.float64)
    xyzw = matrix_to_quat_xyzw(R @ quat_xyzw_to_matrix(np.array([q[1], q[2], q[3], q[0]])))
    return new_pos, np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])


class RotatedScene:
    """Wraps a LiberoEnv so that the policy sees the scene rotated by `theta_deg` degrees.

    oracle_view=True keeps agentview at its original pose (the paper's "true canonical view"
    oracle) while states and actions stay in the rotated frame. `theta` (radians) is the ground
    truth for the "ground-truth angle" oracle. Observations' `objects` are rotated too.
    """

    def __init__(self, env: LiberoEnv, theta_deg: float, *, oracle_view: bool = False, camera: str = AGENTVIEW):
        self.env = env
        self.theta_deg = float(theta_deg)
        self.theta = math.radians(self.theta_deg)
        self.oracle_view = bool(oracle_view)
        self.camera = camera
        self.R = rz(self.theta)  # sim frame -> policy (rotated) frame
        self._identity = self.theta_deg == 0.0
        self.apply_orbit()

    @property
    def c_ws(self) -> np.ndarray:
        return self.env.c_ws

    def apply_orbit(self) -> None:
        """Orbit the camera by -theta from its home pose in the current model; call after
        anything that rebuilds the model (reset does it itself)."""
        pos0, quat0 = self.env.camera_home(self.camera)
        if self._identity or self.oracle_view:
            self.env.place_camera(self.camera, pos0, quat0)
        else:
            self.env.place_camera(self.camera, *orbit_pose(pos0, quat0, self.c_ws, -self.theta))

    # --- frames ---------------------------------------------------------------------------
    def state_to_policy(self, state8: np.ndarray) -> np.ndarray:
        return state8 if self._identity else rotate_raw_state(state8, self.R, self.c_ws)

    def action_to_sim(self, action7: np.ndarray) -> np.ndarray:
        return np.asarray(action7, dtype=np.float64) if self._identity else rotate_raw_action(action7, self.R.T)

    def action_to_policy(self, action7: np.ndarray) -> np.ndarray:
        return np.asarray(action7, dtype=np.float64) if self._identity else rotate_raw_action(action7, self.R)

    def point_to_policy(self, p: np.ndarray) -> np.ndarray:
        return p if self._identity else self.c_ws + (np.asarray(p) - self.c_ws) @ self.R.T

    def _rotate_obs(self, obs: Observation) -> Observation:
        if self._identity:
            return obs
        objects = {
            k: (self.point_to_policy(p), matrix_to_quat_xyzw(self.R @ quat_xyzw_to_matrix(q)))
            for k, (p, q) in obs.objects.items()
        }
        return Observation(
            state=self.state_to_policy(obs.state),
            instruction=obs.instruction,
            images=obs.images,
            objects=objects,
            robot=obs.robot,
        )

    # --- episode --------------------------------------------------------------------------
    def reset(self, init_state=None, *, images=False, seed: int | None = None) -> Observation:
        """Reset the env (`seed`: see `LiberoEnv.reset`) and orbit the camera again."""
        self.env.reset(init_state, seed=seed)
        self.apply_orbit()
        return self._rotate_obs(self.env.observe(images=images))

    def set_state(self, state: np.ndarray) -> None:
        self.env.set_state(state)

    def step(self, action, *, images=False):
        obs, reward, done, info = self.env.step(self.action_to_sim(action), images=images)
        return self._rotate_obs(obs), reward, done, info

    def observe(self, *, images=False) -> Observation:
        return self._rotate_obs(self.env.observe(images=images))

    def render(self, camera: str | None = None, size: int | None = None) -> np.ndarray:
        return self.env.render(camera or self.camera, size)

    def camera_geometry(self, camera: str | None = None, size: int | None = None) -> CameraGeometry:
        """Geometry of the camera as it is placed now (orbited unless theta = 0 or oracle)."""
        return self.env.camera_geometry(camera or self.camera, size)

    def check_success(self) -> bool:
        return self.env.check_success()
