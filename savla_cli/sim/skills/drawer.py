"""Drawers: grasp a drawer's handle bar and slide the drawer open or shut, for Open/Close
sub-goals of a drawer region (a region site with a slide joint, like the wooden cabinet's).

The hand cannot hook the bar from above: the slot between bar and drawer front (1.6 cm) is
narrower than a finger, and the 20 cm palm would hit the cabinet face or the handle above. So
the hand turns horizontal, points at the front (pitched 10 degrees down so the lower end of the
palm clears low objects in front of the cabinet, like the plate), straddles the bar with the
fingers above and below it, closes, and moves along the slide axis, the goal following the bar
a little ahead of it, until the joint reaches its target; then it opens and backs off. Shutting
needs no grasp: the hand, fingers closed and leaning in, pushes the bar in (`push_shut`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.control import GRIP_CLOSE, GRIP_OPEN, Controller, Outcome
from savla_cli.sim.skills.scene import Body, finger_geoms, hand_volume, touching

PITCH_DEG = 10.0  # fingers pointing this much below horizontal, into the drawer front
STANDOFF = 0.10  # (m) pre-grasp distance back along the approach axis
LEAD = 0.012  # (m) how far ahead of the bar the hand's goal runs while it slides the drawer
PUSH_OUT = 0.025  # (m) fingertips out from the bar's front as the hand sets down to push a drawer shut
PUSH_LEAD = 0.03  # (m) how far past the bar the hand's goal runs while it pushes
PUSH_TILT_DEG = 30.0  # the pushing hand's fingers lean this much from vertical towards the cabinet
PUSH_BELOW = 0.004  # (m) the pushing hand's lowest point below the bar's middle


def _region_joint(env: LiberoEnv, name: str) -> int | None:
    """Model id of the slide joint that moves region site `name`, or None."""
    site = env.raw.env.object_sites_dict.get(name)
    joints = getattr(site, "joints", None) or []
    if len(joints) != 1:
        return None
    import mujoco

    j = env.sim.model.joint_name2id(joints[0])
    return j if env.sim.model._model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE else None


def is_drawer(env: LiberoEnv, name: str) -> bool:
    """Whether `name` is a region that a drawer's slide joint carries (where Open/Close apply)."""
    return _region_joint(env, name) is not None


@dataclass
class Drawer:
    """A drawer region's slide joint, its handle bar and the joint values that open / shut it."""

    env: LiberoEnv
    joint: int
    body: int
    bar: int  # geom id of the handle bar: the drawer geom farthest out along the opening direction
    q_open: float  # a joint value inside LIBERO's open range
    q_shut: float  # a joint value inside LIBERO's closed range
    box: Body | None = None  # the drawer's own geoms

    @classmethod
    def of_region(cls, env: LiberoEnv, name: str) -> Drawer:
        raw = env.raw.env
        j = _region_joint(env, name)
        art = raw.get_object(raw.object_sites_dict[name].parent_name).object_properties["articulation"]
        m = env.sim.model._model
        body = int(m.jnt_bodyid[j])
        probe = cls(
            env, j, body, -1, float(np.mean(art["default_open_ranges"])), float(max(art["default_close_ranges"]))
        )
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and (m.geom_contype[g] or m.geom_conaffinity[g])]
        d = env.sim.data._data
        probe.box = Body(env, name, body=m.body(body).name)
        probe.bar = max(
            geoms,
            key=lambda g: float((d.geom_xpos[g] + d.geom_xmat[g].reshape(3, 3) @ m.geom_aabb[g][:3]) @ probe.opening),
        )
        return probe

    @property
    def q(self) -> float:
        return float(self.env.sim.data.qpos[self.env.sim.model._model.jnt_qposadr[self.joint]])

    @property
    def axis(self) -> np.ndarray:
        """(3,) world direction the drawer moves as the joint value grows."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        return d.xmat[self.body].reshape(3, 3) @ m.jnt_axis[self.joint]

    @property
    def opening(self) -> np.ndarray:
        """(3,) world direction the drawer slides out (LIBERO's open range lies below the closed one)."""
        return -self.axis if self.q_open < self.q_shut else self.axis

    def drop_point(self, region: str) -> np.ndarray:
        """(3,) where to set an object down in the open drawer: the region's floor, 1 cm out
        from its centre (the back of the drawer stays under the cabinet's top)."""
        site = self.env.raw.env.object_sites_dict[region]
        R = self.env.sim.data.site_xmat[self.env.sim.model.site_name2id(region)].reshape(3, 3)
        p = self.env.site_pos(region) + 0.01 * self.opening
        p[2] -= (np.abs(R) @ np.asarray(site.size, dtype=float))[2]
        return p

    def reach_out(self) -> float:
        """How far (m) the drawer reaches along `opening`: its outermost point's coordinate."""
        return float(np.max(self.box.corners() @ self.opening))

    def bar_box(self) -> tuple[np.ndarray, np.ndarray]:
        """World centre (3,) and half extents (3,) of the handle bar."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        R = d.geom_xmat[self.bar].reshape(3, 3)
        return d.geom_xpos[self.bar] + R @ m.geom_aabb[self.bar][:3], np.abs(R) @ m.geom_aabb[self.bar][3:]


def _grasp_frame(ctl: Controller, out: np.ndarray, along: np.ndarray) -> np.ndarray:
    """Grip-site frame (3, 3) pointing the fingers at the front (approach a = -out pitched
    down), closing across the bar (long axis `along`), of the two the one nearer the hand now."""
    p = np.radians(PITCH_DEG)
    a = -out * np.cos(p) - np.array([0.0, 0.0, np.sin(p)])
    a /= np.linalg.norm(a)
    c = np.cross(a, along)
    c /= np.linalg.norm(c)
    now = ctl.R_site
    frames = [np.stack([s * c, np.cross(a, s * c), a], 1) for s in (1.0, -1.0)]
    return max(frames, key=lambda R: np.trace(R.T @ now))


def _push_frame(out: np.ndarray, along: np.ndarray) -> np.ndarray:
    """Grip-site frame (3, 3) for pushing a drawer shut: the fingers closing along the bar
    (the palm's long side along the front) and pointing down, leaning `PUSH_TILT_DEG` towards
    the cabinet, so that the palm stays out from the faces and handles above the drawer."""
    t = np.radians(PUSH_TILT_DEG)
    a = np.array([0.0, 0.0, -np.cos(t)]) - out * np.sin(t)
    x = along / np.linalg.norm(along)
    return np.stack([x, np.cross(a, x), a], 1)


def push_shut(ctl: Controller, dr: Drawer, done) -> Outcome:
    """Shut an open drawer by pushing its handle bar: the hand, fingers closed and leaning in
    (`_push_frame`), sets its lowest part down `PUSH_OUT` m out from the bar, just below the
    bar's middle, and moves in along the slide axis, its goal `PUSH_LEAD` m past the contact,
    until the joint is shut. No grasp: a low drawer's bar (the bottom one, 4.6 cm over the
    table) leaves no room for the lower finger of a horizontal hand; an upright hand's 20 cm
    palm (or its 6 cm side) meets the handles above before the drawer is in."""
    q_goal = dr.q_shut
    out = dr.opening
    along = np.array([-out[1], out[0], 0.0])
    R_site = _push_frame(out, along)
    pts = hand_volume(ctl.env, opening=0.0) @ R_site.T  # world offsets from the grip site, fingers shut
    low = pts[pts[:, 2] < pts[:, 2].min() + 0.012]
    reach_in = float(np.max(low @ -out))  # how far the hand's lowest part reaches in past the site
    centre, half = dr.bar_box()
    face = float(half @ np.abs(out))  # the bar's outer face out from its centre

    def contact(gap: float) -> np.ndarray:
        p = dr.bar_box()[0] + out * (face + reach_in + gap)
        p[2] = centre[2] - PUSH_BELOW - float(pts[:, 2].min())
        return p

    ctl.hold_site(R_site)
    start = contact(PUSH_OUT)
    above = start + np.array([0.0, 0.0, 0.10])
    ctl.hover(above, GRIP_CLOSE)
    ctl.turn_at(above, GRIP_CLOSE, max_steps=40)
    ctl.move(lambda: start, GRIP_CLOSE, tol=0.006, max_steps=60)
    q0 = dr.q
    for _ in range(150):
        if ctl.out_of_steps or done():
            break
        ctl.act(contact(-PUSH_LEAD), GRIP_CLOSE, speed=0.5)
    info = {"pushed_from_q": round(q0, 4), "q": round(dr.q, 4), "q_goal": round(q_goal, 4)}
    ctl.retreat(out * 0.05)
    if not done():
        return Outcome(False, "drawer not shut", info)
    ctl.hold(GRIP_OPEN, ctl.cfg.settle_after_success)
    return Outcome(bool(done()), "ok" if done() else "drawer opened again", info)


def move_drawer(ctl: Controller, region: str, to: str, done) -> Outcome:
    """Open (`to="open"`, by the handle) or shut (`to="close"`, `push_shut`) the drawer of
    `region`; `done()` is the sub-goal."""
    env, rng, cfg = ctl.env, ctl.rng, ctl.cfg
    dr = Drawer.of_region(env, region)
    if to == "close":
        return push_shut(ctl, dr, done)
    q_goal = dr.q_open if to == "open" else dr.q_shut
    fingers = finger_geoms(env)
    drawer_geoms = [g for g in range(env.sim.model._model.ngeom) if env.sim.model._model.geom_bodyid[g] == dr.body]
    out = dr.opening
    trace = []
    held = False
    for attempt in range(cfg.grasp_tries):
        if ctl.out_of_steps:
            break
        centre, half = dr.bar_box()
        along = np.array([-out[1], out[0], 0.0])  # horizontal, along the front
        R_site = _grasp_frame(ctl, out, along)
        a = R_site[:, 2]
        g = centre + along * rng.normal(0, cfg.jitter)  # jitter only along the bar
        pre = g - a * STANDOFF
        above = pre + np.array([0.0, 0.0, 0.08])
        ctl.hold_site(R_site)
        if attempt:
            ctl.move(lambda: ctl.eef - a * 0.06, GRIP_OPEN, tol=0.01, max_steps=20)
        ctl.move(lambda: above, GRIP_OPEN, tol=0.01)
        ctl.turn_at(above, GRIP_OPEN, max_steps=40)
        ctl.move(lambda: pre, GRIP_OPEN, tol=0.006)
        ctl.move(lambda: g, GRIP_OPEN, tol=0.004, max_steps=60)
        reached = ctl.eef
        ctl.hold(GRIP_CLOSE, 12)
        touch = touching(env, fingers, drawer_geoms)
        trace.append(
            {
                "grasp": np.round(g, 4).tolist(),
                "reached": np.round(reached, 4).tolist(),
                "touch": touch,
                "q": round(dr.q, 4),
            }
        )
        if all(touch):
            held = True
            break
        ctl.hold(GRIP_OPEN, 6)
    if not held:
        return Outcome(False, "handle missed", {"handle_tries": trace})

    # --- slide: the goal runs LEAD ahead of the grasped bar until the joint reaches q_goal
    grip_offset = ctl.eef - dr.bar_box()[0]

    def ahead() -> np.ndarray:
        rest = (q_goal - dr.q) * dr.axis
        n = np.linalg.norm(rest)
        return dr.bar_box()[0] + grip_offset + (rest if n <= LEAD else rest * LEAD / n)

    for _ in range(120):
        if ctl.out_of_steps or abs(dr.q - q_goal) < 0.004:
            break
        ctl.act(ahead(), GRIP_CLOSE)
    trace[-1]["q_slid"] = round(dr.q, 4)
    ctl.hold(GRIP_OPEN, 8)
    back = ctl.eef - a * 0.08
    ctl.move(lambda: back, GRIP_OPEN, tol=0.01, max_steps=30)
    info = {"handle_tries": trace}
    if not done():
        return Outcome(False, "drawer not moved far enough", info)
    ctl.hold(GRIP_OPEN, cfg.settle_after_success)
    return Outcome(bool(done()), "ok" if done() else "drawer moved back", info)
