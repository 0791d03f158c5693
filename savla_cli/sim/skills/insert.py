"""Insertion through an open side: put an object into a region inside an enclosure with a roof
(the microwave), for In sub-goals of a region whose object has a hinged door.

A top-down place cannot enter: the microwave is 14.4 cm high inside, the mug 10.3 cm tall and
the hand above it 12 cm more; the mug (9.2 cm) is too wide to grasp across from the side. So it
goes in sideways, held by its handle, the hand behind it with the fingers pointing in (pitched
PITCH_DEG down: a horizontal hand's wrist meets the table before the fingers reach the handle):
the palm never enters, only the fingertips do. First the hand grasps the mug from above
(`pick_place.grasp`), turns it about the vertical until the handle points out of the opening
(LIBERO stands it so already; a quarter turn either way was tried and works, a half turn does
not) and sets it down in front of the opening, where no other object is in the hand's way.
Then the hand comes down onto the handle's outer bar, closes across it, lifts the mug over the
enclosure's floor, slides it in until it lies whole inside the region (behind the closed
door's plane), sets it on the floor, lets go and backs out.

The enclosure is measured, not assumed: rays from the region's centre against the collision
boxes of the enclosure (its door left out) give the floor, the roof, the side walls, the back
wall and the open side (the horizontal direction no wall closes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from savla_cli.geometry.rotations import rz
from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.control import GRIP_CLOSE, GRIP_OPEN, Controller, Outcome
from savla_cli.sim.skills.pick_place import grasp
from savla_cli.sim.skills.scene import Body, finger_geoms, obstacle_boxes, touching

FAR = 1.0  # (m) a ray that meets no wall within this leaves the enclosure
INSIDE = 0.01  # (m) the object's near end this far inside the region's open face
STAGE_OUT = 0.03  # (m) the staged object's far end this far out from the open face
CLEAR_FLOOR = 0.015  # (m) the object's bottom above the enclosure's floor while it slides in
ABOVE = 0.12  # (m) the turned hand's start above the handle: it comes down onto it
BACK_OUT = 0.10  # (m) the hand backs out this far after letting go inside
PITCH_DEG = 30.0  # the fingers point this much below horizontal: the wrist clears the table


def _ray(boxes, p: np.ndarray, v: np.ndarray) -> float:
    """Distance (m) from `p` along unit `v` to the first of the oriented `boxes`, or FAR."""
    c, R, h = boxes
    best = FAR
    for ci, Ri, hi in zip(c, R, h):
        o, w = Ri.T @ (p - ci), Ri.T @ v
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-hi - o) / w, (hi - o) / w
        lo = np.where(np.abs(w) < 1e-12, np.where(np.abs(o) <= hi, -np.inf, np.inf), np.minimum(t1, t2))
        up = np.where(np.abs(w) < 1e-12, np.where(np.abs(o) <= hi, np.inf, -np.inf), np.maximum(t1, t2))
        enter, leave = lo.max(), up.min()
        if enter <= leave and leave >= 0:
            best = min(best, max(enter, 0.0))
    return float(best)


@dataclass
class Cavity:
    """An enclosure's inside, from its region: `inward` (3,) the horizontal direction in through
    the open side, `side` (3,) horizontal across it; coordinates along them (m, world)."""

    inward: np.ndarray
    side: np.ndarray
    floor: float  # height of the floor
    roof: float  # height of the roof's underside
    front: float  # the region's open face, along inward
    back: float  # the back wall, along inward
    middle: float  # the middle between the side walls, along side

    @classmethod
    def of_region(cls, env: LiberoEnv, region: str, shell: Body) -> Cavity:
        site = env.raw.env.object_sites_dict[region]
        R = env.sim.data.site_xmat[env.sim.model.site_name2id(region)].reshape(3, 3)
        half = np.abs(R) @ np.asarray(site.size, dtype=float)
        c = env.site_pos(region)
        boxes = obstacle_boxes([shell], margin=0.0)
        up = np.array([0.0, 0.0, 1.0])
        dirs = [R[:, 0], -R[:, 0], R[:, 1], -R[:, 1]]
        dirs = [np.array([d[0], d[1], 0.0]) / np.linalg.norm(d[:2]) for d in dirs]
        out = max(dirs, key=lambda d: _ray(boxes, c, d))  # the open side
        inward = -out
        side = np.array([-inward[1], inward[0], 0.0])
        a, b = _ray(boxes, c, side), _ray(boxes, c, -side)
        return cls(
            inward=inward,
            side=side,
            floor=float(c[2] - _ray(boxes, c, -up)),
            roof=float(c[2] + _ray(boxes, c, up)),
            front=float(c @ inward - np.abs(half) @ np.abs(inward)),
            back=float(c @ inward + _ray(boxes, c, inward)),
            middle=float(c @ side + (a - b) / 2),
        )


def _handle(obj: Body) -> tuple[np.ndarray, np.ndarray, int]:
    """The object's handle: the centre (3,) of its collision geom farthest (horizontally) from the
    middle of its geoms, the horizontal unit direction (3,) it points in, and its geom id."""
    d = obj.env.sim.data._data
    centres = np.array([d.geom_xpos[g] for g in obj.geoms])
    mid = np.median(centres[:, :2], axis=0)
    k = int(np.argmax(np.linalg.norm(centres[:, :2] - mid, axis=1)))
    h = np.append(centres[k, :2] - mid, 0.0)
    return centres[k].copy(), h / np.linalg.norm(h), obj.geoms[k]


def _extent(obj: Body, axis: np.ndarray) -> tuple[float, float]:
    """(lowest, highest) coordinate of the object's collision boxes along `axis`."""
    s = obj.corners() @ axis
    return float(s.min()), float(s.max())


def _stage(ctl: Controller, obj: Body, cav: Cavity) -> Outcome | None:
    """Grasp the object from above, turn it about the vertical until its handle points out of
    the opening, set it down on the table in front of the opening (its middle on the cavity's
    middle, its far end STAGE_OUT out from the open face) and let go: the handle is then grasped
    where nothing else stands. None when done; an Outcome saying why not otherwise."""
    env = ctl.env
    got = grasp(ctl, obj)
    if not got.ok:
        return Outcome(False, f"staging grasp: {got.reason}", got.info)
    _, h, _ = _handle(obj)
    out = -cav.inward
    turn = float(np.arctan2(h[0] * out[1] - h[1] * out[0], h @ out))  # from h to out, about +z
    ctl.R_hold = rz(turn) @ ctl.R_hold
    held = ctl.eef.copy()
    ctl.turn_at(held, GRIP_CLOSE, max_steps=80)
    lo_in, hi_in = _extent(obj, cav.inward)
    lo_s, hi_s = _extent(obj, cav.side)
    shift = cav.inward * (cav.front - STAGE_OUT - hi_in) + cav.side * (cav.middle - (lo_s + hi_s) / 2)
    over = ctl.eef + shift
    ctl.move(lambda: over, GRIP_CLOSE, tol=0.008, max_steps=80)
    down = over - np.array([0.0, 0.0, obj.aabb()[0][2] - env.plane_z - 0.008])
    ctl.move(lambda: down, GRIP_CLOSE, tol=0.006, max_steps=60)
    ctl.hold(GRIP_OPEN, 8)
    up = ctl.eef + np.array([0.0, 0.0, 0.08])
    ctl.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=30)
    ctl.hold(GRIP_OPEN, 6)  # let it settle before it is measured again
    return None


def _side_frame(ctl: Controller, inward: np.ndarray) -> np.ndarray:
    """Grip-site frame (3, 3), fingers pointing `inward` and PITCH_DEG down, closing horizontally
    across it; of the two, the one nearer the hand's frame now."""
    p = np.radians(PITCH_DEG)
    z = inward * np.cos(p) - np.array([0.0, 0.0, np.sin(p)])
    frames = []
    for s in (1.0, -1.0):
        x = s * np.array([-inward[1], inward[0], 0.0])
        frames.append(np.stack([x, np.cross(z, x), z], 1))
    return max(frames, key=lambda R: np.trace(R.T @ ctl.R_site))


def insert(ctl: Controller, obj_name: str, region: str, done) -> Outcome:
    """In(obj, region) for a region inside an enclosure with a door: carry the object in through
    the open side by its handle (module docstring); `done()` is the sub-goal."""
    env, rng, cfg = ctl.env, ctl.rng, ctl.cfg
    raw = env.raw.env
    holder = raw.object_sites_dict[region].parent_name
    obj = Body(env, obj_name)
    m = env.sim.model._model
    shell = Body(env, holder)
    door_bodies = {int(m.jnt_bodyid[env.sim.model.joint_name2id(j)]) for j in raw.get_object(holder).joints}
    shell.geoms = [g for g in shell.geoms if int(m.geom_bodyid[g]) not in door_bodies]
    cav = Cavity.of_region(env, region, shell)
    info = {"inward": np.round(cav.inward, 3).tolist()}

    failed = _stage(ctl, obj, cav)
    if failed is not None:
        return failed
    bar, h, bar_geom = _handle(obj)
    info["handle_out_deg"] = round(float(np.degrees(np.arccos(np.clip(h @ -cav.inward, -1, 1)))), 1)
    lo_in, hi_in = _extent(obj, cav.inward)
    lo, hi = obj.aabb()
    if hi_in - lo_in > cav.back - cav.front or hi[2] - lo[2] + CLEAR_FLOOR > cav.roof - cav.floor:
        return Outcome(False, "does not fit inside", info)

    # grasp the handle's outer bar, the hand horizontal behind it
    fingers = finger_geoms(env)
    ctl.hold_site(_side_frame(ctl, cav.inward))
    trace = []
    held = False
    for _ in range(cfg.grasp_tries):
        if ctl.out_of_steps:
            break
        bar, _, _ = _handle(obj)
        g = bar + cav.side * rng.normal(0, cfg.jitter / 2)
        above = g + np.array([0.0, 0.0, ABOVE])
        ctl.hover(above, GRIP_OPEN)
        ctl.turn_at(above, GRIP_OPEN, max_steps=60)
        ctl.move(lambda: g, GRIP_OPEN, tol=0.004, max_steps=60)
        ctl.hold(GRIP_CLOSE, 12)
        touch = touching(env, fingers, [bar_geom])
        trace.append({"grasp": np.round(g, 4).tolist(), "reached": np.round(ctl.eef, 4).tolist(), "touch": touch})
        if all(touch):
            held = True
            break
        ctl.hold(GRIP_OPEN, 6)
        up = ctl.eef + np.array([0.0, 0.0, ABOVE])
        ctl.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=30)
    info["handle_tries"] = trace
    if not held:
        return Outcome(False, "handle missed", info)

    # lift over the floor, slide in until the near end is INSIDE past the open face, set down
    lift = ctl.eef + np.array([0.0, 0.0, cav.floor + CLEAR_FLOOR - obj.aabb()[0][2]])
    ctl.move(lambda: lift, GRIP_CLOSE, tol=0.006, max_steps=40)
    lo_in, _ = _extent(obj, cav.inward)
    lo_s, hi_s = _extent(obj, cav.side)
    goal = ctl.eef + cav.inward * (cav.front + INSIDE - lo_in) + cav.side * (cav.middle - (lo_s + hi_s) / 2)
    ctl.move(lambda: goal, GRIP_CLOSE, tol=0.005, max_steps=100, speed=0.5)
    down = ctl.eef - np.array([0.0, 0.0, obj.aabb()[0][2] - cav.floor - 0.004])
    ctl.move(lambda: down, GRIP_CLOSE, tol=0.004, max_steps=30)
    ctl.hold(GRIP_OPEN, 8)
    info["placed_near_end"] = round(_extent(obj, cav.inward)[0] - cav.front, 4)
    out = ctl.eef - cav.inward * BACK_OUT
    ctl.move(lambda: out, GRIP_OPEN, tol=0.01, max_steps=40)
    if not done():
        return Outcome(False, "not inside", info)
    ctl.hold(GRIP_OPEN, cfg.settle_after_success)
    return Outcome(bool(done()), "ok" if done() else "undone after release", info)
