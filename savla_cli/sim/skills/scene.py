"""Privileged scene geometry for the scripted skills and the demo layouts: bodies' collision
boxes, the gripper's fingers and their contacts. It reads the sim; it never steps it."""

from __future__ import annotations

import numpy as np

from savla_cli.sim.env import LiberoEnv


def subtree_geoms(m, root_body: int) -> list[int]:
    """Geoms of a body's subtree (collision geoms only, unless it has none)."""
    out = []
    for g in range(m.ngeom):
        b = int(m.geom_bodyid[g])
        while b not in (0, root_body):
            b = int(m.body_parentid[b])
        if b == root_body:
            out.append(g)
    coll = [g for g in out if m.geom_contype[g] or m.geom_conaffinity[g]]
    return coll or out


class Body:
    """World AABB and origin of a body's subtree, from its geoms: an object's or fixture's root
    body by its BDDL name, or any MuJoCo body with `body=` (a drawer, a stove knob)."""

    def __init__(self, env: LiberoEnv, name: str, *, body: str | None = None):
        m = env.sim.model._model
        self.env, self.name = env, name
        root = body if body is not None else env.raw.env.get_object(name).root_body
        self.body = env.sim.model.body_name2id(root)
        self.geoms = subtree_geoms(m, self.body)

    @property
    def pos(self) -> np.ndarray:
        return np.array(self.env.sim.data.body_xpos[self.body])

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        pts = self.corners()
        return pts.min(0), pts.max(0)

    def corners(self) -> np.ndarray:
        """(8 * n_geoms, 3) world corners of the geoms' local bounding boxes."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        pts = []
        for g in self.geoms:
            c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
            R = d.geom_xmat[g].reshape(3, 3)
            pts.append(d.geom_xpos[g] + (c + signs * h) @ R.T)
        return np.concatenate(pts)


def scene_bodies(env: LiberoEnv) -> list[Body]:
    """Every object and fixture of the task."""
    raw = env.raw.env
    return [Body(env, n) for n in {**raw.objects_dict, **raw.fixtures_dict}]


def finger_geoms(env: LiberoEnv) -> tuple[set[int], set[int]]:
    """Collision geom ids of the left and right finger (finger and pad) of the gripper."""
    groups = env.raw.env.robots[0].gripper.important_geoms
    m = env.sim.model
    return tuple({m.geom_name2id(n) for n in groups[k]} for k in ("left_finger", "right_finger"))


def touching(env: LiberoEnv, fingers: tuple[set[int], set[int]], geoms) -> tuple[bool, bool]:
    """Whether the left / right finger is in contact with any of `geoms` (a Body or geom ids)."""
    d = env.sim.data._data
    geoms = set(geoms.geoms if isinstance(geoms, Body) else geoms)
    out = [False, False]
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = int(c.geom1), int(c.geom2)
        for k in (0, 1):
            if (g1 in fingers[k] and g2 in geoms) or (g2 in fingers[k] and g1 in geoms):
                out[k] = True
    return out[0], out[1]


def obstacle_boxes(bodies: list[Body], margin: float = 0.002) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented boxes (centres (B, 3), rotations (B, 3, 3), half sizes (B, 3)) of the bodies'
    collision geoms' local bounding boxes, inflated by `margin`."""
    cs, Rs, hs = [], [], []
    for b in bodies:
        m, d = b.env.sim.model._model, b.env.sim.data._data
        for g in b.geoms:
            R = d.geom_xmat[g].reshape(3, 3)
            cs.append(d.geom_xpos[g] + R @ m.geom_aabb[g][:3])
            Rs.append(R)
            hs.append(m.geom_aabb[g][3:] + margin)
    if not cs:
        return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.array(cs), np.array(Rs), np.array(hs)


def _support_directions(n: int = 96) -> np.ndarray:
    """(n, 3) unit directions spread over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    r = np.sqrt(1 - z**2)
    a = np.pi * (1 + 5**0.5) * k
    return np.stack([r * np.cos(a), r * np.sin(a), z], -1)


def hand_volume(env: LiberoEnv, *, opening: float | None = None, step: float = 0.008) -> np.ndarray:
    """(N, 3) points filling the gripper's collision geoms, in the grip-site frame (x the closing
    axis, z along the fingers), the fingers as they are now or moved to a pad-to-pad `opening` (m).
    Each mesh geom is its convex hull (what MuJoCo collides), approximated by the slabs of 96
    support directions; finer than the boxes `pick_place.HandModel` uses."""
    m, d = env.sim.model._model, env.sim.data._data
    robot = env.raw.env.robots[0]
    site = robot.eef_site_id
    p, Rs = d.site_xpos[site], d.site_xmat[site].reshape(3, 3)
    left, right = finger_geoms(env)
    q = env.robot_arrays()["gripper_qpos"]
    shift = 0.0 if opening is None else (abs(q[0] - q[1]) - opening) / 2  # per finger, inwards
    dirs = _support_directions()
    out = []
    for g in range(m.ngeom):
        if not m.body(m.geom_bodyid[g]).name.startswith(robot.gripper.naming_prefix):
            continue
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        R = d.geom_xmat[g].reshape(3, 3)
        if m.geom_type[g] == 7:  # mesh
            mid = m.geom_dataid[g]
            v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        else:
            h = m.geom_aabb[g][3:]
            v = m.geom_aabb[g][:3] + np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]) * h
        v = (d.geom_xpos[g] + v @ R.T - p) @ Rs  # site frame
        lo, hi = v.min(0), v.max(0)
        axes = [np.arange(a, b + step, step) for a, b in zip(lo, hi)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        inside = np.all(grid @ dirs.T <= (v @ dirs.T).max(0) + 1e-9, -1)
        pts = np.concatenate([grid[inside], v])
        if g in left or g in right:
            pts[:, 0] -= np.sign(pts[:, 0].mean()) * shift
        out.append(pts)
    return np.concatenate(out)
