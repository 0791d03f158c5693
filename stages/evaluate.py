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
(`savla_cli.frontend.relation`):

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

import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from savla_cli import frontend as FE
from savla_cli import stats, ui
from savla_cli.plots import plot_success
from savla_cli.sim.env import scene_seed
from savla_cli.errors import UserError
from savla_cli.specs import check_angles
from savla_cli.store import Artifact, BuildContext, Store
from savla_cli.threads import default_threads
from savla_cli.timing import PhaseTimer, breakdown
from savla_cli.options import options_from

STAGE = "eval"
VERSION = 1
KIND = "eval"
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
WAIT_STEPS = 10
NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])
WRIST = "robot0_eye_in_hand"
N_INIT_STATES = 50  # LIBERO's fixed init states per task
MAX_STEPS_LIMIT = 10_000  # --max-steps bound
MAX_SEEDS = 100  # --seeds bound
PHASES = ("physics", "reset", "rendering", "canonicalizer", "backbone", "head")  # + "other" (module docstring)


@dataclass(frozen=True)
class Episode:
    task: int
    angle: float
    seed: int
    init: int

    def noise_seed(self) -> int:
        key = f"{self.seed}|{self.task}|{self.angle:g}|{self.init}".encode()
        return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") >> 1


def plan(tasks: list[int], angles: list[float], seeds: list[int], init_states) -> list[Episode]:
    """All episodes, grouped by task (one env per task), then angle, seed and init state.
    init_states: the init-state indices of each (task, angle, seed), or a count n (states 0..n-1)."""
    inits = range(init_states) if isinstance(init_states, int) else list(init_states)
    return [Episode(t, float(a), s, i) for t in tasks for a in angles for s in seeds for i in inits]


def parse_shard(spec: str | None) -> tuple[int, int]:
    if not spec:
        return 0, 1
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise UserError(f"--shard: '{spec}' must be i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise UserError(f"--shard: '{spec}' needs 0 <= i < n")
    return i, n


def shard(episodes: list[Episode], i: int, n: int) -> list[Episode]:
    """Episode k goes to shard k mod n: deterministic, balanced over tasks and angles."""
    return episodes[i::n]


# ---------------------------------------------------------------------------------- running


def head_folder(head_art: Artifact, checkpoint: int | None) -> Path:
    """The folder of the head to run: the artifact's final head, or one of its checkpoints."""
    if checkpoint is None:
        return head_art.path
    folder = head_art.path / "checkpoints" / f"step_{checkpoint:07d}"
    if not (folder / "head.json").is_file():
        have = sorted(int(p.name[5:]) for p in (head_art.path / "checkpoints").glob("step_*"))
        raise UserError(
            f"--checkpoint: the head {head_art.id[:12]} has no checkpoint at step {checkpoint}; it has {have}"
        )
    return folder


def build_policy(
    store: Store,
    head_art: Artifact,
    canon_mode: str,
    canon_art: Artifact | None,
    checkpoint: int | None = None,
    *,
    device=None,
    dtype=None,
):
    """The Policy of `savla_cli.policy` from a fit-head artifact (and a fit-canon artifact), with the
    head, backbone and canonicalizer on `device` in `dtype` (None: cpu, float32: today's path). The
    head's metadata does not record its features' backbone dtype: the backbone is built in `dtype`."""
    from savla_cli.backbones import get_backbone
    from savla_cli.heads_io import load_head
    from savla_cli.policy import Policy

    head, meta, norm = load_head(head_folder(head_art, checkpoint))
    bb = meta["backbone"]
    backbone = get_backbone(bb["name"], store=store, **bb.get("options", {}))  # Policy places it
    canonicalizer = None
    if canon_mode == "learned" and canon_art is not None:
        from savla_cli.canon.scorer import load

        canonicalizer, _ = load(canon_art.path)
    return Policy(
        head,
        meta["head"],
        backbone,
        norm,
        canonicalizer=canonicalizer,
        canon_mode=canon_mode,
        device=device,
        dtype=dtype,
    ), meta


def run_episodes(
    store: Store,
    head_id: str,
    canon_id: str | None,
    params: dict,
    episodes: list[Episode],
    out_jsonl: Path,
    video_dir: Path | None,
    video_keys: set,
    progress=None,
) -> None:
    """Run `episodes` in order, appending one JSON line per finished episode to out_jsonl."""
    if not episodes:
        return
    import torch

    from savla_cli.canon.geometry import PlaneCamera
    from savla_cli.sim import make_env
    from savla_cli.sim.rotation import RotatedScene

    torch.set_num_threads(int(params.get("threads") or default_threads()))  # a worker's share, or the free cores
    head_art = store.get(head_id)
    canon_art = store.get(canon_id) if canon_id else None
    device, dtype = params.get("device", "cpu"), params.get("dtype", "float32")
    default = device == "cpu" and dtype == "float32"  # today's path: nothing is moved or cast
    policy, meta = build_policy(
        store,
        head_art,
        params["canon_mode"],
        canon_art,
        params.get("checkpoint"),
        device=None if default else device,
        dtype=None if default else dtype,
    )
    size = int(meta["image_size"])
    for task, eps in itertools.groupby(episodes, key=lambda e: e.task):  # one env per run of one task's episodes
        with make_env(params["suite"], task, image_size=size, render=True) as env:
            camera = PlaneCamera.from_geometry(env.camera_geometry())  # canonical: before any orbit
            policy.bind_task(env.instruction, camera, env.c_ws)
            for ep in eps:
                video = (
                    video_dir / f"{_video_name(ep)}.mp4" if video_dir is not None and _key(ep) in video_keys else None
                )
                rec = run_one(env, policy, ep, params, RotatedScene, video)
                with open(out_jsonl, "a") as f:
                    f.write(json.dumps(rec) + "\n")
                if progress is not None:
                    progress(rec)


def _key(ep: Episode) -> str:
    return stats.episode_key(asdict(ep))


def _video_name(ep: Episode) -> str:
    return f"task{ep.task}_angle{ep.angle:+g}_seed{ep.seed}_init{ep.init}"


def run_one(env, policy, ep: Episode, params: dict, RotatedScene, video: Path | None) -> dict:
    """One episode -> its record, with `phases_s`: its wall time split into PHASES (module docstring)."""
    import torch

    t0 = time.time()
    timer = PhaseTimer()
    with timer("reset"):
        scene = RotatedScene(env, ep.angle, oracle_view=params["canon_mode"] == "oracle-view")
        obs = scene.reset(ep.init, seed=scene_seed(params["suite"], ep.task, ep.init))
    executed = hashlib.sha256()
    with timer("physics"):
        for _ in range(params["wait_steps"]):
            obs, _, _, _ = scene.step(NOOP)
    gen = torch.Generator().manual_seed(ep.noise_seed())
    queue: list[np.ndarray] = []
    thetas, frames = [], []
    success, steps = False, 0
    while steps < params["max_steps"]:
        render_now = not queue or video is not None
        if render_now:
            with timer("rendering"):
                tp, wr = scene.render(), env.render(WRIST)
            if video is not None:
                frames.append(np.concatenate([tp, wr], 1))
        if not queue:
            chunk, info = policy.act(tp, wr, obs.state, math.radians(ep.angle), gen, timer=timer)
            thetas.append(info["theta_hat"])
            queue = list(chunk[: params["n_exec"]])
        action = np.asarray(queue.pop(0), dtype=np.float64)
        executed.update(action.tobytes())
        with timer("physics"):
            obs, _, done, _ = scene.step(action)
        steps += 1
        if done:
            success = True
            break
    if video is not None and frames:
        from savla_cli.video import write_video as write_mp4  # H.264 yuv420p: plays everywhere

        write_mp4(video, frames, fps=20)  # LIBERO's control rate
    th = np.degrees(np.asarray(thetas)) if thetas else np.zeros(0)
    return {
        **asdict(ep),
        "success": success,
        "steps": steps,
        "queries": len(thetas),
        "theta_true_deg": ep.angle,
        "theta_hat_deg_first": float(th[0]) if len(th) else None,
        "theta_hat_deg_mean": float(th.mean()) if len(th) else None,
        "theta_abs_err_deg_mean": float(np.abs(th - ep.angle).mean()) if len(th) else None,
        "actions_sha256": executed.hexdigest(),
        "wall_s": round(time.time() - t0, 3),
        "phases_s": timer.split(PHASES),
    }


def _worker(args) -> None:
    root, head_id, canon_id, params, episodes, out_jsonl, video_dir, video_keys = args
    os.environ["LP_NUM_THREADS"] = str(params["threads"])  # llvmpipe too, before this process renders
    run_episodes(
        Store(root),
        head_id,
        canon_id,
        params,
        [Episode(**e) for e in episodes],
        Path(out_jsonl),
        Path(video_dir) if video_dir else None,
        set(video_keys),
    )


# ---------------------------------------------------------------------------------- front ends


def _canon_name(store: Store, canon_id: str) -> str:
    names = sorted(store.names_of(canon_id))
    return f"{names[0]} ({canon_id[:12]})" if names else canon_id[:12]


def training_frontend(store: Store, head: Artifact, meta: dict) -> dict:
    """The front end the head's features were made with, from their provenance (the head's
    `features` input; head.json's `canon` when that artifact is not in the store)."""
    feats_id = head.inputs.get("features") or meta.get("features")
    fe = {"kind": "raw", "canon": None, "angle": None, "augmentation": None, "features": feats_id}
    feats = None
    if feats_id:
        try:
            feats = store.lookup(feats_id)  # its manifest is enough: an imported head's features
        except UserError:
            feats = None
    if feats is not None:
        fp = feats.params
        fe["canon"] = feats.inputs.get("canon") or None
        if fp.get("recipe", "paper") == "consistent":
            fe["kind"] = "consistent"
            fe["angle"] = fp.get("consistent_angle", "estimated")
        elif fe["canon"]:
            fe["kind"] = "canonical"
        if fp.get("augment_warped"):
            fe["augmentation"] = "warped"
        elif (feats.inputs.get("rerendered") or fp.get("rerendered")) and fe["kind"] != "consistent":
            fe["augmentation"] = "re-rendered"
    elif meta.get("canon"):
        fe.update(kind="canonical", canon=meta["canon"])
    return fe


def describe_training(store: Store, fe: dict) -> str:
    """'canonical views through canonicalizer canon-a (features 1a2b3c4d5e6f)' and the like."""
    if fe["kind"] == "raw":
        text = "raw frames" + (f" with rotation augmentation ({fe['augmentation']})" if fe["augmentation"] else "")
    elif fe["kind"] == "canonical":
        text = f"canonical views through canonicalizer {_canon_name(store, fe['canon'])}"
    elif fe["canon"]:
        text = f"canonicalization-consistent views through canonicalizer {_canon_name(store, fe['canon'])}"
    else:
        text = "canonicalization-consistent views warped by the true angle"
    return text + (f" (features {fe['features'][:12]})" if fe.get("features") else "")


def describe_eval(store: Store, mode: str, canon_id: str | None) -> str:
    if mode == "none":
        return "--canon-mode none feeds raw views"
    if mode == "learned":
        return f"--canon-mode learned feeds canonical views through canonicalizer {_canon_name(store, canon_id)}"
    if mode == "oracle-angle":
        return "--canon-mode oracle-angle feeds views warped by the true angle"
    return "--canon-mode oracle-view feeds the true canonical render"


def check_frontend(
    store: Store, head: Artifact, meta: dict, canon_mode: str, canon: Artifact | None, allow_mismatch: bool
) -> dict:
    """The `frontend` record of metrics.json; a UserError for a mismatch that was not asked for
    (the table in the module docstring)."""
    fe = training_frontend(store, head, meta)
    canon_id = canon.id if canon is not None else None
    rel, why = FE.relation(fe["kind"], fe["canon"], meta["head"], canon_mode, canon_id)
    train_text, eval_text = describe_training(store, fe), describe_eval(store, canon_mode, canon_id)
    if rel == "mismatch" and not allow_mismatch:
        flag = "--canon-mode none" if canon_mode == "none" else "--canon"
        raise UserError(
            f"{flag}: the head was trained on {train_text}; {eval_text} ({why}); pass "
            f"--allow-frontend-mismatch to run this ablation"
        )
    return {
        "train": {**fe, "text": train_text},
        "eval": {"canon_mode": canon_mode, "canon": canon_id, "text": eval_text},
        "relation": rel,
        "why": why,
        "mismatch_allowed": rel == "mismatch",
    }


# ---------------------------------------------------------------------------------- the stage


def check_init_states(init_states, flag: str = "--init-states") -> list[int]:
    inits = [int(i) for i in init_states]
    if not inits:
        raise UserError(f"{flag}: give at least one init state (indices 0-{N_INIT_STATES - 1})")
    if len(set(inits)) != len(inits):
        twice = next(i for i in inits if inits.count(i) > 1)
        raise UserError(f"{flag}: init state {twice} is given twice; give each once")
    bad = [i for i in inits if not 0 <= i < N_INIT_STATES]
    if bad:
        raise UserError(f"{flag}: {bad} out of range; LIBERO has init states 0-{N_INIT_STATES - 1} per task")
    return sorted(inits)


def eval_init_states(params: dict) -> list[int]:
    """The init states an eval's params run (the default: 0..episodes_per_angle-1)."""
    return list(params.get("init_states") or range(int(params["episodes_per_angle"])))


@dataclass(frozen=True)
class Options:
    """eval's knobs, checked on construction: a bad value raises the one-line UserError naming its
    flag (the suite's task count is read from LIBERO's task list, no simulator runs). What needs the
    head (n_exec against its chunk length, its canonicalizer, the front-end rule) `prepare` checks.
    Episodes: every task, angle and seed runs `init_states` (default 0..episodes_per_angle-1,
    10 when neither is given). `workers` (local processes) and `allow_frontend_mismatch` (a guard:
    the same episodes run) are not hashed; `shard_spec` (i/n) is, as the shard of episodes it runs.
    `device` (where the head, backbone and canonicalizer run; not hashed) and `dtype` (float32 or
    bfloat16 for all three, `savla_cli.policy`; hashed only when not float32, so ids stay)."""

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

    def __post_init__(self):
        from savla_cli.device import resolve_device, resolve_dtype
        from savla_cli.sim.env import SUITES, num_tasks

        resolve_device(self.device)
        resolve_dtype(self.dtype)

        suite, tasks = self.suite, self.tasks
        if suite not in SUITES:
            raise UserError(f"--suite: unknown suite '{suite}'; choose one of {', '.join(SUITES)}")
        if self.canon_mode not in FE.CANON_MODES:
            raise UserError(f"--canon-mode: '{self.canon_mode}' is not one of {', '.join(FE.CANON_MODES)}")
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
        from savla_cli.device import hash_dtype

        return hash_dtype(p, self.dtype)

    def dtype_name(self) -> str:
        """The canonical --dtype name ("bf16" -> "bfloat16")."""
        from savla_cli.device import canonical_dtype

        return canonical_dtype(self.dtype)

    def placement(self) -> dict:
        """{"device", "dtype"} as the episodes run them (resolved: "auto" -> cuda or cpu); not hashed."""
        from savla_cli.device import resolve_device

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


def profile(records: list[dict]) -> dict | None:
    """metrics.json's `profile`: the episodes' `phases_s` summed (records from before the profile
    existed have none and are left out), shares per phase and the share outside physics."""
    b = breakdown([r.get("phases_s") for r in records])
    if b is not None:
        b["episodes"] = b.pop("runs")
        b["non_physics_fraction"] = 1.0 - b["fraction"].get("physics", 0.0)
    return b


PART_GLOB = "episodes.part*.jsonl"


def fold_parts(tmp: Path, order: dict[str, int]) -> list[dict]:
    """Fold the worker part files of this or an interrupted run into episodes.jsonl: the records
    of planned episodes, each episode key once (the first record kept), in plan order, written
    under a temporary name and renamed; then the parts are deleted. Returns the records. A line
    cut by an interruption is dropped (that episode reruns)."""
    out = tmp / "episodes.jsonl"
    parts = sorted(tmp.glob(PART_GLOB))
    records = (_read_jsonl(out) if out.exists() else []) + [r for p in parts for r in _read_jsonl(p)]
    records, _ = stats.unique_episodes(r for r in records if stats.episode_key(r) in order)
    records.sort(key=lambda r: order[stats.episode_key(r)])
    staged = tmp / ".episodes.jsonl.tmp"
    staged.write_text("".join(json.dumps(r) + "\n" for r in records))
    os.replace(staged, out)
    for p in parts:
        p.unlink()
    return records


def episode_problems(art: Artifact) -> list[str]:
    """Problems of an eval artifact's episodes.jsonl that re-hashing cannot see: episode keys
    recorded more than once (each would be counted twice)."""
    path = art.path / "episodes.jsonl"
    if not path.is_file():
        return []
    counts: dict[str, int] = {}
    for r in _read_jsonl(path):
        k = stats.episode_key(r)
        counts[k] = counts.get(k, 0) + 1
    dup = {k: c for k, c in counts.items() if c > 1}
    if not dup:
        return []
    first = next(iter(dup))
    return [
        f"duplicate episodes: {sum(dup.values()) - len(dup)} record(s) of episodes.jsonl repeat an earlier "
        f"episode key (first: task|angle|seed|init = {first})"
    ]


def _run_all(store, head, canon, params, todo, out, video_dir, video_keys, workers, n_done, n_total) -> None:
    counts = {"ok": 0, "n": 0}
    with ui.progress("eval") as bar:
        tid = bar.add_task("episodes", total=n_total, completed=n_done, info="")

        def progress(rec):
            counts["n"] += 1
            counts["ok"] += rec["success"]
            bar.update(tid, advance=1, info=f"success {counts['ok']}/{counts['n']}")

        if workers <= 1 or len(todo) <= 1:
            run_episodes(
                store, head.id, canon.id if canon else None, params, todo, out, video_dir, video_keys, progress
            )
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        threads = max(1, default_threads() // workers)  # the free cores, shared out
        chunks = [todo[j::workers] for j in range(workers)]
        parts = [out.with_name(f"episodes.part{j}.jsonl") for j in range(workers)]
        stale = [p for p in parts if p.exists()]
        if stale:  # fold_parts ran first, so a part here is not this run's: never append to it
            raise RuntimeError(f"eval: stale worker part files {[p.name for p in stale]}")
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            futs = [
                ex.submit(
                    _worker,
                    (
                        str(store.root),
                        head.id,
                        canon.id if canon else None,
                        dict(params, threads=threads),
                        [asdict(e) for e in c],
                        str(p),
                        str(video_dir) if video_dir else None,
                        sorted(video_keys),
                    ),
                )
                for c, p in zip(chunks, parts)
                if c
            ]
            for f in as_completed(futs):
                f.result()
        for p in parts:  # the caller folds them into `out` (fold_parts)
            if p.exists():
                for rec in _read_jsonl(p):
                    progress(rec)


def _read_jsonl(path: Path) -> list[dict]:
    out = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by an interruption: the episode reruns
    return out
