"""The scripted expert: reads the task's BDDL goal, plans it as stages (one sub-goal each), runs
one skill per stage (`savla_cli/sim/skills/`) and checks each stage's sub-goal with LIBERO's own
predicate evaluator before the next begins; the episode succeeds by the env's own check of the
whole goal. It must not look at images; it is only for making demonstrations.

Stages: every goal atom in BDDL order, each preceded by what it needs that the goal does not
say: putting something into a closed drawer first opens the drawer. Skills: pick-and-place for
In/On of an object the hand can grasp, a push for one it cannot (a plate), an insertion through
the open side for In of a region behind a door (the microwave), a drawer pulled open by its
handle (or pushed shut), a stove knob turned on, a hinged door pushed shut.

Deterministic given (seed, init state): the only randomness is one seeded generator for the
small Gaussian action noise and the waypoint jitter that make demonstrations diverse.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from savla_cli.sim.env import LiberoEnv
from savla_cli.sim.skills import door, drawer, insert, knob, pick_place, push
from savla_cli.sim.skills.control import GRIP_OPEN, Controller, ExpertConfig
from savla_cli.sim.skills.scene import Body

# Tasks `collect` accepts: every task of every suite has a plan; how often each succeeds is in
# docs/expert_skills.md (several LIBERO-10 tasks do not succeed yet: collect then keeps no demo).
COVERED = {
    "libero_object": tuple(range(10)),
    "libero_spatial": tuple(range(10)),
    "libero_goal": tuple(range(10)),
    "libero_10": tuple(range(10)),
}
# Tasks the single pick-and-place expert made before the skills: their demos are unchanged
# (bench/expert_equality.py), so `collect` keeps their artifact ids (its "expert" tag). Object 1
# and Spatial 5 left it for the skills' grasping: its grasps of the flat cream cheese and of the
# bowl on the ramekin missed (8/10 and 17/20 on collect's demo layouts; 10/10 and 19/20 with the
# skills, docs/expert_skills.md).
PICK_PLACE_V2 = {
    "libero_object": (0, 2, 3, 4, 5, 6, 7, 8, 9),
    "libero_spatial": (0, 1, 2, 3, 4, 6, 7, 8, 9),
    "libero_goal": (1, 2, 4, 6, 8, 9),
}
# Steps a skill may record past its stage's budget (its closing holds), kept clear of the horizon.
HORIZON_SLACK = 60
# Up to SETTLE_MORE unrecorded no-op steps after the settle while some object stands SETTLE_RISE
# (m) above where it started or moves faster than SETTLE_SPEED (m/s): LIBERO-10's living room
# starts the milk, juice and ketchup 2.7 cm inside the table; they fly up to 50 cm high and land
# about 14 steps in, beside what the hand reaches for. (A bowl stacked on a ramekin still rocks
# at 0.14 m/s after the settle: that is left alone.)
SETTLE_MORE = 40
SETTLE_RISE = 0.05
SETTLE_SPEED = 0.3

__all__ = ["COVERED", "Episode", "ExpertConfig", "ScriptedExpert", "Stage", "covered", "expert_tag", "plan"]


def covered(suite: str, task_index: int) -> bool:
    return task_index in COVERED.get(suite, ())


def expert_tag(suite: str, tasks) -> str:
    """`collect`'s "expert" param: the old tag while every task is one the pick-and-place
    expert made (same demos, same artifact ids), the skills' tag otherwise."""
    return "pick-place-v2" if all(t in PICK_PLACE_V2.get(suite, ()) for t in tasks) else "skills-v3"


@dataclass
class Episode:
    """One scripted rollout: arrays are per recorded step (T)."""

    success: bool
    actions: np.ndarray  # (T, 7)
    states: np.ndarray  # (T, n) flattened sim state BEFORE each action (states[0] = init)
    steps: int
    reason: str = ""
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    """One sub-goal: a BDDL atom (checked by LIBERO's evaluator) and the skill that reaches it."""

    atom: tuple[str, ...]  # e.g. ("in", "akita_black_bowl_1", "wooden_cabinet_1_top_region")
    skill: str  # a key of SKILLS


SKILLS = {
    "pick_place": lambda ctl, atom, done, avoid=(): pick_place.pick_place(ctl, atom[1], atom[0], atom[2], done, avoid),
    "push": lambda ctl, atom, done: push.push_to_region(ctl, atom[1], atom[2], done),
    "open_drawer": lambda ctl, atom, done: drawer.move_drawer(ctl, atom[1], "open", done),
    "close_drawer": lambda ctl, atom, done: drawer.move_drawer(ctl, atom[1], "close", done),
    "turn_on": lambda ctl, atom, done: knob.turn_knob(ctl, atom[1], "on", done),
    "close_door": lambda ctl, atom, done: door.close_door(ctl, atom[1], done),
    "insert": lambda ctl, atom, done: insert.insert(ctl, atom[1], atom[2], done),
}


class NotCovered(ValueError):
    """A goal atom no skill reaches."""


def _container(name: str, env: LiberoEnv) -> str:
    """The object or fixture a region belongs to (a region's parent), or the name itself."""
    site = env.raw.env.object_sites_dict.get(name)
    return getattr(site, "parent_name", None) or name


def _ordered(atoms: list[tuple[str, ...]], env: LiberoEnv) -> list[tuple[str, ...]]:
    """The goal atoms in BDDL order, except that closing something comes after every In/On
    whose target it holds ("put the bowl in the drawer and close it": BDDL lists Close first);
    a Close that holds nothing put in goes last."""
    closes = [a for a in atoms if a[0] == "close" and len(a) == 2]
    out = [a for a in atoms if a not in closes]
    for c in closes:
        into = [
            i
            for i, a in enumerate(out)
            if a[0] in ("in", "on") and len(a) == 3 and c[1] in (a[2], _container(a[2], env))
        ]
        out.insert(into[-1] + 1 if into else len(out), c)
    return out


def plan(env: LiberoEnv) -> list[Stage]:
    """The stages of the env's task, from its BDDL goal and the scene as it is now."""
    raw = env.raw.env
    stages: list[Stage] = []
    for atom in _ordered(env.goal_atoms(), env):
        pred = atom[0]
        if pred in ("in", "on") and len(atom) == 3:
            if drawer.is_drawer(env, atom[2]) and not env.check_predicate(("open", atom[2])):
                stages.append(Stage(("open", atom[2]), "open_drawer"))
            skill = "pick_place" if pick_place.graspable(Body(env, atom[1])) else "push"
            if pred == "in" and door.is_door(env, _container(atom[2], env)):
                skill = "insert"  # into an enclosure behind a door (a microwave): through its open side
            if skill == "push" and not push.pushable_to(env, atom[2]):
                raise NotCovered(f"{atom}: the object cannot be grasped and the target is not a table region")
            stages.append(Stage(atom, skill))
        elif pred in ("open", "close") and len(atom) == 2 and drawer.is_drawer(env, atom[1]):
            stages.append(Stage(atom, f"{pred}_drawer"))
        elif pred == "close" and len(atom) == 2 and door.is_door(env, atom[1]):
            stages.append(Stage(atom, "close_door"))
        elif pred == "turnon" and len(atom) == 2 and knob.is_knob(env, atom[1]):
            stages.append(Stage(atom, "turn_on"))
        else:
            raise NotCovered(
                f"{env.info.suite} task {env.info.task_index}: no skill reaches {atom} "
                f"(goal {raw.parsed_problem['goal_state']})"
            )
    return stages


def _objects(env: LiberoEnv) -> np.ndarray:
    """(n, 2) height (m) and linear speed (m/s) of each free-jointed object of the task."""
    m, d = env.sim.model._model, env.sim.data
    out = [(0.0, 0.0)]
    for obj in env.raw.env.objects_dict.values():
        if obj.joints:
            j = env.sim.model.joint_name2id(obj.joints[-1])
            if m.jnt_type[j] == 0:  # mjJNT_FREE: position, then linear velocity first
                q, v = m.jnt_qposadr[j], m.jnt_dofadr[j]
                out.append((float(d.qpos[q + 2]), float(np.linalg.norm(d.qvel[v : v + 3]))))
    return np.array(out)


class ScriptedExpert:
    """Run with `rollout(env, seed)` after the env is reset to the episode's initial state."""

    def __init__(self, config: ExpertConfig | None = None):
        self.cfg = config or ExpertConfig()

    def rollout(self, env: LiberoEnv, seed: int) -> Episode:
        """Settle the scene (`settle_steps` no-op steps, not recorded: init states can start
        with objects slightly interpenetrating; then up to `SETTLE_MORE` more while an object
        thrown up by that has not landed), then run the stages in order. Each stage has
        `max_steps` recorded steps; a stage whose sub-goal does not hold after its skill ends
        the episode (reason names the stage when there are several), one whose sub-goal holds
        already is skipped (except for the pick-and-place expert's tasks)."""
        noop = np.array([0, 0, 0, 0, 0, 0, GRIP_OPEN], dtype=np.float64)
        z0 = _objects(env)[:, 0]
        for _ in range(self.cfg.settle_steps):
            env.step(noop)
        settled = self.cfg.settle_steps
        legacy = env.info.task_index in PICK_PLACE_V2.get(env.info.suite, ())  # pick-and-place expert's tasks
        for _ in range(0 if legacy else SETTLE_MORE):  # objects LIBERO sinks into the table are thrown up
            z, speed = _objects(env).T
            if np.all(z < z0 + SETTLE_RISE) and np.all(speed < SETTLE_SPEED):
                break
            env.step(noop)
            settled += 1
        stages = plan(env)
        cfg = replace(self.cfg, pick_place_v2=True) if legacy else self.cfg  # their demos stay as that expert made them
        ctl = Controller(env, np.random.default_rng(seed), cfg)
        cap = env.raw.env.horizon - settled - HORIZON_SLACK
        trace = []
        for i, stage in enumerate(stages):
            start = len(ctl.actions)
            ctl.limit = min(start + cfg.max_steps, cap)
            done = lambda a=stage.atom: env.check_predicate(a)  # noqa: E731
            if not legacy and done():  # holds already (LIBERO-10 8 starts with the stove on): no reaching in
                trace.append({"atom": list(stage.atom), "skill": stage.skill, "steps": 0, "reason": "held already"})
                continue
            if stage.skill == "pick_place":  # what earlier stages put in the same region stays clear
                avoid = tuple(s.atom[1] for s in stages[:i] if s.skill == "pick_place" and s.atom[2] == stage.atom[2])
                out = SKILLS[stage.skill](ctl, stage.atom, done, avoid)
            else:
                out = SKILLS[stage.skill](ctl, stage.atom, done)
            ok = out.ok and env.check_predicate(stage.atom)
            reason = out.reason if ok or not out.ok else "sub-goal undone"
            trace.append(
                {
                    "atom": list(stage.atom),
                    "skill": stage.skill,
                    "steps": len(ctl.actions) - start,
                    "reason": reason,
                    **(out.info or {}),
                }
            )
            if not ok:
                return self._episode(
                    ctl,
                    False,
                    reason if len(stages) == 1 else f"stage {i + 1}/{len(stages)} {stage.skill}: {reason}",
                    trace,
                )
        if not env.check_success():
            return self._episode(ctl, False, "goal undone by a later stage", trace)
        return self._episode(ctl, True, "ok", trace)

    @staticmethod
    def _episode(ctl: Controller, success: bool, reason: str, trace: list[dict]) -> Episode:
        info = trace[0] if len(trace) == 1 else {"stages": trace}
        return Episode(success, np.array(ctl.actions), np.array(ctl.states), len(ctl.actions), reason, info)
