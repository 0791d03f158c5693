"""Pick and place: grasp a movable object and put it in or on a target (an object, a fixture or
a region site), for In/On sub-goals whose object the hand can grasp.

Grasps: candidates (hand yaw, whole-object or rim grasp, open or pre-shaped fingers) are ranked
by how much of the gripper's collision volume, swept down to the grasp, would enter other
objects or fixtures (a bowl in an open drawer needs the fingers pre-closed to fit between the
bowl and the drawer walls). A grasp counts when both fingers touch the object after closing and
after a short lift that raised it; on a miss the hand opens, rises and tries the next candidate
(`ExpertConfig.grasp_tries`). An object too wide for the opening and closed on top (a moka pot)
is grasped by one of its parts (its handle) instead of a rim.

Except for the tasks the pick-and-place expert made before the skills (`ExpertConfig.pick_place_v2`,
which keeps their demos as they were), the candidates are ranked with the gripper's convex hulls
rather than its boxes, may slide along a long object (a flat box between tall cartons), and the
hand first rises clear of what it is over (the basket it just filled) before moving to a grasp.
There, too, a rim beside another part of the object (a mug's handle) ranks after the other rims,
a part grasp closes across the part's narrowest width, a grasp counts once both fingers touch
after the lift, several objects put On one surface region are spread over it, and an object that
fits a tight compartment only turned (a book, the caddy's back compartment) is turned to fit and
goes in leaning.
"""

from __future__ import annotations

import numpy as np

from savla_cli.geometry.rotations import axis_angle_to_matrix, rz
from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.control import GRIP_CLOSE, GRIP_OPEN, Controller, Outcome
from savla_cli.sim.skills.drawer import Drawer, is_drawer, move_drawer
from savla_cli.sim.skills.scene import Body, finger_geoms, hand_volume, obstacle_boxes, scene_bodies, touching

OPENING = 0.066  # widest object (m) the 7.7 cm Panda opening grasps with margin
RIM_OPENING = 0.045  # pad-to-pad opening (m) a rim grasp pre-shapes to, for tight spots
RIM_MIN_HEIGHT = 0.035  # an object flatter than this (m) has no rim to pinch
SLIDES = (0.0, 0.015, -0.015, 0.025, -0.025)  # (m) grasp points along a long object (unless ExpertConfig.pick_place_v2)
SLIDE_END = 0.012  # (m) a slid grasp keeps the fingers this far in from the object's end
OUT_OF = 0.05  # (m) grip site above the top of what the hand is over before it moves to a grasp
LEAN = np.radians(22)  # an object put in a tight compartment goes in leaning this much over its lower wall
PART_WIDTH = 0.03  # widest part (m) of an object a part grasp closes across (a moka pot's handle: 1.3 cm)


def _box_points(lo: np.ndarray, hi: np.ndarray, step: float = 0.012) -> np.ndarray:
    """Points on the surface of the axis-aligned box [lo, hi], about `step` apart."""
    axes = [np.linspace(a, b, max(2, int(np.ceil((b - a) / step)) + 1)) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    on_face = np.any(np.isclose(grid, lo) | np.isclose(grid, hi), -1)
    return grid[on_face]


class HandModel:
    """The gripper's collision volume as points in the grip-site frame (fingers open), measured
    from the sim: the hand box and the two finger boxes, the latter movable along the closing
    axis (site x) for a pre-shaped opening."""

    def __init__(self, env: LiberoEnv, R_site_home: np.ndarray, fine: bool = False):
        self.env, self.fine, self._fine = env, fine, {}
        m, d = env.sim.model._model, env.sim.data._data
        robot = env.raw.env.robots[0]
        site = robot.eef_site_id
        p, Rs = d.site_xpos[site], d.site_xmat[site].reshape(3, 3)
        self.R_site = R_site_home.copy()  # the grip-site frame of the hand pointing down
        finger_ids = finger_geoms(env)
        signs = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=float)
        self.hand, self.fingers = [], [[], []]
        for g in range(m.ngeom):
            body = m.geom_bodyid[g]
            name = m.body(body).name
            if not name.startswith(robot.gripper.naming_prefix) or not (m.geom_contype[g] or m.geom_conaffinity[g]):
                continue
            R = d.geom_xmat[g].reshape(3, 3)
            corners = (d.geom_xpos[g] + (m.geom_aabb[g][:3] + signs * m.geom_aabb[g][3:]) @ R.T - p) @ Rs
            box = (corners.min(0), corners.max(0))
            for k in (0, 1):
                if g in finger_ids[k]:
                    self.fingers[k].append(box)
                    break
            else:
                self.hand.append(box)
        q = env.robot_arrays()["gripper_qpos"]
        self.opening = float(abs(q[0] - q[1]))  # pad-to-pad opening (m) when open

    def points(self, opening: float | None, sweep: float) -> np.ndarray:
        """Site-frame points of the hand and fingers (closed to `opening`, None = open), each box
        swept up by `sweep` (m; site -z is world up) to cover the vertical descent. With `fine`,
        the collision geoms' convex hulls instead (`scene.hand_volume`), swept in 1 cm steps."""
        if self.fine:
            if (opening, sweep) not in self._fine:
                v = hand_volume(self.env, opening=opening, step=0.01)
                lifts = np.arange(0.0, sweep + 1e-9, 0.01)
                self._fine[opening, sweep] = np.concatenate([v - np.array([0.0, 0.0, dz]) for dz in lifts])
            return self._fine[opening, sweep]
        shift = 0.0 if opening is None else max(0.0, (self.opening - opening) / 2)
        out = []
        for boxes, sign in ((self.hand, 0.0), (self.fingers[0], None), (self.fingers[1], None)):
            for lo, hi in boxes:
                lo, hi = lo.copy(), hi.copy()
                if sign is None:  # move the finger towards the centre along x
                    dx = -shift if (lo[0] + hi[0]) > 0 else shift
                    lo[0] += dx
                    hi[0] += dx
                lo[2] -= sweep
                out.append(_box_points(lo, hi))
        return np.concatenate(out)


def _collisions(points_world: np.ndarray, boxes) -> int:
    """Number of points inside any of the oriented boxes."""
    c, R, h = boxes
    centre, radius = points_world.mean(0), np.linalg.norm(np.ptp(points_world, 0)) / 2
    near = np.linalg.norm(c - centre, axis=-1) <= radius + np.linalg.norm(h, axis=-1)
    c, R, h = c[near], R[near], h[near]
    if not len(c):
        return 0
    local = np.einsum("pbi,bij->pbj", points_world[:, None, :] - c[None], R)
    return int(np.any(np.all(np.abs(local) <= h[None], -1), -1).sum())


def graspable(obj: Body) -> bool:
    """Whether some hand yaw fits the object in the opening, or it is tall enough to pinch
    its rim; a wide, flat object (a plate) is pushed instead."""
    pts = obj.corners()
    lo, hi = obj.aabb()
    scan = np.radians(np.arange(-90, 90, 5))
    narrowest = min(np.ptp(pts[:, :2] @ rz(a)[:2, 1]) for a in scan)
    return narrowest <= OPENING or hi[2] - lo[2] >= RIM_MIN_HEIGHT


def _geom_corners(obj: Body) -> list[np.ndarray]:
    """(8, 3) world corners of each of the object's collision geoms' local bounding boxes."""
    pts = obj.corners()
    return [pts[8 * k : 8 * k + 8] for k in range(len(obj.geoms))]


def _hollow(obj: Body) -> bool:
    """Whether the object is open on top (a bowl, a mug): what of it stands over its centre
    stays below half its height (a moka pot's body fills it to the top)."""
    lo, hi = obj.aabb()
    c = (lo[:2] + hi[:2]) / 2
    over = [p[:, 2].max() for p in _geom_corners(obj) if np.all(p[:, :2].min(0) <= c) and np.all(c <= p[:, :2].max(0))]
    return max(over, default=lo[2]) < lo[2] + 0.5 * (hi[2] - lo[2])


def _part_candidates(obj: Body, boxes, cloud: np.ndarray, hand: HandModel, phis: np.ndarray) -> list[tuple]:
    """Grasps of one collision geom of an object too wide for the opening and closed on top (a
    moka pot: its handle), as (score, phi, grip-site point, False, None): the grip site at the
    geom's centre, the fingers closing across it where it is at most PART_WIDTH wide. The score
    counts the open hand's swept points inside the other objects' and fixtures' boxes and the
    object's own other geoms (the palm must stay above the rest of it), then prefers closing
    across the part's narrowest width (pinched along its length, a handle bar slips out of the
    fingers as the hand starts to carry), then higher parts."""
    parts = _geom_corners(obj)
    out = []
    for k, part in enumerate(parts):
        rest = obstacle_boxes([_Geoms(obj, [g for j, g in enumerate(obj.geoms) if j != k])])
        g = part.mean(0)
        for phi in phis:
            width = np.ptp(part[:, :2] @ rz(phi)[:2, 1])
            if width > PART_WIDTH:
                continue
            pts = g + cloud @ (rz(phi) @ hand.R_site).T
            hits = _collisions(pts, boxes) + _collisions(pts, rest)
            out.append(((hits, False, False, round(float(width), 3), -float(g[2])), phi, g, False, None))
    return out


class _Geoms:
    """Some of a body's collision geoms, for `obstacle_boxes`."""

    def __init__(self, body: Body, geoms: list[int]):
        self.env, self.geoms = body.env, geoms


def _top_under(bodies: list[Body], p: np.ndarray) -> float:
    """The highest top (m) of the bodies whose footprint holds the point `p` (3,), or -inf."""
    tops = [hi[2] for lo, hi in (b.aabb() for b in bodies) if np.all(lo[:2] <= p[:2]) and np.all(p[:2] <= hi[:2])]
    return max(tops, default=-np.inf)


def _grasp_candidates(
    obj: Body, others: list[Body], eef: np.ndarray, hand: HandModel, refined: bool = False
) -> list[tuple]:
    """Grasp candidates (score, phi, grip-site point, rim?, opening) best first: the fingers
    close along u = Rz(phi) y; an object that fits the opening is grasped across its middle,
    otherwise by its rim on either side, open or pre-shaped to RIM_OPENING. The score counts
    points of the hand's volume, swept 8 cm up from the grasp, inside other objects' and
    fixtures' collision boxes, then prefers whole-object grasps, the open hand, small turns and
    the rim side nearer the hand. `refined` (every task but the pick-and-place expert's, see
    ExpertConfig.pick_place_v2): grasps may slide along a long object, objects closed on top get no
    rim pinch, and one too wide to grasp whole is grasped by a part; False keeps the old candidates."""
    lo, hi = obj.aabb()
    size = hi - lo
    centre = obj.pos.copy()
    centre[:2] = (lo[:2] + hi[:2]) / 2
    pts = obj.corners()
    boxes = obstacle_boxes(others)
    clouds = {o: hand.points(o, 0.08) for o in (None, RIM_OPENING)}
    own = obstacle_boxes([obj]) if refined else None  # the object's own parts, for rim grasps
    shaped = hand.points(RIM_OPENING, 0.0) if refined else None
    # the listed turns, plus the one that closes the fingers across the object's narrowest width
    scan = np.radians(np.arange(-90, 90, 5))
    narrow = scan[int(np.argmin([np.ptp(pts[:, :2] @ rz(a)[:2, 1]) for a in scan]))]
    phis = np.radians([0, 15, -15, 30, -30, 45, -45, 60, -60, 75, -75, 90])
    if np.min(np.abs(np.angle(np.exp(2j * (phis - narrow))))) > np.radians(10):
        phis = np.append(phis, narrow)
    hollow = _hollow(obj) or not refined
    out = []
    for phi in phis:
        u = rz(phi)[:2, 1]
        w = np.array([-u[1], u[0]])
        width = np.ptp(pts[:, :2] @ u)
        rim = width > OPENING
        if rim and (np.ptp(pts[:, :2] @ w) <= OPENING or size[2] < RIM_MIN_HEIGHT or not hollow):
            continue  # turning the hand would fit it, or too flat or closed on top to have a rim to pinch
        R_site = rz(phi) @ hand.R_site  # the hand turns with R_hold = Rz(phi) R_start
        # a long object's grasp may slide along it (clear of tall neighbours at one end)
        reach = np.ptp(pts[:, :2] @ w) / 2 - SLIDE_END
        slides = [t for t in SLIDES if abs(t) <= reach] if refined and not rim else [0.0]
        for side in (1.0, -1.0) if rim else (0.0,):
            for opening in (None, RIM_OPENING) if rim else (None,):
                for t in slides:
                    g = centre.copy()
                    if rim:
                        g[:2] += side * (width / 2 - 0.012) * u
                        g[2] = hi[2] - 0.02
                    else:
                        g[:2] += t * w
                        g[2] = max(hi[2] - 0.035, lo[2] + 0.6 * size[2] - 0.01, lo[2] + 0.012)
                    hits = _collisions(g + clouds[opening] @ R_site.T, boxes)
                    # a "rim" the pre-shaped fingers would close on with another part of the object
                    # (a mug's handle juts out there: the pinch slips in the carry) ranks last
                    part = rim and own is not None and _collisions(g + shaped @ R_site.T, own) > 0
                    rank = int(rim) + int(part)  # whole, rim, rim beside another part
                    score = (hits, rank, opening is not None, abs(phi), -side * np.sign(eef[1] - g[1]) + abs(t))
                    out.append((score, phi, g, rim, opening))
    if not out and not hollow:  # too wide and closed on top: grasp a part of it (a moka pot's handle)
        out = _part_candidates(obj, boxes, clouds[None], hand, phis)
    if not out:  # nothing fits and nothing has a rim: pinch it across the narrowest width
        g = centre.copy()
        g[2] = max(hi[2] - 0.035, lo[2] + 0.6 * size[2] - 0.01, lo[2] + 0.012)
        out.append(((0, False, False, 0.0, 0.0), narrow, g, False, None))
    out.sort(key=lambda c: c[0])
    return out


def grasp(ctl: Controller, obj: Body) -> Outcome:
    """Grasp `obj` and lift it 8 cm. The fingers close along u = Rz(phi) y; phi is chosen so the
    object fits the opening (or, if nothing fits, its rim is pinched) and the 20 cm palm clears
    its neighbours. A grasp is checked by finger contacts (both fingers touching the object)
    after closing and after a short lift that must raise it; on a miss the hand opens, rises
    and tries the next candidate, recomputed from the object's current pose. The hand turns
    from ctl.R_home (pointing down) by phi and stays so, closed; info["grasp_tries"] traces
    every attempt."""
    env, rng, cfg = ctl.env, ctl.rng, ctl.cfg
    others = [b for b in scene_bodies(env) if b.name != obj.name]
    fingers = finger_geoms(env)
    hand = HandModel(env, ctl.R_site_home, fine=not cfg.pick_place_v2)
    R_start = ctl.R_home
    trace = []
    for attempt in range(cfg.grasp_tries):
        if ctl.out_of_steps:
            break
        eef = ctl.eef
        lo, hi = obj.aabb()
        cands = _grasp_candidates(obj, others, eef, hand, refined=not cfg.pick_place_v2)
        score, phi, g, rim, opening = cands[min(attempt, len(cands) - 1)]
        ctl.R_hold = rz(phi) @ R_start
        g = g.copy()
        g[:2] += rng.normal(0, cfg.jitter, 2)
        clear = max(hi[2], eef[2] - 0.25) + 0.08
        above = lambda: np.array([g[0], g[1], max(clear, g[2] + 0.10)])  # noqa: E731
        grip = GRIP_OPEN
        if attempt:
            ctl.hold(grip, 6)
        rise = above()[2] if cfg.pick_place_v2 else max(above()[2], _top_under(others, eef) + OUT_OF)
        ctl.move(lambda: np.array([eef[0], eef[1], max(eef[2], rise)]), grip, max_steps=30)
        if not cfg.pick_place_v2:  # over to the grasp at that height, then down
            high = ctl.eef[2]
            ctl.move(lambda: np.array([*above()[:2], max(high, above()[2])]), grip, tol=0.01, max_steps=60)
        ctl.move(above, grip, tol=0.008)
        if opening is not None:  # pre-shape: close to the opening, then hold the fingers
            for _ in range(8):
                q = env.robot_arrays()["gripper_qpos"]
                if abs(q[0] - q[1]) <= opening:
                    break
                ctl.act(above(), GRIP_CLOSE)
            grip = 0.0
        ctl.move(lambda: g, grip, tol=0.005, max_steps=60)
        reached = ctl.eef
        grip = GRIP_CLOSE
        ctl.hold(grip, 12)
        touch = touching(env, fingers, obj)
        z0 = obj.aabb()[0][2]
        lift = ctl.eef + np.array([0, 0, 0.08])
        ctl.move(lambda: lift, grip, tol=0.01, max_steps=30)
        rose = obj.aabb()[0][2] - z0
        trace.append(
            {
                "phi_deg": round(float(np.degrees(phi)), 1),
                "rim": bool(rim),
                "opening": opening,
                "hits": score[0],
                "grasp": np.round(g, 4).tolist(),
                "reached": np.round(reached, 4).tolist(),
                "touch": touch,
                "touch_lifted": touching(env, fingers, obj),
                "rose": round(float(rose), 4),
            }
        )
        # (a rim pinch may touch with its inner finger only once the lift tilts the object into it)
        if (all(touch) or not cfg.pick_place_v2) and all(touching(env, fingers, obj)) and rose > 0.03:
            return Outcome(True, "ok", {"grasp_tries": trace})
        grip = GRIP_OPEN
        ctl.hold(grip, 6)
        up = ctl.eef + np.array([0, 0, 0.06])
        ctl.move(lambda: up, grip, tol=0.01, max_steps=15)
    return Outcome(False, "grasp missed", {"grasp_tries": trace})


def _clear_point(
    env: LiberoEnv, region: str, avoid: list[Body], radius: float, inset: np.ndarray | None = None
) -> np.ndarray:
    """(2,) the point of region site `region` (within 60 % of its half sizes, or `inset` (2,) m
    in from its edges) farthest from the `avoid` objects' origins (up to `radius` m), nearest
    the centre among equals."""
    half = _region_half(env, region)[:2]
    half = half * 0.6 if inset is None else np.maximum(half - inset, 0.0)
    c = env.site_pos(region)[:2]
    best = None
    for fx in np.linspace(-1, 1, 7):
        for fy in np.linspace(-1, 1, 7):
            q = c + half * np.array([fx, fy])
            gap = min(min(float(np.linalg.norm(q - b.pos[:2])) for b in avoid), radius)
            key = (-round(gap, 3), float(np.hypot(fx, fy)))
            if best is None or key < best[0]:
                best = (key, q)
    return best[1]


def _region_half(env: LiberoEnv, region: str) -> np.ndarray:
    """(3,) half sizes (m) of region site `region`'s box along the world axes."""
    R = env.sim.data.site_xmat[env.sim.model.site_name2id(region)].reshape(3, 3)
    return np.abs(R) @ np.asarray(env.raw.env.object_sites_dict[region].size, dtype=float)


def _fit_turn(env: LiberoEnv, obj: Body, region: str) -> float | None:
    """The yaw (rad) that turns the object's footprint to lie along region site `region`
    (its narrowest width across the region's short side) when it does not fit the region as it
    is but fits it so (a book over a caddy's compartment), or None."""
    half = _region_half(env, region)[:2]
    xy = obj.corners()[:, :2]
    if np.all(np.ptp(xy, 0) <= 2 * half):
        return None
    scan = np.radians(np.arange(-90, 90, 1))  # finely: the compartment leaves a few mm
    narrow = scan[int(np.argmin([np.ptp(xy @ rz(a)[:2, 1]) for a in scan]))]  # across Rz(narrow) y
    R = rz(narrow)[:2, :2]
    if np.ptp(xy @ R[:, 1]) > 2 * half.min() or np.ptp(xy @ R[:, 0]) > 2 * half.max():
        return None
    short = 0.0 if half[1] < half[0] else np.pi / 2  # the region's short side: across Rz(short) y
    return float((short - narrow + np.pi / 2) % np.pi - np.pi / 2)


def _lower_side(holder: Body, env: LiberoEnv, region: str) -> np.ndarray:
    """(2,) unit vector across region site `region` towards the lower of its two long walls
    (the holder's geoms just beyond its short sides; a caddy's divider is lower than its rim)."""
    half = _region_half(env, region)[:2]
    k = int(np.argmin(half))  # the short axis
    c = env.site_pos(region)[:2]
    tops = []
    for sign in (1.0, -1.0):
        p = c.copy()
        p[k] += sign * (half[k] + 0.005)
        on = [
            q[:, 2].max()
            for q in _geom_corners(holder)
            if np.all(q[:, :2].min(0) <= p) and np.all(p <= q[:, :2].max(0))
        ]
        tops.append(max(on, default=-np.inf))
    out = np.zeros(2)
    out[k] = 1.0 if tops[0] <= tops[1] else -1.0
    return out


def _to_come(env: LiberoEnv, name: str, region: str) -> list[str]:
    """The other objects the task's goal puts On `region` (BDDL atoms) that are not on it yet."""
    atoms = [a for a in env.goal_atoms() if len(a) == 3 and a[0] == "on" and a[2] == region and a[1] != name]
    return [a[1] for a in atoms if not env.check_predicate(a)]


def place(ctl: Controller, obj: Body, pred: str, target_name: str, done, avoid: tuple[str, ...] = ()) -> Outcome:
    """Carry the held `obj` (its origin over the target, its bottom above the holder), lower it
    and release. `done()` is the sub-goal's predicate ("in"/"on" `pred` of obj and target).
    `avoid`: objects an earlier stage put in the same region site; the drop point is then the
    region's point clearest of them instead of its centre. Unless `ExpertConfig.pick_place_v2`:
    On a surface region that the goal gives several objects, each is set down wholly inside it
    (the first farthest from the others); In a region the object fits only turned, the hand
    turns it, tilts it `LEAN` over the region's lower long wall and sets it down on the floor."""
    env, rng, cfg = ctl.env, ctl.rng, ctl.cfg
    raw = env.raw.env
    site_target = target_name in raw.object_sites_dict
    if site_target:
        parent = getattr(raw.object_sites_dict[target_name], "parent_name", None)
        holder = Body(env, parent) if parent in {**raw.objects_dict, **raw.fixtures_dict} else None
    else:
        holder = Body(env, target_name)

    into_drawer = Drawer.of_region(env, target_name) if pred == "in" and is_drawer(env, target_name) else None

    clear = None
    lo, hi = obj.aabb()
    size = float(np.max(hi[:2] - lo[:2]))
    shared = pred == "on" and site_target and not cfg.pick_place_v2
    later = _to_come(env, obj.name, target_name) if shared and not avoid else []
    if shared and (avoid or later):
        # several objects on one surface region (both moka pots on the stove): each lies wholly
        # inside it, the first at its point farthest from the others still to come (room for
        # them, and their carry stays clear of it), a later one farthest from those placed;
        # into a container they may share its centre (its walls keep them in)
        near = [Body(env, n) for n in avoid or later]
        clear = _clear_point(env, target_name, near, size if avoid else np.inf, inset=(hi[:2] - lo[:2]) / 2)
    elif avoid and site_target and into_drawer is None:
        clear = _clear_point(env, target_name, [Body(env, n) for n in avoid], size)

    def target_xy() -> np.ndarray:
        if into_drawer is not None:
            return into_drawer.drop_point(target_name)[:2]
        if clear is not None:
            return clear
        return env.site_pos(target_name)[:2] if site_target else holder.pos[:2]

    grip = GRIP_CLOSE
    t_lo, t_hi = holder.aabb() if holder is not None else (None, None)
    target_top = t_hi[2] if holder is not None else env.site_pos(target_name)[2]
    obj_lo, _ = obj.aabb()
    eef_now = ctl.eef
    grip_to_bottom = eef_now[2] - obj_lo[2]
    offset = eef_now[:2] - obj.pos[:2]  # grip site relative to the object's origin
    turn = None
    if pred == "in" and site_target and into_drawer is None and not cfg.pick_place_v2:
        turn = _fit_turn(env, obj, target_name)
    if turn is not None:  # the object turns with the hand about the grip site; its footprint's
        # centre (not its origin, which may lie off it: a book's at its spine) goes over the region's
        offset = rz(turn)[:2, :2] @ offset
        xy = obj.corners()[:, :2]
        clear = env.site_pos(target_name)[:2] - rz(turn)[:2, :2] @ ((xy.min(0) + xy.max(0)) / 2 - obj.pos[:2])
    jit = rng.normal(0, cfg.jitter, 2)
    carry_z = max(target_top, obj_lo[2]) + 0.04 + grip_to_bottom
    carry_z = max(carry_z, eef_now[2])

    def over_target(z):
        return lambda: np.concatenate([target_xy() + offset + jit, [z]])

    if into_drawer is not None:  # out from under the open drawer first, then up and over its front
        d = into_drawer.opening
        shift = max(0.0, into_drawer.reach_out() + 0.02 - float(np.min(obj.corners() @ d)))
        eef_now = eef_now + shift * np.array([d[0], d[1], 0.0])
        ctl.move(lambda: eef_now, grip, tol=0.01, max_steps=40)
    ctl.move(lambda: np.array([eef_now[0], eef_now[1], carry_z]), grip, tol=0.01, max_steps=40)
    if turn is not None:
        ctl.R_hold = rz(turn) @ ctl.R_hold
    ctl.move(over_target(carry_z), grip, tol=0.006, max_steps=100)
    if turn is not None:
        ctl.turn_at(over_target(carry_z)(), grip, tol=0.02)
        if holder is not None:  # it goes in leaning over the lower long wall, its base at the other
            # (LIBERO's In measures a book's origin at its base: standing upright it is 3 mm
            # below the region's box); the hand tilts it about the grip site
            n = _lower_side(holder, env, target_name)
            width = float(np.ptp(obj.corners()[:, :2] @ n))
            inset = float(_region_half(env, target_name)[:2] @ np.abs(n)) - width / 2 - 0.004
            clear = clear + n * (grip_to_bottom * np.sin(LEAN) - inset)
            ctl.R_hold = axis_angle_to_matrix(np.cross([0.0, 0.0, 1.0], [*n, 0.0]) * LEAN) @ ctl.R_hold
            ctl.turn_at(over_target(carry_z)(), grip)
            grip_to_bottom = grip_to_bottom * np.cos(LEAN) + width / 2 * np.sin(LEAN)
    if into_drawer is not None:  # its region's centre lies 3 cm above the drawer's floor
        release_bottom = into_drawer.drop_point(target_name)[2] + 0.015
    elif turn is not None:  # a tight compartment: down onto its floor (LIBERO's box ends 1 cm above it)
        release_bottom = env.site_pos(target_name)[2] - _region_half(env, target_name)[2] - 0.008
    elif pred == "in" and site_target:
        release_bottom = max(env.site_pos(target_name)[2], (t_lo[2] if holder is not None else -1)) + 0.03
    elif site_target:  # a region on a fixture (a stove plate, a rack's cradle): its own height
        release_bottom = env.site_pos(target_name)[2] + 0.015
    else:
        release_bottom = target_top + 0.01
    ctl.move(over_target(release_bottom + grip_to_bottom), grip, tol=0.006, max_steps=60)
    grip = GRIP_OPEN
    ctl.hold(grip, 8)
    up = ctl.eef + np.array([0, 0, 0.08])
    reached = False
    for _ in range(30):
        ctl.act(up, grip)
        if done():
            reached = True
            break
    if not reached:
        ctl.hold(grip, 10)
        reached = done()
    if not reached:
        return Outcome(False, "not placed")
    ctl.hold(grip, cfg.settle_after_success)
    if not done():
        return Outcome(False, "undone after release")
    return Outcome(True)


def set_aside(ctl: Controller, obj: Body, dr: Drawer, clearance: float = 0.03) -> None:
    """Set the held `obj` down on the support plane just out of the way of drawer `dr` pulled
    open: moved along the drawer's opening direction until it lies `clearance` (m) beyond the
    open drawer's front, then released; the hand rises 8 cm."""
    d = dr.opening
    eef = ctl.eef
    obj_lo, _ = obj.aabb()
    grip_to_bottom = eef[2] - obj_lo[2]
    front_open = dr.reach_out() + abs(dr.q_open - dr.q)
    shift = max(0.0, front_open + clearance - float(np.min(obj.corners() @ d)))
    out = eef + shift * np.array([d[0], d[1], 0.0])
    ctl.move(lambda: out, GRIP_CLOSE, tol=0.01, max_steps=60)
    down = np.array([out[0], out[1], ctl.env.plane_z + 0.01 + grip_to_bottom])
    ctl.move(lambda: down, GRIP_CLOSE, tol=0.006, max_steps=60)
    ctl.hold(GRIP_OPEN, 8)
    up = ctl.eef + np.array([0.0, 0.0, 0.08])
    ctl.move(lambda: up, GRIP_OPEN, tol=0.01, max_steps=30)


def pick_place(
    ctl: Controller, obj_name: str, pred: str, target_name: str, done, avoid: tuple[str, ...] = ()
) -> Outcome:
    """The whole skill: `grasp`, then `place`; info carries the grasp trace. Into a drawer, an
    object that lay under the open drawer may be grasped only by pushing the drawer out of its
    open range: it is then set down clear of the open drawer (`set_aside`), the drawer pulled
    open again and the object grasped anew."""
    env = ctl.env
    obj = Body(env, obj_name)
    got = grasp(ctl, obj)
    if got.ok and pred == "in" and is_drawer(env, target_name):
        is_open = lambda: env.check_predicate(("open", target_name))  # noqa: E731
        if not is_open():
            dr = Drawer.of_region(env, target_name)
            got.info["set_aside_at_q"] = round(dr.q, 4)
            set_aside(ctl, obj, dr)
            opened = move_drawer(ctl, target_name, "open", is_open)
            if not opened.ok:
                return Outcome(False, f"drawer re-opening: {opened.reason}", {**got.info, **(opened.info or {})})
            again = grasp(ctl, obj)
            got = Outcome(again.ok, again.reason, {**got.info, "regrasp_tries": again.info["grasp_tries"]})
    if not got.ok:
        return got
    put = place(ctl, obj, pred, target_name, done, avoid)
    return Outcome(put.ok, put.reason, got.info)
