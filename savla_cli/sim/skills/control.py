"""The controller every skill drives: a saturated proportional controller of the grip site
that holds a commanded hand orientation, recording (state, action) pairs as it steps.

Deterministic given its generator: the only randomness is the Gaussian action noise drawn
here, every step, and the waypoint jitter the skills draw from the same generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from savla_cli.geometry.rotations import matrix_to_axis_angle, quat_xyzw_to_matrix
from savla_cli.sim.env import LiberoEnv

POS_GAIN = 25.0  # action units per metre of error (1.0 = the controller's 5 cm per-step scale)
ROT_GAIN = 2.0  # holds the commanded orientation against drift
ROT_MAX = 0.5  # largest rotation action per axis
GRIP_OPEN, GRIP_CLOSE = -1.0, 1.0


@dataclass
class ExpertConfig:
    noise: float = 0.03  # std of Gaussian noise on the position action (action units)
    jitter: float = 0.004  # std (m) of the random offset of grasp and release waypoints
    max_steps: int = 600  # recorded steps per stage of a task
    grasp_tries: int = 3  # grasp attempts (a detected miss opens, rises and tries the next candidate)
    settle_steps: int = 10  # like the 10 no-op wait steps of LIBERO evaluation
    settle_after_success: int = 5  # steps recorded after success with the gripper open
    # grasp exactly as the pick-and-place expert did before the skills (set for the tasks it made,
    # whose demos stay as they were); otherwise grasps are ranked with the gripper's convex hulls
    # (not its boxes), also slide along a long object, and the hand first rises out of whatever
    # it is in (a basket it just put something into)
    pick_place_v2: bool = False


class Controller:
    """`act` one step towards a grip-site goal, `move` until there (or stalled), `hold` in place.

    R_hold: (3, 3) the hand orientation it holds (skills turn it for a grasp or a knob);
    R_home: (3, 3) the one it started with (pointing down), from which top-down skills turn;
    actions (T, 7) and states (T, n) are recorded per step, the state BEFORE its action.
    `limit` is the step count at which `move` stops stepping (the current stage's budget).
    """

    def __init__(self, env: LiberoEnv, rng: np.random.Generator, cfg: ExpertConfig):
        self.env, self.rng, self.cfg = env, rng, cfg
        self.R_hold = quat_xyzw_to_matrix(env.robot_arrays()["eef_quat"])
        self.R_home = self.R_hold.copy()  # the hand pointing down as the episode starts
        site = env.raw.env.robots[0].eef_site_id
        self.R_site_home = env.sim.data.site_xmat[site].reshape(3, 3).copy()  # grip-site frame then
        self.site_in_hand = self.R_hold.T @ self.R_site_home  # (3, 3) fixed
        self.actions: list[np.ndarray] = []
        self.states: list[np.ndarray] = []
        self.limit = cfg.max_steps

    @property
    def eef(self) -> np.ndarray:
        return self.env.robot_arrays()["eef_pos"]

    @property
    def R_site(self) -> np.ndarray:
        """(3, 3) grip-site frame in world axes now: x the closing axis, z along the fingers."""
        return quat_xyzw_to_matrix(self.env.robot_arrays()["eef_quat"]) @ self.site_in_hand

    def hold_site(self, R_site: np.ndarray) -> None:
        """Hold the hand so that the grip-site frame becomes `R_site` (3, 3)."""
        self.R_hold = R_site @ self.site_in_hand.T

    def turn_error(self) -> float:
        """Angle (rad) between the hand's orientation and the one it holds."""
        R_now = quat_xyzw_to_matrix(self.env.robot_arrays()["eef_quat"])
        return float(np.linalg.norm(matrix_to_axis_angle(self.R_hold @ R_now.T)))

    @property
    def out_of_steps(self) -> bool:
        return len(self.actions) >= self.limit

    def act(
        self,
        goal_pos: np.ndarray,
        grip_cmd: float,
        gain: float = POS_GAIN,
        noise: float | None = None,
        speed: float = 1.0,
    ) -> float:
        """One recorded step, the position action clipped to +-`speed`; returns the position
        error (m) before it."""
        r = self.env.robot_arrays()
        err = goal_pos - r["eef_pos"]
        a = np.zeros(7)
        a[:3] = np.clip(gain * err + self.rng.normal(0, self.cfg.noise if noise is None else noise, 3), -speed, speed)
        R_now = quat_xyzw_to_matrix(r["eef_quat"])
        a[3:6] = np.clip(ROT_GAIN * matrix_to_axis_angle(self.R_hold @ R_now.T), -ROT_MAX, ROT_MAX)
        a[6] = grip_cmd
        self.states.append(self.env.get_state())
        self.actions.append(a)
        self.env.step(a)
        return float(np.linalg.norm(err))

    def move(
        self,
        goal_fn,
        grip_cmd: float,
        tol: float = 0.006,
        max_steps: int = 80,
        stall: int = 8,
        noise: float | None = None,
        speed: float = 1.0,
    ) -> bool:
        """Step towards `goal_fn()` (re-read each step) until within `tol`, stalled for `stall`
        steps or `max_steps` spent; False if the stage's budget ran out first."""
        best, since = np.inf, 0
        for _ in range(max_steps):
            if self.out_of_steps:
                return False
            e = self.act(goal_fn(), grip_cmd, noise=noise, speed=speed)
            if e < tol:
                return True
            if e < best - 5e-4:
                best, since = e, 0
            else:
                since += 1
                if since >= stall:
                    return True
        return True

    def hold(self, grip_cmd: float, n: int) -> None:
        """`n` steps with no position command (gain 0: only the noise moves the hand)."""
        for _ in range(n):
            self.act(self.eef, grip_cmd, gain=0.0)

    def hover(self, above: np.ndarray, grip_cmd: float) -> None:
        """Rise to `above`'s height first (never lower), then move over `above`: the approach
        that clears what stands between the hand and its next target."""
        self.move(lambda: np.array([*self.eef[:2], max(self.eef[2], above[2])]), grip_cmd, tol=0.01, max_steps=30)
        self.move(lambda: above, grip_cmd, tol=0.008)

    def turn_at(self, goal_pos: np.ndarray, grip_cmd: float, max_steps: int = 30, tol: float = 0.05) -> None:
        """Stay at `goal_pos` until the hand has turned to the orientation it holds (within
        `tol` rad) or `max_steps` spent."""
        for _ in range(max_steps):
            if self.turn_error() < tol:
                break
            self.act(goal_pos, grip_cmd)

    def retreat(self, offset: np.ndarray) -> None:
        """Open the hand while backing off by `offset` (m), then lift it 8 cm."""
        back = self.eef + offset
        self.move(lambda: back, GRIP_OPEN, tol=0.01, max_steps=20)
        up = self.eef + np.array([0.0, 0.0, 0.08])
        self.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=30)


@dataclass
class Outcome:
    """What a skill reports: whether its sub-goal holds, why not, and what it measured."""

    ok: bool
    reason: str = "ok"
    info: dict | None = None
