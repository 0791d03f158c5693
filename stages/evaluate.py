"""`eval`: closed-loop LIBERO episodes under virtual scene rotations (paper Sec. V-C).

Protocol (the community's, docs/facts.md "LIBERO evaluation protocol"): LIBERO's fixed init
states (savla's demos never use them, see
`stages/collect.py`), 10 no-op wait steps with the gripper open, the per-suite step limit,
success = the env's own `done`; a chunk of T_p actions is predicted and the first `n_exec`
executed. Every angle sees the same init states (a paired comparison): by default episode e of
an angle uses init state e, or the states `init_states` lists (e.g. 40-49 to screen checkpoints
on states the reported evals do not use). The policy's noise is seeded per (seed, task, angle,
init), and every RNG the scene draws from at reset (numpy's global RNG, python's `random`:
robosuite/LIBERO place objects and fixtures with them) is seeded right before the reset from
(suite, task, init state) alone (`scene_seed`), so one init state gives one scene for every
angle and every method, and an episode's result and actions (`actions_sha256`) do not depend on
what ran before it, on sharding or on the worker count.

Front end. A head was trained on one front end (read from its features' provenance): raw frames
(with or without rotation-augmentation copies), canonical views through canonicalizer X
(`cache-features --canon X`), or canonicalization-consistent views (`--recipe consistent`, through
X or warped by the true angle). `--canon-mode`/`--canon` choose the eval's front end. The rule
(`savla_cli.policy.frontend.relation`):

    | trained on / eval            | none                     | learned --canon C         | oracle-angle / oracle-view |
    |------------------------------|--------------------------|---------------------------|----------------------------|
    | raw frames                   | matched                  | wrapper (any C)           | oracle                     |
    | canonical / consistent via X | SAVLA: ablation (θ̂ = 0); | C = X: matched;           | oracle                     |
    |                              | GR00T: MISMATCH          | C != X: MISMATCH          |                            |
    | consistent, true angle       | SAVLA: ablation;         | wrapper (any C)           | oracle-angle: matched;     |
    |                              | GR00T: MISMATCH          |                           | oracle-view: oracle        |

wrapper: a canonicalizer around a head trained without one (the paper's "GR00T N1.5 +
canonicalization (full)"); ablation/oracle: the paper's SAVLA w/o canonicalization, + true angle,
+ true view, on the same head. MISMATCH (raw views to a baseline trained on canonical views, whose
state and actions then stay unrotated too; or another canonicalizer than the head's) is refused
unless `allow_frontend_mismatch` (`--allow-frontend-mismatch`) asks for it. metrics.json records
both front ends, the relation and whether a mismatch was allowed (`frontend`).

Output artifact: episodes.jsonl (one line per episode), metrics.json (success per angle and per
task with Wilson 95 % intervals, the paper's angle means, the front ends, `profile`),
success_vs_angle.png, videos/*.mp4. Only query steps render (plus every step of the few video
episodes): robosuite's camera observations are off, so env.step never renders.

Profile (always on; two clock reads per phase): each episode's record holds `phases_s`, its wall
time split into PHASES: physics (env.step, no rendering), reset (the scene reset: LIBERO rebuilds
the model and its render context the first time an env sees an init state's scene; a repeat, e.g.
the same init state at another angle, replays that rebuild without rebuilding, `LiberoEnv.reset`),
rendering (the two cameras at query steps), canonicalizer
(theta_hat and the warp), backbone, head (normalization and sampling) and other (the rest: python,
bookkeeping, video files). metrics.json's `profile` sums them over the episodes, with each
phase's fraction and `non_physics_fraction` (1 - physics). Env creation per task and loading the
policy lie outside episodes and are not counted. The timers change no result or action. Metrics count
each episode key (task, angle, seed, init) once; parts written by `--workers` processes belong to
the run that made them (an interrupted run's parts are folded in, deduplicated, on resume).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from savla_cli.policy import frontend as FE
from savla_cli.policy.treatments import ORACLE_TREATMENTS, TREATMENTS
from savla_cli.report import stats
from savla_cli.infra import ui
from savla_cli.report.plots import plot_success
from savla_cli.infra.errors import UserError
from savla_cli.infra.specs import check_angles
from savla_cli.infra.store import Artifact, BuildContext, Store
from savla_cli.infra.options import options_from
from savla_cli.rollout.episodes import (
    Episode,
    MAX_STEPS,
    N_INIT_STATES,
    WAIT_STEPS,
    check_init_states,
    eval_init_states,
    parse_shard,
    plan,
    shard,
)
from savla_cli.rollout.runner import _key, _run_all, head_folder
from savla_cli.rollout.frontends import check_frontend
from savla_cli.rollout.records import fold_parts, profile

STAGE = "eval"
VERSION = 1
KIND = "eval"
MAX_STEPS_LIMIT = 10_000  # --max-steps bound
MAX_SEEDS = 100  # --seeds bound
EVAL_TREATMENTS = tuple(t for t in TREATMENTS if t not in ORACLE_TREATMENTS)  # closed loop: no true render


@dataclass(frozen=True)
class Options:
    """eval's knobs, checked on construction: a bad value raises the one-line UserError naming its
    flag (the suite's task count is read from LIBERO's task list, no simulator runs). What needs the
    head (n_exec against its chunk length, its canonicalizer, the front-end rule) `prepare` checks.
    Episodes: every task, angle and seed runs `init_states` (default 0..episodes_per_angle-1,
    10 when neither is given). `workers` (local processes) and `allow_frontend_mismatch` (a guard:
    the same episodes run) are not hashed; `shard_spec` (i/n) is, as the shard of episodes it runs.
    `device` (where the head, backbone and canonicalizer run; not hashed) and `dtype` (float32 or
    bfloat16 for all three, `savla_cli.policy.closed_loop`; hashed only when not float32, so ids stay).
    `treatment` (what is done about the warp's wedge, `savla_cli.policy.treatments`; beyond the
    paper) is hashed only when not "none"; the oracle treatments are the probe's only."""

    suite: str
    tasks: list[int]
    rotations: list[float]
    episodes_per_angle: int | None = None
    seeds: list[int] = (0,)
    canon_mode: str = "learned"
    n_exec: int = 8
    max_steps: int | None = None  # None: the suite's (MAX_STEPS)
    wait_steps: int = WAIT_STEPS
    videos: int = 0
    workers: int = 1  # not hashed
    shard_spec: str | None = None
    checkpoint: int | None = None
    init_states: list[int] | None = None
    allow_frontend_mismatch: bool = False  # not hashed
    device: str = "cpu"  # not hashed
    dtype: str = "float32"  # hashed only when not float32
    treatment: str = "none"  # the warp's wedge (savla_cli.policy.treatments); hashed only when not none

    def __post_init__(self):
        from savla_cli.infra.device import resolve_device, resolve_dtype
        from savla_cli.sim.env import SUITES, num_tasks

        resolve_device(self.device)
        resolve_dtype(self.dtype)

        suite, tasks = self.suite, self.tasks
        if suite not in SUITES:
            raise UserError(f"--suite: unknown suite '{suite}'; choose one of {', '.join(SUITES)}")
        if self.canon_mode not in FE.CANON_MODES:
            raise UserError(f"--canon-mode: '{self.canon_mode}' is not one of {', '.join(FE.CANON_MODES)}")
        if self.treatment not in EVAL_TREATMENTS:
            raise UserError(
                f"--treatment: '{self.treatment}' is not one of {', '.join(EVAL_TREATMENTS)} (the oracle treatments "
                "need the true canonical render of every query: savla probe runs them)"
            )
        if self.treatment != "none" and self.canon_mode not in FE.WARPING_MODES:
            raise UserError(
                f"--treatment {self.treatment}: treats the warp's wedge, so it needs --canon-mode "
                f"{' or '.join(FE.WARPING_MODES)}"
            )
        n = num_tasks(suite)
        if not tasks:
            raise UserError("--tasks: give at least one task")
        bad = [t for t in tasks if not 0 <= t < n]
        if bad:
            raise UserError(
                f"--tasks: {bad[:10]}{' ...' if len(bad) > 10 else ''} out of range: {suite} has {n} tasks (0-{n - 1})"
            )
        if len(set(tasks)) != len(tasks):
            raise UserError(f"--tasks: {list(tasks)} repeats a task; give each once")
        check_angles([float(a) for a in self.rotations], "--rotations")
        seeds = self.seed_list()
        if not 1 <= len(seeds) <= MAX_SEEDS or len(set(seeds)) != len(seeds):
            raise UserError(f"--seeds: give 1-{MAX_SEEDS} distinct seeds (got {len(seeds)})")
        epa = self.episodes_per_angle
        if self.init_states is not None:
            inits = check_init_states(self.init_states)
            if epa is not None and epa != len(inits):
                raise UserError(
                    f"--episodes-per-angle: {epa} disagrees with --init-states, which gives "
                    f"{len(inits)}; drop --episodes-per-angle (the init states define the episodes)"
                )
        elif not 1 <= (10 if epa is None else int(epa)) <= N_INIT_STATES:
            raise UserError(
                f"--episodes-per-angle: must be in 1-{N_INIT_STATES} (LIBERO has {N_INIT_STATES} fixed "
                f"init states per task)"
            )
        if self.max_steps is not None and not 1 <= int(self.max_steps) <= MAX_STEPS_LIMIT:
            raise UserError(
                f"--max-steps: {self.max_steps} must be in 1-{MAX_STEPS_LIMIT} (steps per episode; leave "
                f"it out for the suite's limit, {MAX_STEPS[suite]} for {suite})"
            )
        if self.wait_steps < 0:
            raise UserError(f"wait_steps: {self.wait_steps} must be >= 0")
        if self.n_exec < 1:
            raise UserError("--n-exec: must be at least 1")
        if self.videos < 0:
            raise UserError("--videos: must be 0 or more")
        if self.workers < 1:
            raise UserError("--workers: must be at least 1")
        parse_shard(self.shard_spec)

    def seed_list(self) -> list[int]:
        return [int(x) for x in self.seeds]

    def inits(self) -> list[int]:
        """The init states of every (task, angle, seed), sorted."""
        if self.init_states is not None:
            return check_init_states(self.init_states)
        return list(range(10 if self.episodes_per_angle is None else int(self.episodes_per_angle)))

    def shard(self) -> tuple[int, int]:
        return parse_shard(self.shard_spec)

    def params(self) -> dict:
        """The artifact's hashed params. checkpoint and init_states only when given and not the
        default, so the ids of final-head evals on init states 0..n-1 stay as they were."""
        inits = self.inits()
        steps = MAX_STEPS[self.suite] if self.max_steps is None else int(self.max_steps)
        p = {
            "suite": self.suite,
            "tasks": list(self.tasks),
            "rotations": [float(a) for a in self.rotations],
            "episodes_per_angle": len(inits),
            "seeds": self.seed_list(),
            "canon_mode": self.canon_mode,
            "n_exec": self.n_exec,
            "max_steps": steps,
            "wait_steps": self.wait_steps,
            "videos": self.videos,
            "shard": list(self.shard()),
        }
        if self.checkpoint is not None:
            p["checkpoint"] = int(self.checkpoint)
        if inits != list(range(len(inits))):
            p["init_states"] = inits
        if self.treatment != "none":
            p["treatment"] = self.treatment
        from savla_cli.infra.device import hash_dtype

        return hash_dtype(p, self.dtype)

    def dtype_name(self) -> str:
        """The canonical --dtype name ("bf16" -> "bfloat16")."""
        from savla_cli.infra.device import canonical_dtype

        return canonical_dtype(self.dtype)

    def placement(self) -> dict:
        """{"device", "dtype"} as the episodes run them (resolved: "auto" -> cuda or cpu); not hashed."""
        from savla_cli.infra.device import resolve_device

        return {"device": str(resolve_device(self.device)), "dtype": self.dtype_name()}

    def episodes(self) -> list[Episode]:
        """This shard's episodes, in plan order."""
        return shard(
            plan(list(self.tasks), [float(a) for a in self.rotations], self.seed_list(), self.inits()), *self.shard()
        )


@dataclass
class Prepared:
    """What `run` builds, checked: the params and inputs that make the id, the episodes, the
    front-end record."""

    params: dict
    inputs: dict
    episodes: list
    meta: dict
    canon: Artifact | None
    frontend: dict
    options: Options | None = None


def prepare(
    store: Store, head: Artifact, options: Options | None = None, *, canon: Artifact | None = None, **knobs
) -> Prepared:
    """Check every argument against the head and work out the eval's params, inputs and episodes
    (no episode runs). The knobs are `Options` (given whole, or as keyword arguments); `canon` is a
    fit-canon artifact for canon_mode "learned" (default: the one the head's features were made with)."""
    opts = options_from(Options, options, knobs, "evaluate.prepare")
    canon_mode, n_exec = opts.canon_mode, opts.n_exec
    meta = json.loads((head_folder(head, opts.checkpoint) / "head.json").read_text())
    horizon = int(meta["config"]["horizon"])
    if not 1 <= n_exec <= horizon:
        raise UserError(f"--n-exec: {n_exec} must be in 1-{horizon} (the head's chunk length)")
    if canon_mode == "learned" and canon is None and meta.get("canon"):
        canon = store.get(meta["canon"])
    if canon_mode == "learned" and canon is None:
        raise UserError(
            "--canon-mode learned needs a canonicalizer: pass --canon REF (a fit-canon artifact), "
            "or use --canon-mode none / oracle-angle / oracle-view"
        )
    if canon_mode != "learned":
        canon = None
    if canon is not None:
        from savla_cli.canon import require_canonicalizer

        require_canonicalizer(canon, flag="--canon")
    fe = check_frontend(store, head, meta, canon_mode, canon, opts.allow_frontend_mismatch)
    inputs = {"head": head, **({"canon": canon} if canon else {})}
    return Prepared(opts.params(), inputs, opts.episodes(), meta, canon, fe, opts)


def run(
    store: Store,
    head: Artifact,
    options: Options | None = None,
    *,
    canon: Artifact | None = None,
    name: str | None = None,
    force: bool = False,
    **knobs,
) -> Artifact:
    """Run (or find) an eval; see `Options` and `prepare` for the arguments and the module docstring
    for the rules."""
    opts = options_from(Options, options, knobs, "evaluate.run")
    p = prepare(store, head, opts, canon=canon)
    params, episodes, meta, canon = p.params, p.episodes, p.meta, p.canon
    canon_mode, suite, videos, workers = opts.canon_mode, opts.suite, opts.videos, opts.workers
    video_keys = {_key(e) for e in episodes[:videos]}
    order = {_key(e): j for j, e in enumerate(episodes)}

    placement = opts.placement()
    run_params = dict(params, **placement)  # what the episodes run with; only `params` is hashed

    def work(tmp: Path, ctx: BuildContext) -> dict:
        out = tmp / "episodes.jsonl"
        done = fold_parts(tmp, order)  # an interrupted run's records, each episode once
        done_keys = {stats.episode_key(r) for r in done}
        todo = [e for e in episodes if _key(e) not in done_keys]
        if done:
            ui.log(f"resuming: {len(done)} of {len(episodes)} episodes already done")
        started = time.time()
        _run_all(
            store,
            head,
            canon,
            run_params,
            todo,
            out,
            tmp / "videos" if videos else None,
            video_keys,
            workers,
            len(done),
            len(episodes),
        )
        wall = time.time() - started
        records = fold_parts(tmp, order)
        missing = len(episodes) - len(records)
        if missing:
            raise RuntimeError(f"eval: {missing} planned episodes have no record; rerun to resume")
        metrics = stats.summarize(records)
        errs = [r["theta_abs_err_deg_mean"] for r in records if r["theta_abs_err_deg_mean"] is not None]
        metrics.update(
            {
                "head": meta["head"],
                "canon_mode": canon_mode,
                **({"treatment": opts.treatment} if opts.treatment != "none" else {}),  # none: metrics as before
                "suite": suite,
                "init_states": eval_init_states(params),
                "frontend": p.frontend,
                "theta_abs_err_deg_mean": float(np.mean(errs)) if errs else None,
                "wall_s_this_run": round(wall, 2),
                "episodes_this_run": len(todo),
                "episodes_per_hour": round(3600 * len(todo) / wall, 1) if todo and wall > 0 else None,
                "mean_steps": float(np.mean([r["steps"] for r in records])) if records else None,
                "profile": profile(records),
                **placement,
            }
        )
        plot_success(tmp / "success_vs_angle.png", {f"{meta['head']} ({canon_mode})": metrics})
        return metrics

    return store.build(
        STAGE,
        version=VERSION,
        kind=KIND,
        params=params,
        inputs=p.inputs,
        work=work,
        name=name,
        force=force,
        resumable=True,
        simulator_dependent=True,
    )  # its output depends on the simulator's version
