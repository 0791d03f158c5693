"""Hinged doors: push a door shut, for Close sub-goals of an object whose joints are hinges
with a closed range (the microwave's door).

The hand points down with its fingers closed and sets them down beside the door's outer face,
2.5 cm out from it near the free edge, at 40 % of the door's height; then the push point rides
the arc about the hinge, `LEAD` rad ahead of the door's own angle, until the joint is inside
LIBERO's closed range; then the hand backs off and rises.
"""

from __future__ import annotations

import numpy as np

from savla_cli.geometry.rotations import axis_angle_to_matrix
from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.control import GRIP_CLOSE, GRIP_OPEN, Controller, Outcome
from savla_cli.sim.skills.scene import Body

LEAD = 0.2  # (rad) how far ahead of the door the push point runs
STANDOFF = 0.025  # (m) push point off the door's outer face as the hand sets down
EDGE_IN = 0.03  # (m) push point in from the door's free edge


def _hinges(env: LiberoEnv, name: str) -> list[int]:
    """Model ids of the hinge joints of object/fixture `name` (not a region)."""
    import mujoco

    raw = env.raw.env
    obj = raw.objects_dict.get(name) or raw.fixtures_dict.get(name)
    if obj is None or "default_close_ranges" not in obj.object_properties.get("articulation", {}):
        return []
    out = []
    for j in obj.joints:
        jid = env.sim.model.joint_name2id(j)
        if env.sim.model._model.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE:
            out.append(jid)
    return out


def is_door(env: LiberoEnv, name: str) -> bool:
    """Whether `name` is an object with a hinged door that Close checks (the microwave)."""
    return bool(_hinges(env, name))


def close_door(ctl: Controller, name: str, done) -> Outcome:
    """Push the door of `name` shut; `done()` is the Close sub-goal."""
    env = ctl.env
    m, d = env.sim.model._model, env.sim.data._data
    obj = env.raw.env.objects_dict.get(name) or env.raw.env.fixtures_dict.get(name)
    lo_c, hi_c = obj.object_properties["articulation"]["default_close_ranges"]
    j = _hinges(env, name)[0]
    adr = m.jnt_qposadr[j]

    def q() -> float:
        return float(d.qpos[adr])

    q_goal = (lo_c + hi_c) / 2
    sign = 1.0 if q_goal > q() else -1.0  # the direction of q that closes it
    axis, anchor = np.array(d.xaxis[j]), np.array(d.xanchor[j])
    door = Body(env, name, body=m.body(m.jnt_bodyid[j]).name)
    pts = door.corners()
    rel = pts - anchor
    radial = rel - np.outer(rel @ axis, axis)
    far = float(np.max(np.linalg.norm(radial, axis=1)))  # the free edge's distance from the hinge
    lo, hi = door.aabb()
    edge = radial[int(np.argmax(np.linalg.norm(radial, axis=1)))]
    r_dir = edge / np.linalg.norm(edge)
    tangent = sign * np.cross(axis, r_dir)  # the free edge's motion as the door closes
    behind = float(np.min(rel @ tangent))  # the outer face, along the closing motion
    z = lo[2] + 0.4 * (hi[2] - lo[2])
    contact0 = anchor + r_dir * (far - EDGE_IN) + tangent * (behind - STANDOFF)
    contact0[2] = z
    q0 = q()

    def point(angle: float) -> np.ndarray:
        p = anchor + axis_angle_to_matrix(axis * sign * angle) @ (contact0 - anchor)
        p[2] = z
        return p

    ctl.R_hold = ctl.R_home
    above = contact0 + np.array([0.0, 0.0, hi[2] - z + 0.06])
    ctl.hover(above, GRIP_CLOSE)
    ctl.move(lambda: contact0, GRIP_CLOSE, tol=0.006, max_steps=60)
    for _ in range(200):
        if ctl.out_of_steps or done():
            break
        turned = sign * (q() - q0)
        ctl.act(point(min(turned + LEAD, abs(q_goal - q0) + 0.1)), GRIP_CLOSE, speed=0.6)
    info = {"door_q0": round(q0, 3), "door_q": round(q(), 3)}
    ctl.retreat(-tangent * 0.05)
    if not done():
        return Outcome(False, "door not shut", info)
    ctl.hold(GRIP_OPEN, ctl.cfg.settle_after_success)
    return Outcome(bool(done()), "ok" if done() else "door opened again", info)
