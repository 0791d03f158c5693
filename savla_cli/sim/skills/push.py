"""Pushing: slide a movable object over the table to a point, for On sub-goals of a table region
whose object the hand cannot grasp (a plate: wider than the opening, too flat for a rim grasp).

A plate is a thin base inside a raised rim (LIBERO's plate: a 6 cm base box in a ring of rim
boxes, 1.9 cm tall, 11 g). Pushing it, from outside or from inside the rim, tips it (the
fingers ride over the rim), so the hand pinches the rim instead, on the side nearest it, the
fingers closing radially (one inside the rim, one outside) 9 mm above the plate's bottom, and
slides the plate over the table, the pinched side raised 3 mm, its far side still resting.
The path is straight to the region or through one waypoint of a 3 cm grid, whichever keeps
the footprint off the fixtures and shoves other objects least.
"""

from __future__ import annotations

import numpy as np

from savla_cli.geometry import rz
from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.control import GRIP_CLOSE, GRIP_OPEN, Controller, Outcome
from savla_cli.sim.skills.scene import Body, finger_geoms, scene_bodies, touching

TIP_BELOW_SITE = 0.0092  # (m) the fingertips' lowest point below the grip site
RIM_PINCH = 0.004  # (m) fingertips above the object's bottom as they pinch its rim (plate rim: 1.9 cm)
LIFT = 0.003  # (m) the pinched rim is raised this much while sliding (the far side still rests)
SPEED = 0.4  # position action limit while sliding


def pushable_to(env: LiberoEnv, target: str) -> bool:
    """Whether `target` is a region on the table (a site whose parent is the table)."""
    site = env.raw.env.object_sites_dict.get(target)
    parent = getattr(site, "parent_name", None)
    return site is not None and parent not in {**env.raw.env.objects_dict, **env.raw.env.fixtures_dict}


def _footprint(obj: Body) -> float:
    """Radius (m) of the disc about the object's origin that holds its footprint."""
    return float(np.max(np.linalg.norm(obj.corners()[:, :2] - obj.pos[:2], axis=-1)))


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


def _path(env: LiberoEnv, obj: Body, goal_xy: np.ndarray) -> list[np.ndarray]:
    """Waypoints (each (2,)) of the object's path to `goal_xy`: straight, or through one point of
    a 3 cm grid round the object and the goal; of the paths that keep the footprint off the
    fixtures, the one that shoves other objects least (5 mm steps), then the shortest."""
    others = [b for b in scene_bodies(env) if b.name != obj.name]
    movable = [b for b in others if b.name in env.raw.env.objects_dict]
    fixtures = [b for b in others if b.name not in env.raw.env.objects_dict]
    p = obj.pos[:2]
    lo, hi = np.minimum(p, goal_xy) - 0.12, np.maximum(p, goal_xy) + 0.12
    grid = np.stack(
        np.meshgrid(np.arange(lo[0], hi[0], 0.03), np.arange(lo[1], hi[1], 0.03), indexing="ij"), -1
    ).reshape(-1, 2)
    paths = []
    for via in [None, *grid]:
        legs = [(p, goal_xy)] if via is None else [(p, via), (via, goal_xy)]
        if via is not None and min(np.linalg.norm(via - p), np.linalg.norm(goal_xy - via)) < 0.03:
            continue
        blocked = sum(_in_the_way(obj, fixtures, a, b) for a, b in legs)
        shoved = sum(_in_the_way(obj, movable, a, b) for a, b in legs)
        length = sum(float(np.linalg.norm(b - a)) for a, b in legs)
        paths.append((round(blocked / 0.005), round(shoved / 0.005), length, [b for _, b in legs]))
    paths.sort(key=lambda t: t[:3])
    return paths[0][3]


def _rim(obj: Body) -> tuple[float, float]:
    """(radius, top height) of the object's rim: the collision boxes whose centres lie over
    2 cm from its origin (LIBERO's plate: nine boxes in a ring about a base box)."""
    d = obj.env.sim.data._data
    c = obj.pos[:2]
    r = [float(np.linalg.norm(d.geom_xpos[g][:2] - c)) for g in obj.geoms]
    ring = [x for x in r if x > 0.02]
    return (float(np.median(ring)) if ring else _footprint(obj)), float(obj.aabb()[1][2])


def push(ctl: Controller, obj: Body, goal_xy: np.ndarray, *, tol: float, max_steps: int = 360) -> Outcome:
    """Slide `obj` until its origin lies within `tol` (m) of `goal_xy` (2,): pinch its rim on
    the side nearest the hand (closing radially, one finger inside the rim), slide it along
    the path a few mm above the table, release and rise. A miss opens, rises and tries again."""
    env, rng, cfg = ctl.env, ctl.rng, ctl.cfg
    fingers = finger_geoms(env)
    start = len(ctl.actions)
    trace = []

    def unit(v):
        return v / max(np.linalg.norm(v), 1e-9)

    held = False
    for attempt in range(cfg.grasp_tries):
        if ctl.out_of_steps:
            break
        radius, top = _rim(obj)
        lo = obj.aabb()[0]
        side = unit(ctl.eef[:2] - obj.pos[:2]) if attempt == 0 else unit(rng.normal(size=2))
        g = np.append(obj.pos[:2] + side * radius, lo[2] + RIM_PINCH + TIP_BELOW_SITE)
        g[:2] += rng.normal(0, cfg.jitter / 2, 2) * 0.5
        ctl.R_hold = rz((float(np.arctan2(side[1], side[0])) % np.pi) - np.pi / 2) @ ctl.R_home
        above = np.append(g[:2], top + 0.06 + TIP_BELOW_SITE)
        if attempt:
            ctl.hold(GRIP_OPEN, 6)
        ctl.hover(above, GRIP_OPEN)
        ctl.turn_at(above, GRIP_OPEN)
        ctl.move(lambda: g, GRIP_OPEN, tol=0.004, max_steps=50)
        ctl.hold(GRIP_CLOSE, 12)
        touch = touching(env, fingers, obj)
        trace.append({"grasp": np.round(g, 4).tolist(), "reached": np.round(ctl.eef, 4).tolist(), "touch": touch})
        if all(touch):
            held = True
            break
        ctl.hold(GRIP_OPEN, 6)
        up = ctl.eef + np.array([0.0, 0.0, 0.06])
        ctl.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=15)
    if not held:
        return Outcome(False, "rim missed", {"rim_tries": trace})

    waypoints = _path(env, obj, goal_xy)
    z_slide = ctl.eef[2] + LIFT
    for k, target in enumerate(waypoints):
        last_leg = k == len(waypoints) - 1
        stuck, last = 0, obj.pos[:2].copy()
        while len(ctl.actions) - start < max_steps and not ctl.out_of_steps:
            p = obj.pos[:2]
            left = float(np.linalg.norm(target - p))
            if np.linalg.norm(goal_xy - p) < tol * 0.5 or (not last_leg and left < 0.015):
                break
            # the hand moves the way the centre should (the plate may swivel about the pinch)
            step = unit(target - p) * min(left, 0.03)
            ctl.act(np.append(ctl.eef[:2] + step, z_slide), GRIP_CLOSE, speed=SPEED)
            stuck = stuck + 1 if np.linalg.norm(obj.pos[:2] - last) < 2e-4 else 0
            last = obj.pos[:2].copy()
            if stuck > 30:
                break
    ctl.hold(GRIP_OPEN, 8)
    up = ctl.eef + np.array([0.0, 0.0, 0.08])
    ctl.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=30)
    dist = float(np.linalg.norm(goal_xy - obj.pos[:2]))
    ok = dist < tol
    return Outcome(
        ok,
        "ok" if ok else "not pushed there",
        {"rim_tries": trace, "push_path": [np.round(w, 3).tolist() for w in waypoints], "push_left_m": round(dist, 4)},
    )


def _aim(env: LiberoEnv, obj: Body, region: str) -> np.ndarray:
    """The point of the region's inner part (half its half sizes) where the object's footprint
    keeps clearest of other movable objects (up to 2 cm), nearest the centre."""
    site = env.raw.env.object_sites_dict[region]
    half = np.asarray(site.size, dtype=float)[:2] * 0.5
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
