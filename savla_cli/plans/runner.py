"""Experiment plans: one TOML file that expands into the stage commands of a whole experiment.

A plan (see `experiments/spatial.toml`) has a `[plan]` table (`name`, `description`,
`default_scale`), one `[scales.<name>]` table per scale (the knobs: demos, steps, episodes) and
an ordered list of `[[steps]]`. A step is one of:

- `run = "<savla command line>"`: a stage command. `{knob}` is replaced by the scale's value
  (`--set knob=value` overrides it), `@<step id>` by what that step produced: the artifact name
  of a `run` step (every run step is given `--name <plan>-<scale>-<id>`), the chosen flags of a
  `choose_checkpoint` step. References are the dependencies: a step starts only after the steps
  it names have finished.
- `choose_checkpoint = ["<eval step id>", ...]`: checkpoint screening. Of the listed evals (one
  head's checkpoints on the screening init states) the one with the highest success wins, ties
  going to the later training step; its value is `--checkpoint K` (or nothing for the final
  weights), for the later evals of that head.
- `gate = {evals = [...], min_success = 0.6}`: the competence gate. It passes when every listed
  eval's overall success is at least `min_success`; otherwise the plan stops there (every later
  step waits on a gate), saying which evals failed, unless `--past-gate` is given.

Running is resumable at two levels: every stage is a cache hit when its artifact exists, and
the runner records each finished step (its expanded command and the artifact id it produced)
in `<store>/plans/<plan>-<scale>/state.json`, so a rerun skips those steps without starting a
process. Each step's output goes to `<store>/plans/<plan>-<scale>/logs/<id>.log`; with
`--export DIR` each finished step's small results are also copied to `DIR/<artifact name>`
(`savla_cli.formats.export`), to commit; `--export-whole` exports heads, canonicalizers, evals and
reports whole (weights included), and `--import-from DIR` puts such exports and their records back
into a store on another machine. A step that finished before (its record matches and its artifact is
there) needs nothing upstream: its dependencies are not run unless it has to run again, so a plan
whose heads were imported finishes its evals without rebuilding the demos and features they came
from. A record only counts while the artifacts of the run steps it names that did run are the very
inputs its artifact was made from (a head rebuilt under the same name reruns its evals). With `--jobs N`
up to N independent steps run at once, each with `OMP_NUM_THREADS = max(1, free // N)`, free being
the cores the load average leaves free, less one, when the plan starts (`savla_cli.infra.threads.default_threads`,
or $OMP_NUM_THREADS): two one-thread processes share two cores, and a two-thread torch process
beside another busy one runs many times slower. Read once at the start, as the plan's own steps
would count in the load average later.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from savla_cli.infra.errors import UserError
from savla_cli.infra.store import PLANS, Artifact, Store, write_json_atomic
from savla_cli.infra.threads import default_threads

STEP_ID = re.compile(r"^[a-z0-9][a-z0-9-]*$")
REF = re.compile(r"@([a-z0-9][a-z0-9-]*)")
KNOB = re.compile(r"\{([a-z_][a-z0-9_]*)\}")


@dataclass
class Step:
    id: str
    kind: str  # run | choose | gate
    text: str = ""  # the run command before expansion
    evals: list[str] = field(default_factory=list)  # choose / gate
    min_success: float = 0.0  # gate
    deps: list[str] = field(default_factory=list)
    command: list[str] = field(default_factory=list)  # expanded argv (run steps), after knobs


@dataclass
class Plan:
    path: Path
    name: str
    scale: str
    description: str
    knobs: dict
    steps: list[Step]

    @property
    def prefix(self) -> str:
        return f"{self.name}-{self.scale}"

    def artifact_name(self, step_id: str) -> str:
        return f"{self.prefix}-{step_id}"

    def step(self, step_id: str) -> Step:
        return next(s for s in self.steps if s.id == step_id)


def load(path: Path | str, scale: str | None = None, overrides: dict[str, str] | None = None) -> Plan:
    """Read and check a plan file; knobs are substituted, references are checked (not resolved)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"PLAN: no plan file at {path}")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"PLAN: {path} is not valid TOML ({e})") from None
    head = doc.get("plan") or {}
    name = str(head.get("name") or "")
    if not STEP_ID.match(name):
        raise UserError(f"PLAN: {path} needs [plan] name = '<lowercase-name>'")
    scales = doc.get("scales") or {}
    if not scales:
        raise UserError(f"PLAN: {path} defines no [scales.<name>] table")
    scale = scale or head.get("default_scale") or next(iter(scales))
    if scale not in scales:
        raise UserError(f"--scale: '{scale}' is not a scale of {path.name}; it has {', '.join(scales)}")
    if not isinstance(scale, str) or not STEP_ID.match(scale):  # it names a folder of the store
        raise UserError(f"PLAN: {path} has a scale '{scale}' that is not a lowercase name (letters, digits, '-')")
    knobs = {k: v for k, v in scales[scale].items()}
    for key, value in (overrides or {}).items():
        if key not in knobs:
            raise UserError(f"--set: '{key}' is not a knob of scale '{scale}'; knobs: {', '.join(sorted(knobs))}")
        knobs[key] = value
    raw_steps = doc.get("steps") or []
    if not raw_steps:
        raise UserError(f"PLAN: {path} has no [[steps]]")
    steps: list[Step] = []
    seen: set[str] = set()
    last_gate: str | None = None
    for i, raw in enumerate(raw_steps):
        sid = str(raw.get("id") or "")
        where = f"PLAN: {path.name} step {i + 1} ({sid or 'no id'})"
        if not STEP_ID.match(sid):
            raise UserError(f"{where}: needs id = '<lowercase-id>'")
        if sid in seen:
            raise UserError(f"{where}: id '{sid}' is used twice")
        kinds = [k for k in ("run", "choose_checkpoint", "gate") if k in raw]
        if len(kinds) != 1:
            raise UserError(f"{where}: give exactly one of run, choose_checkpoint, gate")
        if "run" in raw:
            text = _knobs(str(raw["run"]), knobs, where)
            step = Step(sid, "run", text=text, deps=REF.findall(text))
        elif "choose_checkpoint" in raw:
            evals = [str(e) for e in raw["choose_checkpoint"]]
            step = Step(sid, "choose", evals=evals, deps=list(evals))
        else:
            g = raw["gate"]
            try:
                evals, thr = [str(e) for e in g["evals"]], float(_knobs(str(g.get("min_success", 0.6)), knobs, where))
            except (KeyError, TypeError, ValueError):
                raise UserError(f"{where}: gate needs {{evals = [...], min_success = 0.6}}") from None
            step = Step(sid, "gate", evals=evals, min_success=thr, deps=list(evals))
        for d in step.deps:
            if d not in seen:
                raise UserError(f"{where}: refers to '{d}', which is not an earlier step")
        if last_gate and last_gate not in step.deps:
            step.deps.append(last_gate)
        for d in step.deps:
            if step.kind != "run" and steps and _kind(steps, d) not in ("run", "gate"):
                raise UserError(f"{where}: '{d}' must be a run step")
        if step.kind == "gate":
            last_gate = sid
        steps.append(step)
        seen.add(sid)
    return Plan(path, name, scale, str(head.get("description") or ""), knobs, steps)


def _kind(steps: list[Step], sid: str) -> str:
    return next(s.kind for s in steps if s.id == sid)


def _knobs(text: str, knobs: dict, where: str) -> str:
    def sub(m: re.Match) -> str:
        if m.group(1) not in knobs:
            raise UserError(f"{where}: uses {{{m.group(1)}}}, which the scale does not define")
        return str(knobs[m.group(1)])

    return KNOB.sub(sub, text)


def expand(plan: Plan, step: Step, values: dict[str, str]) -> list[str]:
    """The argv of a run step (without the program), `@refs` replaced by `values`."""
    text = REF.sub(lambda m: values.get(m.group(1), f"@{m.group(1)}"), step.text)
    argv = shlex.split(text)
    if "--name" not in argv:
        argv += ["--name", plan.artifact_name(step.id)]
    return argv


def placeholder_values(plan: Plan) -> dict[str, str]:
    """What `@refs` stand for before anything ran (for a dry run)."""
    return {s.id: plan.artifact_name(s.id) if s.kind == "run" else f"<{s.id}>" for s in plan.steps}


# ------------------------------------------------------------------------------------ running


class Runner:
    """Runs a plan's steps as `savla` subprocesses against one store (see the module docstring)."""

    def __init__(
        self,
        plan: Plan,
        store: Store,
        *,
        jobs: int = 1,
        past_gate: bool = False,
        only: set[str] | None = None,
        log: Callable[[str], None] = print,
        program: list[str] | None = None,
        export_dir: Path | None = None,
        export_whole: bool = False,
        import_from: Path | None = None,
        snapshot_every: float = 0.0,
    ):
        if jobs < 1:
            raise UserError("--jobs: must be at least 1")
        self.plan, self.store, self.jobs, self.past_gate, self.log = plan, store, jobs, past_gate, log
        self.only = only
        self.export_dir = export_dir  # each finished step's small results go here (savla export)
        self.export_whole = export_whole  # ... and heads, canonicalizers, evals, reports whole
        if export_whole and export_dir is None:
            raise UserError("--export-whole: exports into the --export folder; give --export DIR too")
        if snapshot_every < 0:
            raise UserError("--snapshot-every: minutes, 0 (off) or more")
        if snapshot_every and export_dir is None:
            raise UserError("--snapshot-every: snapshots into the --export folder; give --export DIR too")
        self.snapshot_every = snapshot_every  # minutes between in-flight snapshots into export_dir
        self._snapped = time.time()
        self.program = program or [sys.executable, "-m", "savla_cli"]
        self.folder = store.root / PLANS / plan.prefix
        self.state_path = self.folder / "state.json"
        self.state: dict = _read_state(self.state_path)
        self.values: dict[str, str] = {}
        self.summary: list[dict] = []
        self.pruned: set[str] = set()  # steps not needed: all that named them finished before
        if import_from is not None:
            self.import_exports(import_from)

    def _save_state(self, updates: dict) -> None:
        """Merge `updates` (step id -> record) into state.json under a lock, over what the file
        holds now: another runner on this store may have recorded steps since this one read it,
        and a write from memory would lose them. The runner's state becomes the merged one."""
        self.folder.mkdir(parents=True, exist_ok=True)
        with _locked(self.folder / ".state.lock"):
            disk = _read_state(self.state_path, corrupt_ok=True)
            self.state = {**self.state, **disk, **updates}
            write_json_atomic(self.state_path, self.state)

    # --- another machine's results ------------------------------------------------------
    def import_exports(self, folder: Path) -> list[str]:
        """Put the whole exports in `folder` (a plan's --export --export-whole folder) of this plan's
        run steps into the store, and their records from its plan_state.json into the plan's
        state; returns the step ids imported. A name the store gives another artifact is kept."""
        from savla_cli.formats import export as ex

        if not folder.is_dir():
            raise UserError(f"--import-from: {folder} is not a folder; give a plan's --export folder")
        records_path = folder / "plan_state.json"
        try:
            records = json.loads(records_path.read_text()) if records_path.is_file() else {}
        except (OSError, json.JSONDecodeError) as e:
            raise UserError(f"--import-from: {records_path} cannot be read ({e}); export the plan again") from None
        done = []
        copied = [sid for sid, rec in records.items() if sid not in self.state and isinstance(rec, dict)]
        for sid in copied:  # the other steps' records: what the imported ones came from, to check
            self.state[sid] = records[sid]  # their commands against the plan's (`_unchanged`)
        for step in self.plan.steps:
            sub = folder / self.plan.artifact_name(step.id)
            rec = records.get(step.id)
            if step.kind != "run" or not rec or not ex.is_whole(sub):
                continue
            stage, aid = ex.read_id(sub)
            if rec.get("artifact") != aid:
                self.log(f"--import-from: {sub.name} is {aid[:12]} but its record says {rec.get('artifact')}; skipped")
                continue
            try:
                current = self.store.resolve(self.plan.artifact_name(step.id)).id
            except UserError:
                current = None
            if current not in (None, aid):
                self.log(f"--import-from: the store's {sub.name} is another artifact ({current[:12]}); kept it")
                continue
            _, status = ex.import_whole(self.store, sub)
            self.state[step.id] = rec
            done.append(step.id)
            self.log(f"--import-from: {step.id} {stage}/{aid[:12]} {status}")
        if done or copied:
            self._save_state({sid: self.state[sid] for sid in [*copied, *done]})
        for snap in ex.in_flight_snapshots(folder):  # unfinished builds: resumed once their inputs are rebuilt
            try:
                stage, aid, status = ex.restore_in_flight(self.store, snap)
            except UserError as e:  # that build starts over; the plan itself can still run
                self.log(f"--import-from: in flight: {snap.name} not restored ({e})")
                continue
            self.log(f"--import-from: in flight: {stage} {aid[:12]} {status}")
        if not done:
            self.log(f"--import-from: no whole export of this plan's steps in {folder}")
        return done

    def snapshot(self, why: str) -> None:
        """Snapshot the store's unfinished trainings and evals into the export folder's in-flight/
        (`savla export --in-flight`); a failure is logged, never raised."""
        from savla_cli.formats.export import snapshot_in_flight

        self._snapped = time.time()
        try:
            recs = snapshot_in_flight(self.store, self.export_dir)
        except (UserError, OSError) as e:
            self.log(f"--snapshot-every: not taken ({e})")
            return
        self.log(
            f"in-flight snapshot ({why}): "
            + (
                "; ".join(
                    f"{r['stage']} {r['id'][:12]} "
                    + (f"{r['bytes'] / 2**20:.1f} MiB" if r["status"] == "copied" else r["status"])
                    for r in recs
                )
                or "nothing in flight"
            )
        )

    # --- step kinds ---------------------------------------------------------------------
    def _recorded(self, step: Step) -> Artifact | None:
        """The recorded artifact of a run step whose name still points at it, or None."""
        rec = self.state.get(step.id)
        if step.kind != "run" or not rec:
            return None
        try:
            art = self.store.resolve(self.plan.artifact_name(step.id))
        except UserError:
            return None
        return art if art.id == rec.get("artifact") else None

    def _done_before(self, step: Step, argv: list[str], finished: set[str] = frozenset()) -> str | None:
        rec = self.state.get(step.id)
        art = self._recorded(step) if rec and rec.get("argv") == argv else None
        if art is None:
            return None
        made_from = set(art.inputs.values())
        for d in step.deps:  # what ran upstream in this run must be what the artifact was made from
            if d in finished and self.plan.step(d).kind == "run":
                if self.store.resolve(self.plan.artifact_name(d)).id not in made_from:
                    self.log(f"{step.id}: {self.plan.artifact_name(d)} is not the artifact it was made from; rerun")
                    return None
        return art.id

    def _finish_run(self, step: Step, argv: list[str], seconds: float, cached: bool) -> None:
        art = self.store.resolve(self.plan.artifact_name(step.id))
        self.values[step.id] = self.plan.artifact_name(step.id)
        if not cached:
            rec = {
                "argv": argv,
                "artifact": art.id,
                "stage": art.stage,
                "seconds": round(seconds, 1),
                "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
            }
            self._save_state({step.id: rec})
        rec = self.state.get(step.id, {})
        self.summary.append(
            {"step": step.id, "artifact": f"{art.stage}/{art.id}", "seconds": rec.get("seconds"), "skipped": cached}
        )
        if self.export_dir is not None:
            self._export(art, self.plan.artifact_name(step.id))

    def _export(self, art, name: str) -> None:
        """Copy a finished step's small results and the plan's state out of the store; a failure is
        logged, not raised: hours of computing must not stop over a copy that the next run redoes."""
        from savla_cli.formats.export import export, whole_refusal

        whole = self.export_whole and not whole_refusal(art)
        try:
            export(art, self.export_dir / name, whole=whole, store=self.store)
            with _locked(self.folder / ".state.lock"):  # another runner of this store may export here too
                path = self.export_dir / "plan_state.json"
                write_json_atomic(path, {**_read_state(path, missing_ok=True, corrupt_ok=True), **self.state})
        except (UserError, OSError) as e:
            self.log(f"--export: {name} not exported ({e}); the step itself is done")

    def _eval_metrics(self, step_id: str) -> tuple[dict, dict]:
        art = self.store.resolve(self.plan.artifact_name(step_id), kind="eval", flag=f"plan step {step_id}")
        return art.metrics, art.params

    def choose(self, step: Step) -> str:
        best = None
        for sid in step.evals:
            m, p = self._eval_metrics(sid)
            ck = p.get("checkpoint")
            order = (m["success"]["rate"] or 0.0, float("inf") if ck is None else ck)
            self.log(
                f"  screening {sid}: checkpoint {ck if ck is not None else 'final'}, success "
                f"{m['success']['successes']}/{m['success']['n']}"
            )
            if best is None or order > best[0]:
                best = (order, ck, sid)
        _, ck, sid = best
        value = "" if ck is None else f"--checkpoint {ck}"
        self.log(f"{step.id}: chose {sid} ({'final weights' if ck is None else f'step {ck}'})")
        self.summary.append({"step": step.id, "chosen": sid, "checkpoint": ck})
        return value

    def gate(self, step: Step) -> bool:
        failed = []
        for sid in step.evals:
            m, _ = self._eval_metrics(sid)
            s = m["success"]
            ok = (s["rate"] or 0.0) >= step.min_success
            self.log(
                f"  gate {sid}: {s['successes']}/{s['n']} = {100 * (s['rate'] or 0):.1f} % "
                f"({'pass' if ok else 'below'} {100 * step.min_success:.0f} %)"
            )
            if not ok:
                failed.append(f"{sid} {100 * (s['rate'] or 0):.1f} %")
        self.summary.append({"step": step.id, "gate": "pass" if not failed else "fail", "failed": failed})
        if failed and not self.past_gate:
            self.log(
                f"{step.id}: the competence gate is not passed ({'; '.join(failed)} < "
                f"{100 * step.min_success:.0f} %); later steps not run (--past-gate runs them anyway)"
            )
            return False
        return True

    # --- the schedule -------------------------------------------------------------------
    def run(self) -> bool:
        """Run every step (or those in `only` and what they need); True when all finished."""
        wanted = self._wanted()
        pending = [s for s in self.plan.steps if s.id in wanted]
        running: dict[str, tuple[subprocess.Popen, list[str], float, object]] = {}
        finished: set[str] = set()
        stopped = False
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "logs").mkdir(exist_ok=True)
        threads = max(1, default_threads() // self.jobs)
        # SIGTERM (kill, a session's end) and SIGHUP (a closed terminal) must not orphan the steps:
        # they would keep computing beside a rerun (which then waits on their locks); exit through
        # `finally` instead. (SIGINT already does, as KeyboardInterrupt.)
        previous = {s: signal.signal(s, _exit_on_signal) for s in STOP_SIGNALS} if _main_thread() else None
        try:
            while pending or running:
                progressed = False
                for step in list(pending):
                    if stopped or any(d not in finished and d not in self.pruned for d in step.deps):
                        continue
                    if step.kind != "run":
                        pending.remove(step)
                        if step.kind == "choose":
                            self.values[step.id] = self.choose(step)
                        elif not self.gate(step):
                            stopped = True
                            continue
                        finished.add(step.id)
                        progressed = True
                        continue
                    argv = expand(self.plan, step, self.values)
                    done = self._done_before(step, argv, finished)
                    if not done and any(d in self.pruned for d in step.deps):
                        back = self._unprune(step)  # it must run after all: so must what it needs
                        ids = {s.id for s in pending} | back
                        pending = [s for s in self.plan.steps if s.id in ids]
                        self.log(f"{step.id}: must run again; first {', '.join(sorted(back))}")
                        progressed = True
                        continue
                    if done:
                        pending.remove(step)
                        self.log(f"{step.id}: done before ({done[:12]}), skipped")
                        self._finish_run(step, argv, 0.0, cached=True)
                        finished.add(step.id)
                        progressed = True
                        continue
                    if len(running) >= self.jobs:
                        continue
                    pending.remove(step)
                    logf = open(self.folder / "logs" / f"{step.id}.log", "w")
                    env = dict(os.environ, SAVLA_DATA=str(self.store.root))
                    if self.jobs > 1 or "OMP_NUM_THREADS" not in env:
                        env["OMP_NUM_THREADS"] = str(threads)
                    self.log(f"{step.id}: savla {shlex.join(argv)}")
                    # its own process group: a stage's worker processes (collect --workers, eval
                    # --workers) are stopped with it, not left computing as orphans
                    proc = subprocess.Popen(
                        [*self.program, *argv], stdout=logf, stderr=subprocess.STDOUT, env=env, start_new_session=True
                    )
                    running[step.id] = (proc, argv, time.time(), logf)
                    progressed = True
                for sid, (proc, argv, t0, logf) in list(running.items()):
                    if proc.poll() is None:
                        continue
                    logf.close()
                    del running[sid]
                    progressed = True
                    if proc.returncode != 0:
                        tail = _tail(self.folder / "logs" / f"{sid}.log")
                        stopped = True
                        self._wait(running)
                        raise UserError(
                            f"plan step {sid} failed (exit {proc.returncode}): {tail}; "
                            f"log: {self.folder / 'logs' / f'{sid}.log'}"
                        )
                    self.log(f"{sid}: finished in {time.time() - t0:.0f} s")
                    self._finish_run(self.plan.step(sid), argv, time.time() - t0, cached=False)
                    finished.add(sid)
                if stopped and not running:
                    break
                if self.snapshot_every and running and time.time() - self._snapped >= 60 * self.snapshot_every:
                    self.snapshot(f"every {self.snapshot_every:g} min")
                if not progressed:
                    if not running:  # nothing can start and nothing runs: a dependency outside `only`
                        break
                    time.sleep(0.5)
        finally:
            stopped_early = bool(running)
            for proc, *_ in running.values():
                _signal_group(proc, signal.SIGTERM)
            for proc, *_ in running.values():
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    pass
                _signal_group(proc, signal.SIGKILL)  # what is left of the group: workers that outlived it
            if self.snapshot_every:  # the steps are stopped: a last snapshot of what they left,
                if _main_thread():  # not cut short by a second signal
                    for s in STOP_SIGNALS:
                        signal.signal(s, signal.SIG_IGN)
                self.snapshot("stopped" if stopped_early else "end of run")
            if previous is not None:
                for s, handler in previous.items():
                    signal.signal(s, handler)
        not_needed = [  # what was left out still appears, first, with what it cost when built
            {
                "step": s.id,
                "artifact": f"{self.state[s.id].get('stage')}/{self.state[s.id].get('artifact')}",
                "seconds": self.state[s.id].get("seconds"),
                "skipped": True,
                "not_needed": True,
            }
            for s in self.plan.steps
            if s.id in self.pruned and s.id in self.state
        ]
        self.summary[:0] = not_needed
        write_json_atomic(
            self.folder / "summary.json",
            {"plan": str(self.plan.path), "scale": self.plan.scale, "knobs": self.plan.knobs, "steps": self.summary},
        )
        return not stopped and not pending

    def _wanted(self) -> set[str]:
        """The steps to visit: those of `only` (default: every step no other step names) and what
        they need. A run step that finished before needs only the choose and gate steps it names
        (their values are part of its command), not the run steps upstream: those are `pruned`
        unless another step needs them."""
        if self.only:
            unknown = self.only - {s.id for s in self.plan.steps}
            if unknown:
                raise UserError(f"--only: no step {', '.join(sorted(unknown))} in {self.plan.path.name}")
            roots = sorted(self.only)
        else:
            named = {d for s in self.plan.steps for d in s.deps}
            roots = [s.id for s in self.plan.steps if s.id not in named]
        self._want: set[str] = set()
        self._same: dict[str, bool] = {}
        self._visit(roots)
        if self.pruned:
            self.log(
                f"not needed: {', '.join(s.id for s in self.plan.steps if s.id in self.pruned)} "
                f"(every step that names them finished before)"
            )
        return set(self._want)

    def _visit(self, roots: list[str]) -> set[str]:
        """Add `roots` and what they need to the wanted steps; returns the steps added."""
        added, todo = set(), list(roots)
        while todo:
            sid = todo.pop()
            if sid in self._want:
                continue
            self._want.add(sid)
            self.pruned.discard(sid)
            added.add(sid)
            step = self.plan.step(sid)
            art = self._recorded(step)
            made_from = set(art.inputs.values()) if art is not None else None
            for d in step.deps:
                if made_from is not None and d not in self._want and self._unchanged(d, made_from):
                    self.pruned.add(d)
                    self.values[d] = self.plan.artifact_name(d)  # what a run step stands for
                else:
                    todo.append(d)
        return added

    def _unchanged(self, sid: str, made_into: set[str] | None) -> bool:
        """A run step may be left out for a consumer that finished before when its record is the
        consumer's input (`made_into`: the ids its artifact was made from) and, all the way up, each
        step's recorded command is what the plan expands to now: a knob changed upstream (more demos,
        more training steps) brings the chain back. A step that names a choose or gate step is never
        left out (their values are known only once they have run)."""
        step = self.plan.step(sid)
        rec = self.state.get(sid)
        if step.kind != "run" or not rec or (made_into is not None and rec.get("artifact") not in made_into):
            return False
        if sid not in self._same:
            same = all(self.plan.step(d).kind == "run" for d in step.deps)
            same = same and rec.get("argv") == expand(
                self.plan, step, {d: self.plan.artifact_name(d) for d in step.deps}
            )
            if same and step.deps:
                try:  # what it was made from: its artifact, or the manifest an import kept
                    inputs = set(self.store.lookup(rec["artifact"]).inputs.values())
                except (UserError, KeyError, TypeError):
                    inputs = None  # neither here: the commands alone are compared upstream
                same = all(self._unchanged(d, inputs) for d in step.deps)
            self._same[sid] = same
        return self._same[sid]

    def _unprune(self, step: Step) -> set[str]:
        """`step` has to run after all: bring back the pruned steps it needs (and what they need)."""
        return self._visit([d for d in step.deps if d in self.pruned])

    @staticmethod
    def _wait(running) -> None:
        for proc, *_ in running.values():
            proc.wait()


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """Signal a step's whole process group (the step and the workers it started)."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass  # the group is gone already


def _read_state(path: Path, *, missing_ok: bool = True, corrupt_ok: bool = False) -> dict:
    """A plan state file as {step id: record}; {} where it is missing. A corrupt one is a one-line
    UserError (or {} with corrupt_ok, where the caller rewrites it whole)."""
    try:
        state = json.loads(path.read_text())
        if not isinstance(state, dict) or not all(isinstance(v, dict) for v in state.values()):
            raise ValueError("not a JSON object of step records")
        return state
    except FileNotFoundError:
        if missing_ok:
            return {}
        raise
    except (OSError, ValueError, RecursionError) as e:
        if corrupt_ok:
            return {}
        raise UserError(
            f"{path}: cannot be read as a plan state ({e}); delete it, and the plan reruns what the store "
            "does not hold (the rest are cache hits)"
        ) from None


@contextlib.contextmanager
def _locked(path: Path):
    """An exclusive lock on `path` (created) while the block runs: one state writer at a time."""
    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)  # what ends a runner the way SIGINT does


def _exit_on_signal(signum, frame):
    raise SystemExit(128 + signum)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _tail(path: Path) -> str:
    """The last non-empty line of a log (the one-line error a failing stage prints)."""
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][:300] if lines else ""
