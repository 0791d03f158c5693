"""Pushing: slide a movable object over the table to a point, for On sub-goals of a table region
whose object the hand cannot grasp (a plate: wider than the opening, too flat for a rim).

The open hand, pointing down, cups the object's back between its two fingertips, a few mm
above the table (two contacts 8 cm apart: the object cannot slip out sideways), and walks
it along a path of straight legs. A leg starts where the hand can set down behind the object
without touching anything else (the hand may lean forward, palm over the object, to clear a
cabinet behind it); the path keeps the object off the fixtures and shoves other objects as
little as it can. Closed loop: every step the hand's goal is the cup's place behind the object
for the leg's direction, a little ahead, so the object's drift is taken up as it goes.
"""

from __future__ import annotations

import numpy as np

from savla_cli.geometry import axis_angle_to_matrix, rz
from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.control import GRIP_OPEN, Controller, Outcome
from savla_cli.sim.skills.pick_place import _collisions
from savla_cli.sim.skills.scene import Body, hand_volume, obstacle_boxes, scene_bodies

TIP_BELOW_SITE = 0.0092  # (m) the fingertips' lowest point below the grip site
CUP = 0.08  # (m) pad-to-pad opening of the cupping hand (fully open)
PUSH_HEIGHT = 0.007  # (m) fingertips above the object's bottom while pushing
LEAD = 0.015  # (m) how far ahead of the cup's place the hand's goal lies
SET_BACK = 0.012  # (m) the hand sets down this far behind its cup, then moves in
OFF_CUP = 0.025  # (m) distance from the cup's place at which the hand sets down again
SPEED = 0.5  # position action limit while pushing
MAX_LEGS = 6
TILTS_DEG = (0.0, 15.0, 30.0)  # leans of the hand tried, palm forward over the object
MAX_PLANS = 40  # fixture-free paths whose set-downs a plan checks before it gives up
STUCK_STEPS = 15  # pushing steps without the object moving 3 mm that end a leg


def pushable_to(env: LiberoEnv, target: str) -> bool:
    """Whether `target` is a region on the table (a site whose parent is the table)."""
    site = env.raw.env.object_sites_dict.get(target)
    parent = getattr(site, "parent_name", None)
    return site is not None and parent not in {**env.raw.env.objects_dict, **env.raw.env.fixtures_dict}


def _footprint(obj: Body) -> float:
    """Radius (m) of the disc about the object's origin that holds its footprint."""
    return float(np.max(np.linalg.norm(obj.corners()[:, :2] - obj.pos[:2], axis=-1)))


def _cup_back(obj: Body) -> float:
    """How far (m) behind the object's origin the grip site sits when the fingertips, CUP
    apart, touch its edge (a disc of the footprint's radius)."""
    r = _footprint(obj)
    return float(np.sqrt(max(r**2 - (CUP / 2) ** 2, 0.0)))


def _pusher_frame(ctl: Controller, u: np.ndarray, tilt_deg: float = 0.0) -> np.ndarray:
    """Hand orientation (R_hold): pointing down with the closing axis across u (of the two
    turns the smaller), then leant forward by `tilt_deg` (palm over the object; the
    fingertips stay where they push)."""
    phi = (float(np.arctan2(u[1], u[0])) + np.pi / 2) % np.pi - np.pi / 2
    R = rz(phi) @ ctl.R_home
    if tilt_deg:
        w = np.array([-u[1], u[0], 0.0])  # horizontal, across u
        for sign in (1.0, -1.0):
            R_t = axis_angle_to_matrix(sign * np.radians(tilt_deg) * w) @ R
            if (R_t @ ctl.site_in_hand)[:2, 2] @ u < 0:  # fingers point back, palm leans forward
                return R_t
    return R


def _swept(points: np.ndarray, rise: float, step: float = 0.01) -> np.ndarray:
    """Site-frame points copied upwards (site -z) every `step` up to `rise` (m)."""
    return np.concatenate([points - np.array([0.0, 0.0, h]) for h in np.arange(0.0, rise + step, step)])


def _in_the_way(obj: Body, bodies: list[Body], start: np.ndarray, end: np.ndarray, margin: float = 0.01) -> float:
    """How deep (m, summed over `bodies` that reach down to the object's height) the object's
    footprint, slid start -> end, comes inside `margin` of them, not counting a body it is
    already moving away from. 0 means the slide is clear."""
    radius = _footprint(obj)
    bottom = obj.aabb()[0][2]
    path = start + np.linspace(0.0, 1.0, 25)[:, None] * (end - start)
    depth = 0.0
    for b in bodies:
        lo, hi = b.aabb()
        if hi[2] < bottom + 0.002 or lo[2] > bottom + 0.05:
            continue
        gap = np.linalg.norm(np.maximum(np.maximum(lo[:2] - path, path - hi[:2]), 0.0), axis=-1) - radius
        if gap[1:].min() < gap[0] - 0.002:
            depth += max(0.0, margin - float(gap[1:].min()))
    return depth


class _Pusher:
    """The cupping hand for one object: where it sets down and whether it fits there."""

    def __init__(self, ctl: Controller, obj: Body):
        self.ctl, self.obj = ctl, obj
        lo, hi = obj.aabb()
        self.z_push = lo[2] + PUSH_HEIGHT + TIP_BELOW_SITE  # grip-site height while pushing
        self.z_clear = hi[2] + 0.05 + TIP_BELOW_SITE
        others = [b for b in scene_bodies(ctl.env) if b.name != obj.name]
        self.movable = [b for b in others if b.name in ctl.env.raw.env.objects_dict]
        self.fixtures = [b for b in others if b.name not in ctl.env.raw.env.objects_dict]
        self.boxes = obstacle_boxes(others)
        self.cloud = _swept(hand_volume(ctl.env, opening=CUP, step=0.012), self.z_clear - self.z_push)

    def site(self, at: np.ndarray, u: np.ndarray, tilt: float, back: float = 0.0) -> np.ndarray:
        """Grip-site goal (3,) cupping the object (origin at `at`) to push along u, `back` m behind."""
        tip = np.append(at - u * (_cup_back(self.obj) + back), self.z_push - TIP_BELOW_SITE)
        return tip - (_pusher_frame(self.ctl, u, tilt) @ self.ctl.site_in_hand)[:, 2] * TIP_BELOW_SITE

    def set_down_tilt(self, at: np.ndarray, u: np.ndarray) -> float | None:
        """The smallest lean of TILTS_DEG at which the hand, set down SET_BACK behind its cup
        and swept up to the clearance height, enters no other body; None if none."""
        for tilt in TILTS_DEG:
            R_site = _pusher_frame(self.ctl, u, tilt) @ self.ctl.site_in_hand
            if not _collisions(self.site(at, u, tilt, back=SET_BACK) + self.cloud @ R_site.T, self.boxes):
                return tilt
        return None

    def plan(self, goal_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The next leg (direction u, its end, the hand's lean) of the best path to the goal:
        straight, or through a waypoint of a 3 cm grid round the object and goal. A path keeps
        the object's footprint off the fixtures and lets the hand set down behind it for each
        leg; of those the one that shoves other objects least deep (5 mm steps), then the
        shortest. None if none is found."""
        obj = self.obj
        p = obj.pos[:2]

        def unit(v):
            return v / max(np.linalg.norm(v), 1e-9)

        lo, hi = np.minimum(p, goal_xy) - 0.12, np.maximum(p, goal_xy) + 0.12
        grid = np.stack(np.meshgrid(np.arange(lo[0], hi[0], 0.03), np.arange(lo[1], hi[1], 0.03), indexing="ij"),
                        -1).reshape(-1, 2)
        paths = []
        if not _in_the_way(obj, self.fixtures, p, goal_xy):
            paths.append((_in_the_way(obj, self.movable, p, goal_xy), float(np.linalg.norm(goal_xy - p)), None))
        for via in grid:
            if min(np.linalg.norm(via - p), np.linalg.norm(goal_xy - via)) < 0.03:
                continue
            if _in_the_way(obj, self.fixtures, p, via) or _in_the_way(obj, self.fixtures, via, goal_xy):
                continue
            shoved = _in_the_way(obj, self.movable, p, via) + _in_the_way(obj, self.movable, via, goal_xy)
            paths.append((shoved, float(np.linalg.norm(via - p) + np.linalg.norm(goal_xy - via)), via))
        paths.sort(key=lambda t: (round(t[0] / 0.005), t[1]))
        for _, _, via in paths[:MAX_PLANS]:
            first = goal_xy if via is None else via
            tilt = self.set_down_tilt(p, unit(first - p))
            if tilt is None:
                continue
            if via is not None and self.set_down_tilt(via, unit(goal_xy - via)) is None:
                continue
            return unit(first - p), first, tilt
        return None


def push(ctl: Controller, obj: Body, goal_xy: np.ndarray, *, tol: float, max_steps: int = 320) -> Outcome:
    """Push `obj` until its origin lies within `tol` (m) of `goal_xy` (2,): plan a leg, set
    down behind the object, push until it passes the leg's end (or stops moving, or leaves
    the cup), lift, plan the next."""
    pusher = _Pusher(ctl, obj)
    legs, start, reason = 0, len(ctl.actions), "not pushed there"
    while len(ctl.actions) - start < max_steps and not ctl.out_of_steps:
        if np.linalg.norm(goal_xy - obj.pos[:2]) < tol:
            break
        if legs >= MAX_LEGS:
            break
        leg = pusher.plan(goal_xy)
        if leg is None:
            reason = "no free side to push from"
            break
        u, end, tilt = leg
        legs += 1
        ctl.R_hold = _pusher_frame(ctl, u, tilt)
        behind = pusher.site(obj.pos[:2], u, tilt, back=SET_BACK)
        ctl.move(lambda: np.array([*ctl.eef[:2], max(ctl.eef[2], pusher.z_clear)]), GRIP_OPEN, tol=0.01, max_steps=30)
        ctl.move(lambda: np.array([*behind[:2], pusher.z_clear]), GRIP_OPEN, tol=0.01)
        ctl.move(lambda: behind, GRIP_OPEN, tol=0.006, max_steps=40)
        moved = (len(ctl.actions), obj.pos[:2].copy())
        while len(ctl.actions) - start < max_steps and not ctl.out_of_steps:
            p = obj.pos[:2]
            e = end - p
            if np.linalg.norm(goal_xy - p) < tol or e @ u <= 0.005:
                break
            w = e / np.linalg.norm(e)  # steer through the object's centre at the leg's end
            cup = pusher.site(p, w, tilt)
            if np.linalg.norm(p - moved[1]) > 0.003:
                moved = (len(ctl.actions), p.copy())
            if np.linalg.norm(ctl.eef - cup) > OFF_CUP + 0.02 or len(ctl.actions) - moved[0] > STUCK_STEPS:
                break
            ctl.act(cup + np.append(w * LEAD, 0.0), GRIP_OPEN, speed=SPEED)
        ctl.move(lambda: np.array([*ctl.eef[:2], pusher.z_clear]), GRIP_OPEN, tol=0.01, max_steps=30)
    dist = float(np.linalg.norm(goal_xy - obj.pos[:2]))
    ok = dist < tol
    return Outcome(ok, "ok" if ok else reason, {"push_legs": legs, "push_left_m": round(dist, 4)})


def _aim(env: LiberoEnv, obj: Body, region: str) -> np.ndarray:
    """The point of the region's inner part (80 % of its half sizes) where the object's
    footprint keeps clearest of other movable objects (up to 2 cm), nearest the centre."""
    site = env.raw.env.object_sites_dict[region]
    half = np.asarray(site.size, dtype=float)[:2] * 0.8
    c = env.site_pos(region)[:2]
    radius = _footprint(obj)
    boxes = [b.aabb() for b in scene_bodies(env) if b.name != obj.name and b.name in env.raw.env.objects_dict]
    best = None
    for fx in np.linspace(-1, 1, 5):
        for fy in np.linspace(-1, 1, 5):
            q = c + half * np.array([fx, fy])
            gaps = [np.linalg.norm(np.maximum(np.maximum(lo[:2] - q, q - hi[:2]), 0.0)) - radius for lo, hi in boxes]
            clear = min(min(gaps, default=1.0), 0.02)
            key = (-round(clear, 3), float(np.hypot(fx, fy)))
            if best is None or key < best[0]:
                best = (key, q)
    return best[1]


def push_to_region(ctl: Controller, obj_name: str, region: str, done) -> Outcome:
    """On(obj, region) for a table region: push the object's origin to a clear point of it."""
    env = ctl.env
    site = env.raw.env.object_sites_dict[region]
    half = np.asarray(site.size, dtype=float)[:2]
    obj = Body(env, obj_name)
    out = push(ctl, obj, _aim(env, obj, region), tol=float(min(half)) * 0.4)
    if not done():
        return Outcome(False, out.reason if not out.ok else "not on the region", out.info)
    ctl.hold(GRIP_OPEN, ctl.cfg.settle_after_success)
    return Outcome(bool(done()), "ok" if done() else "moved off the region", out.info)
