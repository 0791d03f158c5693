"""Stove knobs: pinch a knob's handle from above and turn it about its hinge, for TurnOn
sub-goals of a fixture with a `turn_on` affordance (the flat stove's button, a hinge about the
vertical with a raised bar on it).

The hand points down with the fingers closing across the bar (its long axis from the bar's
collision boxes), its grip site 1.8 cm below the bar's top, closes, then turns about the hinge:
each step the commanded yaw runs `LEAD` rad ahead of the knob's own angle and the grip site
follows the arc about the hinge axis, until the joint is `PAST_ON` rad inside LIBERO's turn-on
range; then it opens and rises.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from savla_cli.geometry.rotations import axis_angle_to_matrix, rz
from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.control import GRIP_CLOSE, GRIP_OPEN, Controller, Outcome
from savla_cli.sim.skills.scene import finger_geoms, subtree_geoms, touching

LEAD = 0.25  # (rad) how far ahead of the knob the commanded turn runs
PAST_ON = 0.35  # (rad) how far past the start of the turn-on range the knob is turned
GRIP_BELOW_TOP = 0.018  # (m) grip site below the handle's top


def _hinge(env: LiberoEnv, name: str) -> int | None:
    """Model id of the hinge joint of fixture/object `name` that has a turn-on range, or None."""
    raw = env.raw.env
    obj = raw.fixtures_dict.get(name) or raw.objects_dict.get(name)
    if obj is None or not hasattr(obj, "turn_on"):
        return None
    import mujoco

    for j in obj.joints:
        jid = env.sim.model.joint_name2id(j)
        if env.sim.model._model.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE:
            return jid
    return None


def is_knob(env: LiberoEnv, name: str) -> bool:
    """Whether `name` is something with a knob that TurnOn checks (a hinge with a turn-on range)."""
    return _hinge(env, name) is not None


@dataclass
class Knob:
    env: LiberoEnv
    joint: int
    body: int
    q_target: float  # the joint value turned to
    q_on: float  # the least joint value LIBERO counts as on

    @classmethod
    def of(cls, env: LiberoEnv, name: str) -> Knob:
        raw = env.raw.env
        obj = raw.fixtures_dict.get(name) or raw.objects_dict.get(name)
        lo, hi = obj.object_properties["articulation"]["default_turnon_ranges"]
        j = _hinge(env, name)
        q_on = float(min(lo, hi))
        return cls(env, j, int(env.sim.model._model.jnt_bodyid[j]), min(q_on + PAST_ON, float(max(lo, hi)) - 0.1), q_on)

    @property
    def q(self) -> float:
        return float(self.env.sim.data.qpos[self.env.sim.model._model.jnt_qposadr[self.joint]])

    @property
    def anchor(self) -> np.ndarray:
        return np.array(self.env.sim.data._data.xanchor[self.joint])

    @property
    def axis(self) -> np.ndarray:
        return np.array(self.env.sim.data._data.xaxis[self.joint])

    def geoms(self) -> list[int]:
        return subtree_geoms(self.env.sim.model._model, self.body)

    def handle(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The raised bar: its xy centre (2,), long axis (2,) and top height, from the world
        corners of the collision boxes that reach within 1.5 cm of the knob's top."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        signs = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=float)
        boxes = []
        for g in self.geoms():
            R = d.geom_xmat[g].reshape(3, 3)
            boxes.append(d.geom_xpos[g] + (m.geom_aabb[g][:3] + signs * m.geom_aabb[g][3:]) @ R.T)
        top = max(float(b[:, 2].max()) for b in boxes)
        pts = np.concatenate([b for b in boxes if b[:, 2].max() > top - 0.015])
        xy = pts[:, :2]
        centre = (xy.min(0) + xy.max(0)) / 2
        w, v = np.linalg.eigh(np.cov((xy - xy.mean(0)).T))
        return centre, v[:, int(np.argmax(w))], top


def turn_knob(ctl: Controller, name: str, to: str, done) -> Outcome:
    """Turn the knob of `name` on (`to="on"`); `done()` is the TurnOn sub-goal."""
    if to != "on":
        raise ValueError(f"turn_knob: only 'on' is scripted, not {to!r}")
    env, rng, cfg = ctl.env, ctl.rng, ctl.cfg
    kn = Knob.of(env, name)
    fingers = finger_geoms(env)
    trace, held = [], False
    for attempt in range(cfg.grasp_tries):
        if ctl.out_of_steps:
            break
        centre, along, top = kn.handle()
        phi = float(np.arctan2(along[1], along[0]))  # closing axis Rz(phi) y is across the bar
        phi = (phi + np.pi / 2) % np.pi - np.pi / 2
        ctl.R_hold = rz(phi) @ ctl.R_home
        g = np.append(centre + along * rng.normal(0, cfg.jitter), top - GRIP_BELOW_TOP)
        above = g + np.array([0.0, 0.0, 0.08])
        if attempt:
            ctl.hold(GRIP_OPEN, 6)
        ctl.hover(above, GRIP_OPEN)
        ctl.turn_at(above, GRIP_OPEN)
        ctl.move(lambda: g, GRIP_OPEN, tol=0.004, max_steps=60)
        reached = ctl.eef
        ctl.hold(GRIP_CLOSE, 12)
        touch = touching(env, fingers, kn.geoms())
        trace.append(
            {
                "phi_deg": round(float(np.degrees(phi)), 1),
                "grasp": np.round(g, 4).tolist(),
                "reached": np.round(reached, 4).tolist(),
                "touch": touch,
                "q": round(kn.q, 4),
            }
        )
        if all(touch):
            held = True
            break
        ctl.hold(GRIP_OPEN, 6)
        up = ctl.eef + np.array([0.0, 0.0, 0.06])
        ctl.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=15)
    if not held:
        return Outcome(False, "knob missed", {"knob_tries": trace})

    # --- turn: the grip site rides the arc about the hinge, the hand's yaw LEAD ahead of the knob
    q0, a = kn.q, kn.axis
    R0, p0, anchor = ctl.R_hold.copy(), ctl.eef - kn.anchor, kn.anchor
    for _ in range(150):
        if ctl.out_of_steps or kn.q >= kn.q_target:
            break
        R = axis_angle_to_matrix(a * min(kn.q - q0 + LEAD, kn.q_target - q0 + 0.05))
        ctl.R_hold = R @ R0
        ctl.act(anchor + R @ p0, GRIP_CLOSE, noise=0.0)
    trace[-1]["q_turned"] = round(kn.q, 4)
    ctl.hold(GRIP_OPEN, 8)
    up = ctl.eef + np.array([0.0, 0.0, 0.08])
    ctl.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=30)
    info = {"knob_tries": trace}
    if not done():
        return Outcome(False, "knob not turned far enough", info)
    ctl.hold(GRIP_OPEN, cfg.settle_after_success)
    return Outcome(bool(done()), "ok" if done() else "knob turned back", info)
