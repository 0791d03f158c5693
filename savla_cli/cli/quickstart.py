"""`quickstart`: the whole pipeline on the embedded default, with no flags (the README's command).

It runs the packaged plan `savla_cli/plans/quickstart.toml` (collect -> rerender -> fit-canon ->
cache-features -> fit-head, SAVLA and the GR00T-style baseline -> eval under rotations -> report)
through the plan runner, two steps at a time by default, so the two heads' lanes share the two
cores. Its flags are the plan's knobs. Every step is an artifact and the runner records what
finished, so a rerun is a chain of skips that ends in seconds. It ends with the eval tables, the
report, and a one-line verdict that states the sample size.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from savla_cli.cli.app import PIPELINE, DataDir, app, get_store, out

PLAN = Path(__file__).resolve().parents[1] / "plans" / "quickstart.toml"
EVALS = (  # plan step, the table's title, the verdict's name
    ("eval-savla", "SAVLA head, learned canonicalizer", "SAVLA"),
    ("eval-groot", "GR00T-style baseline, raw views", "the GR00T-style baseline"),
)


@app.command("quickstart", rich_help_panel=PIPELINE)
def quickstart(
    suite: Annotated[str, typer.Option("--suite", help="LIBERO suite to run on.")] = "libero_object",
    tasks: Annotated[str, typer.Option("--tasks", help="Task indices, e.g. 0 or 0-9.")] = "0",
    demos_per_task: Annotated[int, typer.Option("--demos-per-task", help="Scripted demos collected per task.")] = 10,
    canon_steps: Annotated[
        int,
        typer.Option(
            "--canon-steps",
            help="Training steps of the canonicalizer's scorer, on rendered pairs (paper: 3,000, on warps only).",
        ),
    ] = 300,
    steps: Annotated[
        int,
        typer.Option(
            "--steps",
            help="Training steps of each head (CPU-sized heads, batch 16); a checkpoint is also kept at half of them.",
        ),
    ] = 1500,
    image_size: Annotated[
        int,
        typer.Option(
            "--image-size",
            help="Input size (px) of the default backbone: 84 gives "
            "6x6 patches per camera (fast on a CPU), 126 gives 9x9.",
        ),
    ] = 84,
    preset: Annotated[
        str,
        typer.Option(
            "--preset",
            help="Head sizes for both heads: cpu-fair (SAVLA "
            "~2.1 M, the baseline's action trunk matched to SAVLA's, ~3.9 M with its VL "
            "encoder), cpu (~2.1 M each, totals matched) or paper (~100 M).",
        ),
    ] = "cpu-fair",
    rotations: Annotated[
        str, typer.Option("--rotations", help="Evaluation angles in degrees (spec as for eval).")
    ] = "-30,-15,0,15,30",
    episodes_per_angle: Annotated[int, typer.Option("--episodes-per-angle", help="Episodes per task and angle.")] = 2,
    max_steps: Annotated[
        Optional[int],
        typer.Option("--max-steps", help="Step limit per episode (default: the suite's).", show_default=False),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of collection, training and evaluation.")] = 0,
    jobs: Annotated[
        int,
        typer.Option(
            "--jobs",
            help="Steps run at once (one thread each on a 2-core machine): 2 runs the SAVLA lane "
            "beside the baseline's; 1 runs every step in turn.",
        ),
    ] = 2,
    data_dir: DataDir = None,
) -> None:
    """Run the whole pipeline end to end on one LIBERO task and print the SAVLA vs. baseline table."""
    from savla_cli.infra import ui
    from savla_cli.cli.head import PRESETS
    from savla_cli.infra.errors import UserError
    from savla_cli.plans.runner import Runner, load
    from savla_cli.infra.specs import parse_indices, parse_rotations

    if preset not in PRESETS:
        raise UserError(f"--preset: '{preset}' must be one of {', '.join(PRESETS)}")
    for flag, value in (
        ("--demos-per-task", demos_per_task),
        ("--steps", steps),
        ("--canon-steps", canon_steps),
        ("--episodes-per-angle", episodes_per_angle),
        ("--jobs", jobs),
    ):
        if value < 1:
            raise UserError(f"{flag}: must be at least 1 (got {value})")
    if max_steps is not None and max_steps < 1:
        raise UserError(f"--max-steps: must be at least 1 (got {max_steps})")
    parse_indices(tasks, "--tasks")
    parse_rotations(rotations)
    knobs = {
        "suite": suite,
        "tasks": tasks,
        "demos": demos_per_task,
        "canon_steps": canon_steps,
        "head_steps": steps,
        "half_step": max(1, steps // 2),
        "image_size": image_size,
        "preset": preset,
        "rotations": rotations,
        "episodes": episodes_per_angle,
        "seed": seed,
        "eval_flags": f"--max-steps {max_steps}" if max_steps else "",
    }
    plan = load(PLAN, None, {k: str(v) for k, v in knobs.items()})
    store = get_store(data_dir)
    t_start = time.time()
    runner = Runner(plan, store, jobs=jobs, log=ui.log)
    ui.log(f"quickstart: {len(plan.steps)} steps, {jobs} at a time; each step's output: {runner.folder / 'logs'}")
    if not runner.run():  # only a gate stops a plan without an error, and this one has none
        raise UserError(f"quickstart: the plan stopped early; logs in {runner.folder / 'logs'}")

    seconds = {r["step"]: r.get("seconds") for r in runner.summary if "artifact" in r}
    print_summary(store, plan, seconds, rotations, time.time() - t_start)


def print_summary(store, plan, seconds: dict[str, float | None], rotations: str, elapsed: float) -> None:
    """The quickstart's ending: each eval's table, the report, where the plot and videos are, the
    canonicalizer's error, the time per step, and the verdict."""
    from savla_cli.cli.evaluate import print_eval_table

    metrics = {}
    for sid, title, _ in EVALS:
        ev = store.resolve(plan.artifact_name(sid), kind="eval")
        metrics[sid] = ev.metrics
        print_eval_table(ev.metrics, title)
    rep = store.resolve(plan.artifact_name("report"), kind="report")
    out.print((rep.path / "report.md").read_text(), highlight=False, markup=False)
    out.print(f"plot: {rep.path / 'success_vs_angle.png'}", highlight=False, soft_wrap=True)
    out.print(
        f"videos: {', '.join(str(store.resolve(plan.artifact_name(s)).path / 'videos') for s, _, _ in EVALS)}",
        highlight=False,
        soft_wrap=True,
    )
    canon = store.resolve(plan.artifact_name("canon"), kind="canon")
    out.print(f"canonicalizer {canon.id[:12]}: {canon_summary(canon.metrics)}", highlight=False, soft_wrap=True)
    out.print(
        "time per step (s, when first built): " + ", ".join(f"{k} {v or 0:.0f}" for k, v in seconds.items()),
        highlight=False,
        soft_wrap=True,
    )
    out.print(
        f"quickstart finished in {elapsed:.0f} s; every step is an artifact (savla ls), so a rerun is a "
        f"chain of cache hits",
        highlight=False,
    )
    out.print(verdict(metrics, rotations), highlight=False, soft_wrap=True)


def canon_summary(m: dict) -> str:
    """The canonicalizer's held-out angle error over -30..30, from its fit-canon metrics."""
    try:
        s = m["report"]["passes"]["1"]["summary"]["pm30"]["cal"]
        return f"mean abs angle error over -30..30 after gain: {s['mean_abs_deg']:.2f} deg (held-out renders)"
    except (KeyError, TypeError):
        return "no held-out report"


def verdict(metrics: dict[str, dict], rotations: str) -> str:
    """One line for a newcomer: each method's success over all angles with its Wilson interval and
    sample size, and whether the intervals separate SAVLA from the baseline on raw views."""
    from savla_cli.report.stats import pct

    parts = []
    for sid, _, name in EVALS:
        if sid in metrics:
            parts.append(f"{name} {pct(metrics[sid]['success'])}")
    s, g = metrics["eval-savla"]["success"], metrics["eval-groot"]["success"]
    zero = [m.get("per_angle", {}).get("0") for m in (metrics["eval-savla"], metrics["eval-groot"])]
    if s["ci95"][0] > g["ci95"][1]:
        call = "SAVLA is ahead beyond both 95 % intervals"
    elif g["ci95"][0] > s["ci95"][1]:
        call = "The baseline is ahead beyond both 95 % intervals"
    else:
        call = "The 95 % intervals overlap, so at this sample size the run does not separate the methods"
    line = f"verdict: success % [Wilson 95 %] over angles {rotations} deg: {'; '.join(parts)}. {call}"
    if all(z is not None and z["n"] and not z["successes"] for z in zero):
        line += "; neither head succeeded at 0 deg, so neither has learned the task at this size"
    return line + " (experiments/spatial.toml is the powered comparison)."
