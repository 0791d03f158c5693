"""Demonstration layouts: LIBERO's own placement sample, widened, never within `min_distance`
of one of LIBERO's 50 fixed init states (savla evaluates on those). It moves objects before an
episode; it never steps the sim.

A demo layout is LIBERO's own placement sample (np.random seeded per episode) with every movable
object that rests on the support plane, with nothing stacked on it, shifted by a uniform xy
offset of up to `radius` (LIBERO's regions alone give layouts only mm from the fixed states),
rejected if objects interpenetrate or if it lies within `min_distance` of a fixed init state
(the largest object xy displacement between the two).
"""

from __future__ import annotations

import numpy as np

from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills.scene import Body


def _free_xy_addresses(env: LiberoEnv) -> dict[str, int]:
    out = {}
    for name, obj in env.raw.env.objects_dict.items():
        if obj.joints:
            start, _ = env.sim.model.get_joint_qpos_addr(obj.joints[-1])
            out[name] = int(start)
    return out


def layout_distance(env: LiberoEnv, state_a: np.ndarray, state_b: np.ndarray) -> float:
    """Largest xy displacement (m) of any movable object between two flattened sim states."""
    adr = np.array(list(_free_xy_addresses(env).values()))
    a = np.stack([state_a[1 + adr], state_a[2 + adr]], -1)  # flattened = [time, qpos, qvel]
    b = np.stack([state_b[1 + adr], state_b[2 + adr]], -1)
    return float(np.max(np.linalg.norm(a - b, axis=-1)))


def _penetrations(env: LiberoEnv, bodies: set[int]) -> dict[tuple[int, int], float]:
    """Deepest contact distance (< 0) per pair of distinct movable bodies (static ones excluded:
    objects start slightly sunk into the floor or table)."""
    m, d = env.sim.model._model, env.sim.data._data
    root, weld = m.body_rootid, m.body_weldid
    out: dict[tuple[int, int], float] = {}
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        b1, b2 = int(root[g1]), int(root[g2])
        if b1 != b2 and (b1 in bodies or b2 in bodies) and weld[g1] != 0 and weld[g2] != 0 and c.dist < 0:
            key = (min(b1, b2), max(b1, b2))
            out[key] = min(out.get(key, 0.0), float(c.dist))
    return out


def _interpenetrating(env: LiberoEnv, bodies: set[int], baseline: dict, tol: float = 0.002) -> bool:
    """New or deeper interpenetration than LIBERO's own sampled layout had."""
    return any(dist < min(-tol, baseline.get(k, 0.0) - 0.001) for k, dist in _penetrations(env, bodies).items())


def perturb_layout(
    env: LiberoEnv,
    rng: np.random.Generator,
    *,
    radius: float = 0.03,
    min_distance: float = 0.01,
    tries: int = 50,
    max_base_distance: float = 0.08,
) -> float:
    """Shift the current (just reset) layout as described above; returns its distance to the
    nearest fixed init state. Raises RuntimeError if no valid layout is found, and if LIBERO's
    sampled layout itself lies more than `max_base_distance` from every fixed init state: the
    fixed states come from the same sampler (1-4 cm away on a hard reset), so that means a
    broken reset (a soft reset misplaces objects that start on fixtures by 25-40 cm)."""
    fixed = env.init_states
    base = min(layout_distance(env, env.get_state(), f) for f in fixed)
    if base > max_base_distance:
        raise RuntimeError(
            f"{env.info.name}: the sampled layout lies {base:.3f} m from every fixed init "
            "state; reset with hard_reset=True"
        )
    sim = env.sim
    plane = env.plane_z
    adr = _free_xy_addresses(env)
    bodies = {n: Body(env, n) for n in adr}
    boxes = {n: b.aabb() for n, b in bodies.items()}
    centres = {n: b.pos for n, b in bodies.items()}

    fixtures = [Body(env, n).aabb() for n in env.raw.env.fixtures_dict]

    def over(p, box):
        return bool(np.all(box[0][:2] <= p[:2]) and np.all(p[:2] <= box[1][:2]))

    def free(n):  # spawned (or resting) near the plane, not stacked on or under anything
        lo, _ = boxes[n]
        near_plane = lo[2] < plane + 0.1
        under = any(o != n and over(centres[o], boxes[n]) for o in bodies)
        on = any(o != n and over(centres[n], boxes[o]) for o in bodies) or any(over(centres[n], f) for f in fixtures)
        return near_plane and not under and not on

    movable = [n for n in adr if free(n)]
    root_ids = {int(sim.model._model.body_rootid[b.body]) for b in bodies.values()}
    qpos0 = sim.data.qpos.copy()
    sim.forward()
    baseline = _penetrations(env, root_ids)
    for _ in range(tries):
        sim.data.qpos[:] = qpos0
        for n in movable:
            sim.data.qpos[adr[n] : adr[n] + 2] += rng.uniform(-radius, radius, 2)
        sim.forward()
        if _interpenetrating(env, root_ids, baseline):
            continue
        state = env.get_state()
        dist = min(layout_distance(env, state, f) for f in fixed)
        if dist >= min_distance:
            env.set_state(state)
            return dist
    sim.data.qpos[:] = qpos0
    sim.forward()
    raise RuntimeError(f"{env.info.name}: no valid perturbed layout in {tries} tries")
