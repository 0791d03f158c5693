"""Pushing: slide a movable object over the table to a point, for On sub-goals of a table region
whose object the hand cannot grasp (a plate: wider than the opening, too flat for a rim grasp).

A plate is a thin base inside a raised rim (LIBERO's plate: a 6 cm base box in a ring of rim
boxes, 1.9 cm tall, 11 g). Pushing it, from outside or from inside the rim, tips it (the
fingers ride over the rim), so the hand pinches the rim instead, the fingers closing radially
(one inside the rim, one outside) 9 mm above the plate's bottom, and slides the plate over the
table, the pinched side raised 3 mm, its far side still resting.

The path is a few straight legs (`_route`: straight, or through one or two points of a grid,
whichever keeps the footprint off the fixtures and shoves other objects least) and the plate
never turns a corner held: sliding it round a turn swivelled it about the pinch until it
tipped or slipped out. Each leg is pinched anew, at the rim's leading point where it can be
(a pull: the plate trails behind the pinch, straight), and a leg whose plate slips out is
pinched again from where it lies. Everything stays within REACH of the robot: farther out the
arm, its elbow straight, sinks and lets the rim go.
"""

from __future__ import annotations

import numpy as np

from savla_cli.geometry.rotations import rz
from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.control import GRIP_CLOSE, GRIP_OPEN, Controller, Outcome
from savla_cli.sim.skills.scene import Body, finger_geoms, scene_bodies, touching

TIP_BELOW_SITE = 0.0092  # (m) the fingertips' lowest point below the grip site
RIM_PINCH = 0.004  # (m) fingertips above the object's bottom as they pinch its rim (plate rim: 1.9 cm)
LIFT = 0.003  # (m) the pinched rim is raised this much while sliding (the far side still rests)
SPEED = 0.4  # position action limit while sliding
LEG_COST = 0.05  # (m) a path's length counts each leg this much longer: the rim is pinched anew
REACH = 0.75  # (m) farthest (horizontally) from the robot's base a pinch may slide the rim to:
# the top-down Panda at 0.78 m, low over the table, has its elbow straight (measured: it sinks and
# lets the rim slip, or stalls at the joint limit as it turns for the next pinch)
PALM = 0.10  # (m) the palm's half length along the closing axis
PALM_ABOVE_SITE = 0.033  # (m) the palm's bottom above the grip site (the fingers below it)
SLIPS = 5  # legs pinched anew after the plate slipped out of the fingers or stuck, at most


def pushable_to(env: LiberoEnv, target: str) -> bool:
    """Whether `target` is a region on the table (a site whose parent is the table)."""
    site = env.raw.env.object_sites_dict.get(target)
    parent = getattr(site, "parent_name", None)
    return site is not None and parent not in {**env.raw.env.objects_dict, **env.raw.env.fixtures_dict}


def _robot_base(env: LiberoEnv) -> np.ndarray:
    """(2,) the robot's base on the table plane."""
    robot = env.raw.env.robots[0]
    return env.sim.data.body_xpos[env.sim.model.body_name2id(robot.robot_model.root_body)][:2].copy()


def _footprint(obj: Body) -> float:
    """Radius (m) of the disc about the object's origin that holds its footprint."""
    return float(np.max(np.linalg.norm(obj.corners()[:, :2] - obj.pos[:2], axis=-1)))


def _leg_depth(obj: Body, bodies: list[Body], starts: np.ndarray, ends: np.ndarray, margin: float = 0.01) -> np.ndarray:
    """(n, m) how deep (m, summed over `bodies` that reach down to the object's height) the
    object's footprint, slid from each of `starts` (n, 2) to each of `ends` (m, 2), comes inside
    `margin` of them, not counting a body it is already moving away from. 0: the slide is clear."""
    radius = _footprint(obj)
    bottom = obj.aabb()[0][2]
    t = np.linspace(0.0, 1.0, 13)[None, None, :, None]
    path = starts[:, None, None, :] + t * (ends[None, :, None, :] - starts[:, None, None, :])  # (n, m, 13, 2)
    depth = np.zeros((len(starts), len(ends)))
    for b in bodies:
        lo, hi = b.aabb()
        if hi[2] < bottom + 0.002 or lo[2] > bottom + 0.05:
            continue
        gap = np.linalg.norm(np.maximum(np.maximum(lo[:2] - path, path - hi[:2]), 0.0), axis=-1) - radius
        closest = gap[..., 1:].min(-1)
        depth += np.where(closest < gap[..., 0] - 0.002, np.maximum(0.0, margin - closest), 0.0)
    return depth


def _route(env: LiberoEnv, obj: Body, region: str) -> list[np.ndarray]:
    """Waypoints (each (2,)) of the object's path into table region `region`, ending on one of a
    7 x 7 grid of aims over the region (within 60 % of its half sizes): straight, or through one
    or two points of a 3 cm grid round the object and the region, each within REACH of the
    robot's base. Of the paths that keep the footprint off the fixtures, the one that shoves
    other objects least (5 mm steps, the aim's neighbours included), then the shortest, each
    leg counted LEG_COST m longer (it is pinched anew) and each aim three times its distance
    from the region's centre (the plate may settle a little off where it is let go)."""
    others = [b for b in scene_bodies(env) if b.name != obj.name]
    movable = [b for b in others if b.name in env.raw.env.objects_dict]
    fixtures = [b for b in others if b.name not in env.raw.env.objects_dict]
    site = env.raw.env.object_sites_dict[region]
    half = np.asarray(site.size, dtype=float)[:2]
    c = env.site_pos(region)[:2]
    f = np.linspace(-0.6, 0.6, 7)
    aims = c + np.stack(np.meshgrid(f, f, indexing="ij"), -1).reshape(-1, 2) * half
    p = obj.pos[:2]
    lo, hi = np.minimum(p, c) - 0.15, np.maximum(p, c) + 0.15
    grid = np.stack(
        np.meshgrid(np.arange(lo[0], hi[0], 0.03), np.arange(lo[1], hi[1], 0.03), indexing="ij"), -1
    ).reshape(-1, 2)
    grid = grid[np.linalg.norm(grid - _robot_base(env), axis=-1) <= REACH]  # the hand reaches the rim there

    def cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(n, m) one scalar per leg ordering (blocked, shoved, length) lexicographically."""
        blocked = np.round(_leg_depth(obj, fixtures, a, b) / 0.005)
        shoved = np.round(_leg_depth(obj, movable, a, b) / 0.005)
        length = np.linalg.norm(b[None] - a[:, None], axis=-1)
        return np.where(length < 0.03, np.inf, blocked * 1e6 + shoved * 1e3 + length + LEG_COST)

    start = p[None]
    off = 3.0 * np.linalg.norm(aims - c, axis=-1)
    tail = cost(grid, aims) + off[None]  # (g, a) via -> aim
    best_tail, tail_aim = tail.min(1), tail.argmin(1)
    direct = cost(start, aims)[0] + off
    first = cost(start, grid)[0]
    two = first + best_tail  # start -> via -> aim
    three = first[:, None] + cost(grid, grid) + best_tail[None]  # start -> via1 -> via2 -> aim
    options = [
        (direct.min(), lambda: [aims[direct.argmin()]]),
        (two.min(), lambda: [grid[two.argmin()], aims[tail_aim[two.argmin()]]]),
    ]
    i, j = np.unravel_index(np.argmin(three), three.shape)
    options.append((three[i, j], lambda: [grid[i], grid[j], aims[tail_aim[j]]]))
    return min(options, key=lambda o: o[0])[1]()


def _rim(obj: Body) -> tuple[float, float]:
    """(radius, top height) of the object's rim: the collision boxes whose centres lie over
    2 cm from its origin (LIBERO's plate: nine boxes in a ring about a base box)."""
    d = obj.env.sim.data._data
    c = obj.pos[:2]
    r = [float(np.linalg.norm(d.geom_xpos[g][:2] - c)) for g in obj.geoms]
    ring = [x for x in r if x > 0.02]
    return (float(np.median(ring)) if ring else _footprint(obj)), float(obj.aabb()[1][2])


def _unit(v: np.ndarray) -> np.ndarray:
    """`v` scaled to length 1 (a zero vector stays zero)."""
    return v / max(float(np.linalg.norm(v)), 1e-9)


def _pinch(ctl: Controller, obj: Body, side: np.ndarray) -> dict:
    """Pinch the object's rim at the point `side` (2, unit) from its origin, the fingers closing
    radially 9 mm above its bottom (one inside the rim, one outside); the trace of the try, with
    "touch" both fingers' contact after closing. A miss is left open for the caller."""
    env, rng, cfg = ctl.env, ctl.rng, ctl.cfg
    radius, top = _rim(obj)
    lo = obj.aabb()[0]
    g = np.append(obj.pos[:2] + side * radius, lo[2] + RIM_PINCH + TIP_BELOW_SITE)
    g[:2] += rng.normal(0, cfg.jitter / 2, 2) * 0.5
    ctl.R_hold = rz((float(np.arctan2(side[1], side[0])) % np.pi) - np.pi / 2) @ ctl.R_home
    above = np.append(g[:2], top + 0.06 + TIP_BELOW_SITE)
    ctl.hover(above, GRIP_OPEN)
    ctl.turn_at(above, GRIP_OPEN)
    ctl.move(lambda: g, GRIP_OPEN, tol=0.004, max_steps=50)
    ctl.hold(GRIP_CLOSE, 12)
    touch = touching(env, finger_geoms(env), obj)
    return {"grasp": np.round(g, 4).tolist(), "reached": np.round(ctl.eef, 4).tolist(), "touch": touch}


def _pinch_side(env: LiberoEnv, obj: Body, target: np.ndarray, base: np.ndarray, again: int = 0) -> np.ndarray:
    """(2,) unit direction from the object's origin to the rim point to pinch for the straight leg
    to `target`: the leading point (a pull), else the first of 45 degrees off it, the trailing
    point (a push), 135 and 90 degrees off, whose pinch stays within REACH of the robot's `base`
    at both ends of the leg and whose palm (PALM m along the closing axis, which is radial, 7 cm
    across), swept along the leg, clears every other body that rises above the palm's bottom.
    `again`: how often this leg's pinch missed or slipped already; each time the next of those
    that qualify is taken (the same pinch tends to miss the same way). If none qualifies, the
    clear one nearest the robot, else the nearest."""
    p = obj.pos[:2]
    ahead = _unit(target - p)
    radius = _rim(obj)[0]
    palm_bottom = obj.aabb()[0][2] + RIM_PINCH + TIP_BELOW_SITE + PALM_ABOVE_SITE
    boxes = [b.aabb() for b in scene_bodies(env) if b.name != obj.name]
    boxes = [(lo[:2], hi[:2]) for lo, hi in boxes if hi[2] > palm_bottom]
    fits, rest = [], []
    for turn in (0.0, 45.0, -45.0, 180.0, 135.0, -135.0, 90.0, -90.0):
        side = rz(np.radians(turn))[:2, :2] @ ahead
        ends = [p + side * radius, target + side * radius]
        far = max(float(np.linalg.norm(e - base)) for e in ends)
        across = np.array([-side[1], side[0]])
        palm = [e + side * u * PALM + across * v * 0.035 for e in ends for u in (-1, 1) for v in (-1, 1)]
        lo_p, hi_p = np.min(palm, 0), np.max(palm, 0)
        clear = all(np.any(hi_p < lo) or np.any(lo_p > hi) for lo, hi in boxes)
        if clear and far <= REACH:
            fits.append(side)
        rest.append((not clear, far, side))
    if not fits:  # none qualifies: the clear one that reaches least far, else the least far
        return min(rest, key=lambda r: r[:2])[2]
    return fits[again % len(fits)]


def _let_go(ctl: Controller) -> None:
    """Open the hand and rise 6 cm."""
    ctl.hold(GRIP_OPEN, 8)
    up = ctl.eef + np.array([0.0, 0.0, 0.06])
    ctl.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=20)


def push(ctl: Controller, obj: Body, waypoints: list[np.ndarray], done, *, tol: float, max_steps: int = 540) -> Outcome:
    """Slide `obj` along `waypoints` (each (2,)) until its origin lies within `tol` (m) of the
    last, one straight leg at a time: pinch the rim (`_pinch_side`: its leading point where it
    can, so that the plate trails behind the pinch), slide it a few mm above the table, let go
    and rise. A leg whose pinch misses, or whose plate slips out of the fingers (or sticks), is
    pinched again from where the plate lies. It ends early once `done()` (the sub-goal) holds
    with the hand open."""
    env, cfg = ctl.env, ctl.cfg
    fingers = finger_geoms(env)
    start = len(ctl.actions)
    trace = []
    goal_xy = waypoints[-1]
    base = _robot_base(env)
    leg, misses, slips, again = 0, 0, 0, 0  # again: this leg's misses and slips

    def budget() -> bool:
        return len(ctl.actions) - start < max_steps and not ctl.out_of_steps

    while leg < len(waypoints) and misses < cfg.grasp_tries and slips < SLIPS and budget():
        target = waypoints[leg]
        last_leg = leg == len(waypoints) - 1
        t = _pinch(ctl, obj, _pinch_side(env, obj, target, base, again))
        trace.append(t)
        if not all(t["touch"]):
            misses, again = misses + 1, again + 1
            _let_go(ctl)
            continue
        z_slide = ctl.eef[2] + LIFT
        stuck, last, slipped = 0, obj.pos[:2].copy(), False
        while budget():
            p = obj.pos[:2]
            left = float(np.linalg.norm(target - p))
            if np.linalg.norm(goal_xy - p) < tol * 0.25 or (not last_leg and left < 0.015):
                break
            # the hand moves the way the centre should (a pull straightens the plate behind it)
            step = _unit(target - p) * min(left, 0.03)
            ctl.act(np.append(ctl.eef[:2] + step, z_slide), GRIP_CLOSE, speed=SPEED)
            stuck = stuck + 1 if np.linalg.norm(obj.pos[:2] - last) < 2e-4 else 0
            last = obj.pos[:2].copy()
            if not any(touching(env, fingers, obj)) or stuck > 30:
                slipped = True
                break
        t["pulled_to"] = np.round(obj.pos[:2], 4).tolist()
        _let_go(ctl)
        if done():
            break
        if slipped:
            slips, again = slips + 1, again + 1
            continue
        leg, again = leg + 1, 0
    dist = float(np.linalg.norm(goal_xy - obj.pos[:2]))
    ok = dist < tol or bool(done())
    return Outcome(
        ok,
        "ok"
        if ok
        else ("rim missed" if misses >= cfg.grasp_tries else "slipped" if slips >= SLIPS else "not pushed there"),
        {"rim_tries": trace, "push_path": [np.round(w, 3).tolist() for w in waypoints], "push_left_m": round(dist, 4)},
    )


def push_to_region(ctl: Controller, obj_name: str, region: str, done) -> Outcome:
    """On(obj, region) for a table region: push the object's origin to a clear point of it
    (`_route`'s aim)."""
    env = ctl.env
    site = env.raw.env.object_sites_dict[region]
    half = np.asarray(site.size, dtype=float)[:2]
    obj = Body(env, obj_name)
    out = push(ctl, obj, _route(env, obj, region), done, tol=float(min(half)) * 0.4)
    if not done():
        return Outcome(False, out.reason if not out.ok else "not on the region", out.info)
    ctl.hold(GRIP_OPEN, ctl.cfg.settle_after_success)
    return Outcome(bool(done()), "ok" if done() else "moved off the region", out.info)
