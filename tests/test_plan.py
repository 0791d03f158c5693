"""`savla plan`: a plan file expands into stage commands, runs what is missing, resumes, and
stops at a failed step, a failed competence gate, or a bad plan with one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import cli_result, ok_cli

ROOT = Path(__file__).resolve().parents[1]
SPATIAL = ROOT / "experiments" / "spatial.toml"
QUICKSTART = ROOT / "savla_cli" / "plans" / "quickstart.toml"


def _cli_error(args, capsys, *, logged: bool = False) -> str:
    """The one-line error of a failing `savla` call (after the plan's progress lines if `logged`)."""
    from savla_cli.cli import main

    with pytest.raises(SystemExit) as e:
        main(list(args))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert lines[-1].startswith("error:") and (logged or len(lines) <= 2), err
    return lines[-1]


@pytest.mark.parametrize("scale", ["full", "small", "smoke"])
def test_spatial_plan_expands_every_step(scale, capsys):
    from savla_cli.plans.runner import load

    plan = load(SPATIAL, scale)
    text = ok_cli(["plan", str(SPATIAL), "--scale", scale, "--dry-run"], capsys)
    commands = [ln for ln in text.splitlines() if ln.startswith("savla ")]
    assert len(commands) == sum(s.kind == "run" for s in plan.steps)
    assert not any("{" in c or "@" in c.split("#")[0] for c in commands), "unexpanded knob or reference"
    assert all(f"--name spatial-{scale}-" in c for c in commands)
    # the sweep runs after the gate, and the reported evals never share init states with screening
    sweep = plan.step("sw-savla-s0")
    assert "gate" in sweep.deps and "ck-savla-s0" in sweep.deps
    assert f"--init-states {plan.knobs['screen_inits']}" in plan.step("scr-savla-s0-end").text
    order = [s.id for s in plan.steps]  # a free core takes the first step that can start: the gate's first
    assert order.index("gate-groot-s0") < order.index("groot-canon-s0") < order.index("groot-s1")
    from savla_cli.infra.specs import parse_indices

    screen = set(parse_indices(str(plan.knobs["screen_inits"]), "x"))
    for key in ("gate_inits", "sweep_inits"):
        assert not screen & set(parse_indices(str(plan.knobs[key]), "x"))


def test_bad_plans_give_one_line(tmp_path, capsys):
    assert "scale" in _cli_error(["plan", str(SPATIAL), "--scale", "huge", "--dry-run"], capsys)
    assert "--set" in _cli_error(["plan", str(SPATIAL), "--set", "nope=1", "--dry-run"], capsys)
    assert "KEY=VALUE" in _cli_error(["plan", str(SPATIAL), "--set", "demos", "--dry-run"], capsys)
    assert "no plan file" in _cli_error(["plan", str(tmp_path / "none.toml"), "--dry-run"], capsys)
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[plan]\nname = "p"\n[scales.s]\nk = 1\n[[steps]]\nid = "a"\nrun = "subset --demos @b"\n'
        '[[steps]]\nid = "b"\nrun = "ls"\n'
    )
    assert "not an earlier step" in _cli_error(["plan", str(bad), "--dry-run"], capsys)
    bad.write_text('[plan]\nname = "p"\n[scales.s]\nk = 1\n[[steps]]\nid = "a"\nrun = "ls {missing}"\n')
    assert "{missing}" in _cli_error(["plan", str(bad), "--dry-run"], capsys)
    bad.write_text("[plan\n")
    assert "not valid TOML" in _cli_error(["plan", str(bad), "--dry-run"], capsys)


def _plan_log(args, capsys) -> str:
    """Run `savla plan ...` in-process, assert it succeeded, return what it logged (stderr)."""
    code, out, err = cli_result(args, capsys)
    assert code == 0, out + err
    return err


def _tiny_plan(tmp_path, files, fraction_b="0.5") -> Path:
    plan = tmp_path / "tiny.toml"
    plan.write_text(f"""
[plan]
name = "tiny"
[scales.one]
frac = 0.25
frac_b = {fraction_b}
[[steps]]
id = "demos"
run = "import-demos {" ".join(str(f) for f in files)}"
[[steps]]
id = "sub-a"
run = "subset --demos @demos --fraction {{frac}}"
[[steps]]
id = "sub-b"
run = "subset --demos @demos --fraction {{frac_b}}"
""")
    return plan


def test_plan_runs_resumes_and_stops_on_a_failing_step(tmp_path, official_files, capsys):
    from savla_cli.infra.store import Store

    data, exported = tmp_path / "data", tmp_path / "results"
    plan = _tiny_plan(tmp_path, official_files)
    ok_cli(["plan", str(plan), "--jobs", "2", "--data-dir", str(data), "--export", str(exported)], capsys)
    store = Store(data)
    names = store.refs()
    assert {"tiny-one-demos", "tiny-one-sub-a", "tiny-one-sub-b"} <= set(names)
    # every finished step's small results left the store: they compare equal to it
    assert sorted(p.name for p in exported.iterdir()) == [
        "plan_state.json",
        "tiny-one-demos",
        "tiny-one-sub-a",
        "tiny-one-sub-b",
    ]
    assert "3 same, 0 differs, 0 missing" in ok_cli(["compare", str(exported), "--data-dir", str(data)], capsys)
    sub_a = store.resolve("tiny-one-sub-a")
    assert sub_a.params["fraction"] == 0.25 and sub_a.inputs["demos"] == names["tiny-one-demos"]
    state = json.loads((data / "plans" / "tiny-one" / "state.json").read_text())
    assert state["sub-a"]["artifact"] == sub_a.id
    assert (data / "plans" / "tiny-one" / "logs" / "sub-b.log").read_text()
    # a rerun starts no process: every step is recorded as done with the same command
    proc = subprocess.run(
        [sys.executable, "-m", "savla_cli", "plan", str(plan), "--data-dir", str(data)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("done before") == 2  # the two subsets; nothing needs the demos step
    assert "not needed: demos (every step that names them finished before)" in proc.stderr
    # a knob changed by --set reruns only the step it reaches (and brings back what it needs)
    log = _plan_log(["plan", str(plan), "--set", "frac_b=0.75", "--data-dir", str(data)], capsys)
    assert "sub-b: must run again; first demos" in log and "demos: done before" in log
    assert store.resolve("tiny-one-sub-b").params["fraction"] == 0.75
    assert store.resolve("tiny-one-sub-a").id == sub_a.id
    # a failing stage stops the plan with its one-line error and the log's path
    bad = _tiny_plan(tmp_path, official_files, fraction_b="2.0")
    err = _cli_error(["plan", str(bad), "--data-dir", str(data)], capsys, logged=True)
    assert "sub-b failed (exit 2)" in err and "--fraction" in err and "sub-b.log" in err


def test_finished_steps_need_nothing_upstream_until_they_must_run_again(tmp_path, official_files, capsys):
    """A lost demos artifact is not rebuilt while every step made from it finished before; a step
    that has to run again brings back what it needs, and a rebuilt input reruns its consumers."""
    import shutil

    from savla_cli.infra.store import REFS, Store, recipe_id

    data = tmp_path / "data"
    plan = _tiny_plan(tmp_path, official_files)
    ok_cli(["plan", str(plan), "--data-dir", str(data)], capsys)
    store = Store(data)
    demos = store.resolve("tiny-one-demos")
    shutil.rmtree(demos.path)  # the store lost its demos (a new machine)
    (data / REFS / "tiny-one-demos").unlink()
    log = _plan_log(["plan", str(plan), "--data-dir", str(data)], capsys)
    assert "not needed: demos" in log and log.count("done before") == 2
    assert not demos.path.exists()  # nothing rebuilt it
    summary = json.loads((data / "plans" / "tiny-one" / "summary.json").read_text())["steps"]
    assert [r["step"] for r in summary] == ["demos", "sub-a", "sub-b"] and summary[0]["not_needed"]
    assert summary[0]["artifact"] == f"import-demos/{demos.id}" and summary[0]["seconds"] > 0
    log = _plan_log(["plan", str(plan), "--set", "frac=0.3", "--data-dir", str(data)], capsys)
    assert "sub-a: must run again; first demos" in log and "demos: savla import-demos" in log
    assert store.resolve("tiny-one-sub-a").params["fraction"] == 0.3 and demos.path.is_dir()
    # a consumer whose recorded input is not the artifact that name now holds runs again
    sub_b = store.resolve("tiny-one-sub-b")
    real_inputs = json.loads((sub_b.path / "manifest.json").read_text())
    fake = dict(real_inputs, inputs={"demos": "0" * 20})  # as if made from other demos: another recipe,
    fake["id"] = recipe_id(fake)  # so another id (an id is recomputed from its recipe wherever it is read)
    sub_b.path.rename(sub_b.path.with_name(fake["id"]))
    (sub_b.path.with_name(fake["id"]) / "manifest.json").write_text(json.dumps(fake))
    store.set_ref("tiny-one-sub-b", store.get(fake["id"]))
    state_path = data / "plans" / "tiny-one" / "state.json"
    state = json.loads(state_path.read_text())
    state_path.write_text(json.dumps(dict(state, **{"sub-b": dict(state["sub-b"], artifact=fake["id"])})))
    only = ["--only", "demos,sub-b"]  # the demos step is visited, so what it holds is checked
    log = _plan_log(["plan", str(plan), "--set", "frac=0.3", *only, "--data-dir", str(data)], capsys)
    assert "sub-b: tiny-one-demos is not the artifact it was made from; rerun" in log
    (sub_b.path / "manifest.json").write_text(json.dumps(real_inputs))
    # a command changed upstream of finished steps (as a knob would change it) is run, not left out
    state_path = data / "plans" / "tiny-one" / "state.json"
    state = json.loads(state_path.read_text())
    state["demos"]["argv"] = [*state["demos"]["argv"], "--old-flag"]
    state_path.write_text(json.dumps(state))
    log = _plan_log(["plan", str(plan), "--set", "frac=0.3", "--data-dir", str(data)], capsys)
    assert "not needed" not in log and "demos: savla import-demos" in log and log.count("done before") == 2


def test_whole_exports_finish_a_plan_in_another_store(tmp_path, official_files, capsys):
    """--export --export-whole carries a plan's evals (weights, had they been heads) with their records;
    --import-from puts them into an empty store, where the plan is complete without its demos."""
    from savla_cli.report import stats
    from savla_cli.formats.export import is_whole
    from savla_cli.plans.runner import expand, load
    from savla_cli.infra.store import Store

    plan_file = tmp_path / "w.toml"
    files = " ".join(str(f) for f in official_files)
    plan_file.write_text(f"""
[plan]
name = "w"
[scales.s]
k = 1
[[steps]]
id = "demos"
run = "import-demos {files}"
[[steps]]
id = "ev"
run = "eval --head @demos --tasks 0"
[[steps]]
id = "fin"
run = "eval --head @demos --tasks 1"
""")
    data, exported, other = tmp_path / "a", tmp_path / "exports", tmp_path / "b"
    _plan_log(["plan", str(plan_file), "--only", "demos", "--data-dir", str(data)], capsys)
    store, plan = Store(data), load(plan_file)
    demos = store.resolve("w-s-demos")
    state_path = data / "plans" / "w-s" / "state.json"
    state = json.loads(state_path.read_text())
    for sid, task in (("ev", 0), ("fin", 1)):  # evals as eval makes them, recorded as run by the plan
        records = [{"task": task, "angle": 0.0, "seed": 0, "init": i, "success": i < 2} for i in range(4)]
        art = store.build(
            "eval",
            version=1,
            kind="eval",
            params={"tasks": [task]},
            inputs={"head": demos},
            work=lambda tmp, ctx, r=records: stats.summarize(r),
            name=f"w-s-{sid}",
        )
        argv = expand(plan, plan.step(sid), {"demos": "w-s-demos"})
        state[sid] = {"argv": argv, "artifact": art.id, "stage": "eval", "seconds": 1.0, "finished": "now"}
    state_path.write_text(json.dumps(state))
    assert "--export-whole: exports into the --export folder" in _cli_error(
        ["plan", str(plan_file), "--export-whole", "--data-dir", str(data)], capsys
    )
    log = _plan_log(
        ["plan", str(plan_file), "--export", str(exported), "--export-whole", "--data-dir", str(data)], capsys
    )
    assert "not needed: demos" in log and log.count("done before") == 2
    assert is_whole(exported / "w-s-ev") and is_whole(exported / "w-s-fin") and (exported / "plan_state.json").is_file()
    log = _plan_log(["plan", str(plan_file), "--import-from", str(exported), "--data-dir", str(other)], capsys)
    assert "--import-from: ev eval/" in log and "imported" in log
    assert "not needed: demos" in log and log.count("done before") == 2
    b = Store(other)
    assert b.resolve("w-s-fin").id == store.resolve("w-s-fin").id and not b.artifacts("import-demos")
    assert json.loads((other / "plans" / "w-s" / "state.json").read_text())["ev"] == state["ev"]
    log = _plan_log(["plan", str(plan_file), "--import-from", str(exported), "--data-dir", str(other)], capsys)
    assert "present" in log  # a second import verifies and keeps what is there
    assert "not a folder" in _cli_error(
        ["plan", str(plan_file), "--import-from", str(tmp_path / "none"), "--data-dir", str(other)], capsys
    )


def _fake_eval(store, name: str, successes: int, n: int, checkpoint=None):
    """An eval-kind artifact with given success counts (what the gate and screening read)."""
    from savla_cli.report import stats

    params = {"head": name, **({"checkpoint": checkpoint} if checkpoint is not None else {})}
    records = [{"task": 0, "angle": 0.0, "seed": 0, "init": i, "success": i < successes} for i in range(n)]

    def work(tmp, ctx):
        return stats.summarize(records)

    return store.build("eval", version=1, kind="eval", params=params, inputs={}, work=work, name=name)


def test_checkpoint_choice_and_gate(tmp_path, store):
    from savla_cli.plans.runner import Runner, load

    plan_file = tmp_path / "g.toml"
    plan_file.write_text("""
[plan]
name = "g"
[scales.s]
thr = 0.5
[[steps]]
id = "mid"
run = "eval --head h --checkpoint 5"
[[steps]]
id = "end"
run = "eval --head h"
[[steps]]
id = "ck"
choose_checkpoint = ["mid", "end"]
[[steps]]
id = "gate"
gate = { evals = ["mid", "end"], min_success = "{thr}" }
[[steps]]
id = "after"
run = "eval --head h @ck"
""")
    plan = load(plan_file)
    assert plan.step("after").deps == ["ck", "gate"]  # every step after a gate waits on it
    runner = Runner(plan, store, log=lambda s: None)
    _fake_eval(store, "g-s-mid", 3, 4, checkpoint=5)
    _fake_eval(store, "g-s-end", 3, 4)
    assert runner.choose(plan.step("ck")) == ""  # a tie goes to the later step: the final weights
    assert _fake_eval(store, "g-s-mid", 4, 5, checkpoint=6).params["checkpoint"] == 6  # the name moves
    assert runner.choose(plan.step("ck")) == "--checkpoint 6"
    assert runner.gate(plan.step("gate"))  # 0.8 and 0.75 >= 0.5
    plan.step("gate").min_success = 0.9
    assert not runner.gate(plan.step("gate"))
    assert Runner(plan, store, past_gate=True, log=lambda s: None).gate(plan.step("gate"))


@pytest.mark.parametrize(
    "path, scale", [(SPATIAL, "full"), (SPATIAL, "small"), (SPATIAL, "smoke"), (QUICKSTART, "default")]
)
def test_plans_use_only_real_flags(path, scale):
    """Every flag of every expanded command is an option of that savla command."""
    from savla_cli.cli import typer_command
    from savla_cli.plans.runner import expand, load, placeholder_values

    group = typer_command()
    plan = load(path, scale, {"eval_flags": "--max-steps 9"} if path == QUICKSTART else None)
    values = {k: ("--checkpoint 5" if v.startswith("<") else v) for k, v in placeholder_values(plan).items()}
    for step in plan.steps:
        if step.kind != "run":
            continue
        argv = " ".join(expand(plan, step, values)).split()
        cmd = group.commands[argv[0]]
        known = {o for p in cmd.params for o in getattr(p, "opts", [])}
        unknown = [a for a in argv[1:] if a.startswith("--") and a.split("=", 1)[0] not in known]
        assert not unknown, f"{step.id}: {unknown}"


def _pids_with(marker: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if marker in (d / "cmdline").read_bytes().decode(errors="replace"):
                    out.append(int(d.name))
            except OSError:
                pass
    return out


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_sigterm_to_the_runner_stops_its_steps(tmp_path, official_files, signame):
    """A killed runner takes its running steps with it, and the worker processes a step started
    (collect --workers): an orphan would keep computing beside the next run. SIGHUP (a closed
    terminal) too: it killed the runner and left its step computing (security and faults, class 11)."""
    import os
    import signal
    import time

    sig = getattr(signal, signame)

    marker = f"savla-plan-test-{os.getpid()}"
    plan = _tiny_plan(tmp_path, official_files)
    step = tmp_path / "step.py"  # a stage that starts a worker process, as a process pool does
    step.write_text(
        "import subprocess, sys, time\n"
        "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)', sys.argv[1] + '-worker'])\n"
        "time.sleep(120)\n"
    )
    driver = (
        f"import sys; from savla_cli.plans.runner import Runner, load; from savla_cli.infra.store import Store; "
        f"Runner(load({str(plan)!r}), Store({str(tmp_path / 'd')!r}), "
        f"program=[sys.executable, {str(step)!r}, {marker!r}]).run()"
    )
    runner = subprocess.Popen([sys.executable, "-c", driver], cwd=ROOT)
    try:
        deadline = time.time() + 60
        while not _pids_with(f"{marker}-worker") and time.time() < deadline:
            time.sleep(0.2)
        assert _pids_with(f"{marker}\0import-demos"), "the step never started"
        assert _pids_with(f"{marker}-worker"), "the step's worker never started"
        runner.send_signal(sig)
        assert runner.wait(timeout=60) == 128 + sig
        deadline = time.time() + 10
        while [p for p in _pids_with(marker) if p != runner.pid] and time.time() < deadline:
            time.sleep(0.2)
        assert not [p for p in _pids_with(marker) if p != runner.pid]
    finally:
        runner.kill()


def test_quickstart_plan_runs_both_lanes_side_by_side():
    """The quickstart's plan: its knobs are the quickstart's flags, each head trains on the front end
    it is evaluated with, and after the demos the SAVLA lane (rr -> canon -> feats -> savla) and the
    baseline's lane (feats-raw -> groot) share no step, so two jobs run them at once."""
    from savla_cli.plans.runner import load

    plan = load(QUICKSTART)
    assert plan.prefix == "quickstart-default"

    def upstream(sid):
        seen, todo = set(), [sid]
        while todo:
            for d in plan.step(todo.pop()).deps:
                if d not in seen:
                    seen.add(d)
                    todo.append(d)
        return seen

    assert upstream("savla") - {"demos"} == {"rr", "canon", "feats"}
    assert upstream("groot") - {"demos"} == {"feats-raw"}
    assert "--canon-mode none" in plan.step("eval-groot").text and "@feats-raw" in plan.step("groot").text
    assert "--canon " not in plan.step("eval-savla").text  # SAVLA's eval uses its features' canonicalizer
    assert upstream("report") >= {"eval-savla", "eval-groot"}


def _eval_metrics(per_angle: dict[str, tuple[int, int]]) -> dict:
    from savla_cli.report.stats import cell

    k, n = sum(v[0] for v in per_angle.values()), sum(v[1] for v in per_angle.values())
    return {"success": cell(k, n), "per_angle": {a: cell(*v) for a, v in per_angle.items()}}


def test_quickstart_verdict_states_sample_size_and_separation():
    from savla_cli.cli.quickstart import verdict

    close = {
        "eval-savla": _eval_metrics({"-30": (1, 2), "0": (2, 2), "30": (1, 2)}),
        "eval-groot": _eval_metrics({"-30": (0, 2), "0": (2, 2), "30": (0, 2)}),
    }
    line = verdict(close, "-30,0,30")
    assert line.startswith("verdict:") and "\n" not in line
    assert "SAVLA 66.7 [" in line and "(n=6)" in line and "baseline 33.3 [" in line
    assert "do not separate" in line or "does not separate" in line
    apart = {
        "eval-savla": _eval_metrics({"-30": (40, 40), "0": (40, 40), "30": (40, 40)}),
        "eval-groot": _eval_metrics({"-30": (0, 40), "0": (40, 40), "30": (0, 40)}),
    }
    assert "SAVLA is ahead beyond both 95 % intervals" in verdict(apart, "-30,0,30")
    none = {k: _eval_metrics({"0": (0, 2), "30": (0, 2)}) for k in ("eval-savla", "eval-groot")}
    assert "neither head succeeded at 0 deg" in verdict(none, "0,30")


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--steps", "0"], "--steps"),
        (["--preset", "huge"], "--preset"),
        (["--jobs", "0"], "--jobs"),
        (["--tasks", "x"], "--tasks"),
        (["--max-steps", "0"], "--max-steps"),
    ],
)
def test_quickstart_bad_flags_give_one_line(args, flag, tmp_path, capsys):
    assert flag in _cli_error(["quickstart", "--data-dir", str(tmp_path), *args], capsys)
    assert not list(tmp_path.iterdir())  # nothing ran, nothing written


def test_quickstart_summary_reads_its_plans_artifacts(tmp_path, store, capsys):
    """The quickstart's ending finds each artifact of its plan by name and kind (eval, report,
    canon) and prints the tables, the plot path, the canonicalizer's error and the verdict."""
    from savla_cli.report import stats
    from savla_cli.cli.quickstart import print_summary
    from savla_cli.plans.runner import load

    plan = load(QUICKSTART)
    for sid, rate in (("eval-savla", (3, 4)), ("eval-groot", (1, 4))):
        recs = [
            {"task": 0, "angle": a, "seed": 0, "init": i, "success": i < rate[0]}
            for a in (-30.0, 0.0)
            for i in range(rate[1])
        ]
        store.build(
            "eval",
            version=1,
            kind="eval",
            params={"s": sid},
            inputs={},
            work=lambda t, c, r=recs: stats.summarize(r),
            name=plan.artifact_name(sid),
        )

    def report(tmp, ctx):
        (tmp / "report.md").write_text("### Table 1\n")
        return {}

    store.build(
        "report", version=1, kind="report", params={}, inputs={}, work=report, name=plan.artifact_name("report")
    )
    canon_metrics = {"report": {"passes": {"1": {"summary": {"pm30": {"cal": {"mean_abs_deg": 3.8}}}}}}}
    store.build(
        "fit-canon",
        version=1,
        kind="canon",
        params={},
        inputs={},
        work=lambda t, c: canon_metrics,
        name=plan.artifact_name("canon"),
    )
    capsys.readouterr()
    print_summary(store, plan, {"demos": 12.0, "groot": None}, "-30,0", 99.0)
    text = capsys.readouterr().out
    assert "### Table 1" in text and "success_vs_angle.png" in text
    assert "3.80 deg" in text and "demos 12, groot 0" in text
    verdict_line = [ln for ln in text.splitlines() if ln.startswith("verdict:")]
    assert len(verdict_line) == 1 and "SAVLA 75.0" in verdict_line[0] and "(n=8)" in verdict_line[0]


def test_the_runner_snapshots_unfinished_builds_and_import_from_puts_them_back(tmp_path, official_files, capsys):
    """--snapshot-every: while a step runs, and once more after a SIGTERM has stopped it, the runner
    copies the store's unfinished builds into EXPORT/in-flight/; --import-from restores them."""
    import signal
    import time

    from savla_cli.infra.store import artifact_id

    recipe = {"stage": "eval", "format_version": 1, "params": {"x": 1}, "inputs": {}}
    aid = artifact_id("eval", 1, {"x": 1}, {})
    plan = _tiny_plan(tmp_path, official_files)
    step = tmp_path / "step.py"  # a stage that leaves an unfinished eval build, as an eval under way does
    step.write_text(
        "import fcntl, os, pathlib, sys, time\n"
        "root = pathlib.Path(os.environ['SAVLA_DATA']) / 'eval'\n"
        f"tmp = root / '.tmp-{aid}'\n"
        "tmp.mkdir(parents=True, exist_ok=True)\n"
        "lock = open(root / '.lock-" + aid + "', 'a+')\n"
        "fcntl.flock(lock, fcntl.LOCK_EX)\n"
        "(tmp / 'episodes.jsonl').write_text('{\"task\": 0}\\n')\n"
        f"(tmp / 'recipe.json').write_text({json.dumps(dict(recipe, id=aid))!r})\n"
        "time.sleep(120)\n"
    )
    exports = tmp_path / "exports"
    driver = (
        f"import sys; from savla_cli.plans.runner import Runner, load; from savla_cli.infra.store import Store; "
        f"Runner(load({str(plan)!r}), Store({str(tmp_path / 'd')!r}), export_dir=__import__('pathlib').Path("
        f"{str(exports)!r}), snapshot_every=0.005, program=[sys.executable, {str(step)!r}]).run()"
    )
    runner = subprocess.Popen([sys.executable, "-c", driver], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    snap = exports / "in-flight" / f"eval-{aid}" / "SNAPSHOT.json"
    try:
        deadline = time.time() + 60
        while not snap.is_file() and time.time() < deadline:
            time.sleep(0.2)
        assert snap.is_file(), "no snapshot while the step ran"
        assert json.loads(snap.read_text())["live"] is True
        runner.send_signal(signal.SIGTERM)
        logged, _ = runner.communicate(timeout=60)
        assert runner.returncode == 128 + signal.SIGTERM
    finally:
        runner.kill()
    assert "in-flight snapshot (stopped): eval " + aid[:12] in logged
    record = json.loads(snap.read_text())
    assert record["live"] is False and [f["path"] for f in record["files"]] == ["episodes.jsonl", "recipe.json"]
    log = _plan_log(
        ["plan", str(plan), "--only", "demos", "--import-from", str(exports), "--data-dir", str(tmp_path / "o")],
        capsys,
    )
    assert f"--import-from: in flight: eval {aid[:12]} restored (2 files" in log
    assert (tmp_path / "o" / "eval" / f".tmp-{aid}" / "episodes.jsonl").read_text() == '{"task": 0}\n'
    assert "--snapshot-every: snapshots into the --export folder" in _cli_error(
        ["plan", str(plan), "--snapshot-every", "5", "--data-dir", str(tmp_path / "o")], capsys
    )


def test_two_runners_on_one_store_keep_each_others_records(tmp_path, official_files, capsys):
    """Security and faults, class 8: two plan runners on one store each rewrote state.json from
    what they read when they started, losing the other's records (and in the exported plan state);
    now each record is merged into the file under a lock. A corrupt state.json is one line."""
    from savla_cli.infra.errors import UserError
    from savla_cli.infra.store import Store
    from savla_cli.plans.runner import Runner, load

    plan, store, exp = load(_tiny_plan(tmp_path, official_files)), Store(tmp_path / "d"), tmp_path / "exp"
    a = Runner(plan, store, only={"sub-a"}, log=lambda m: None, export_dir=exp)
    b = Runner(plan, store, only={"sub-b"}, log=lambda m: None, export_dir=exp)  # read the state before a ran
    assert a.run() and b.run()
    state = json.loads((store.root / "plans" / "tiny-one" / "state.json").read_text())
    assert {"demos", "sub-a", "sub-b"} <= set(state)
    assert {"demos", "sub-a", "sub-b"} <= set(json.loads((exp / "plan_state.json").read_text()))
    (store.root / "plans" / "tiny-one" / "state.json").write_text("{not json")
    with pytest.raises(UserError, match="state.json: cannot be read as a plan state"):
        Runner(plan, store)


def test_a_scale_that_is_no_plain_name_is_refused(tmp_path, capsys):
    """Security class 3: a scale named with '..' made the plan's state and logs folder
    (<store>/plans/<plan>-<scale>) leave the store."""
    plan = tmp_path / "p.toml"
    plan.write_text('[plan]\nname = "p"\n[scales."x/../../../out"]\nk = 1\n[[steps]]\nid = "a"\nrun = "ls"\n')
    err = _cli_error(["plan", str(plan), "--data-dir", str(tmp_path / "d")], capsys)
    assert "is not a lowercase name" in err and not (tmp_path / "out").exists()
