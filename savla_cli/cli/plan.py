"""CLI for `plan`: expand an experiment plan file into stage commands and run what is missing."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from savla_cli.cli.app import PIPELINE, DataDir, app, err, get_store, out


@app.command("plan", rich_help_panel=PIPELINE)
def plan_cmd(
    plan_file: Annotated[
        Path, typer.Argument(help="Plan file (TOML), e.g. experiments/spatial.toml.", show_default=False)
    ],
    scale: Annotated[
        Optional[str],
        typer.Option(
            "--scale",
            help="Which [scales.NAME] table of the plan to use "
            "(its knobs: demos, steps, episodes). Default: the plan's "
            "default_scale.",
            show_default=False,
        ),
    ] = None,
    set_: Annotated[
        Optional[list[str]],
        typer.Option(
            "--set",
            help="Override one knob of the scale, KEY=VALUE (repeatable), e.g. --set head_steps=500.",
            show_default=False,
        ),
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the expanded commands in order and run nothing.")
    ] = False,
    jobs: Annotated[
        int,
        typer.Option(
            "--jobs",
            help="Independent steps run at once; each gets "
            "OMP_NUM_THREADS = free cores // jobs, at least 1 (free cores from the load "
            "average when the plan starts, or $OMP_NUM_THREADS; 2 jobs on this 2-core "
            "machine: two one-thread processes).",
        ),
    ] = 1,
    only: Annotated[
        Optional[str],
        typer.Option(
            "--only", help="Comma list of step ids to run (with the steps they need). Default: all.", show_default=False
        ),
    ] = None,
    past_gate: Annotated[
        bool,
        typer.Option(
            "--past-gate",
            help="Run the steps after a competence gate even when "
            "the gate is not passed (the plan's default is to stop there).",
        ),
    ] = False,
    export: Annotated[
        Optional[Path],
        typer.Option(
            "--export",
            help="After each step, copy its artifact's small results (as 'savla export' does: id, "
            "manifest, metrics, episodes, curves, reports) into EXPORT/<artifact name>, and the plan's "
            "state into EXPORT/plan_state.json. Commit the folder and a lost store costs compute, not "
            "results. Default: nothing exported.",
            show_default=False,
        ),
    ] = None,
    export_whole: Annotated[
        bool,
        typer.Option(
            "--export-whole",
            help="With --export: export heads, canonicalizers, evals and reports whole (weights, "
            "checkpoints and videos too, as 'savla export --whole'; a CPU-preset head is about 32 MiB), "
            "so that --import-from can finish the plan on another machine without rebuilding them. "
            "Demos, re-renders and features are never exported whole.",
        ),
    ] = False,
    import_from: Annotated[
        Optional[Path],
        typer.Option(
            "--import-from",
            help="Before running, import this plan's whole exports from a folder written by --export "
            "--export-whole (e.g. a committed one), with their records from its plan_state.json; a "
            "step done there is then done here, and what only it needed (its demos, features) is not "
            "rebuilt. A name the store already gives another artifact is kept. Default: nothing imported.",
            show_default=False,
        ),
    ] = None,
    snapshot_every: Annotated[
        float,
        typer.Option(
            "--snapshot-every",
            help="With --export: every this many minutes while steps run, and once when the run ends or "
            "is stopped, snapshot the unfinished trainings and evals (resume states, checkpoints, "
            "episodes so far) into EXPORT/in-flight/ ('savla export --in-flight'); --import-from puts "
            "them back, so on another machine a head resumes at its last saved step once its features "
            "are rebuilt. 0: off.",
            min=0.0,
        ),
    ] = 0.0,
    data_dir: DataDir = None,
) -> None:
    """Run a whole experiment from a plan file: every stage command, only what is missing, then the report."""
    import shlex

    from savla_cli.infra import ui
    from savla_cli.infra.errors import UserError
    from savla_cli.plans.runner import Runner, load, placeholder_values

    overrides = {}
    for item in set_ or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set: '{item}' must be KEY=VALUE, e.g. head_steps=500")
        overrides[key.strip()] = value.strip()
    plan = load(plan_file, scale, overrides)
    if dry_run:
        from savla_cli.plans.runner import expand

        values = placeholder_values(plan)
        out.print(
            f"# plan {plan.name}, scale {plan.scale}: {plan.description}", highlight=False, markup=False, soft_wrap=True
        )
        out.print(
            "# knobs: " + ", ".join(f"{k}={v}" for k, v in plan.knobs.items()),
            highlight=False,
            markup=False,
            soft_wrap=True,
        )
        for s in plan.steps:
            after = f"   # after {', '.join(s.deps)}" if s.deps else ""
            if s.kind == "run":
                out.print(
                    f"savla {shlex.join(expand(plan, s, values))}{after}", highlight=False, markup=False, soft_wrap=True
                )
            elif s.kind == "choose":
                out.print(
                    f"# {s.id}: best checkpoint of {', '.join(s.evals)}{after}",
                    highlight=False,
                    markup=False,
                    soft_wrap=True,
                )
            else:
                out.print(
                    f"# {s.id}: gate, each of {', '.join(s.evals)} >= {100 * s.min_success:.0f} % success{after}",
                    highlight=False,
                    markup=False,
                    soft_wrap=True,
                )
        return
    store = get_store(data_dir)
    wanted = {x.strip() for x in only.split(",") if x.strip()} if only else None
    runner = Runner(
        plan,
        store,
        jobs=jobs,
        past_gate=past_gate,
        only=wanted,
        log=ui.log,
        export_dir=export,
        export_whole=export_whole,
        import_from=import_from,
        snapshot_every=snapshot_every,
    )
    complete = runner.run()
    out.print(
        f"plan {plan.prefix}: {'complete' if complete else 'stopped'}; steps, artifacts and seconds in "
        f"{runner.folder / 'summary.json'}; logs in {runner.folder / 'logs'}",
        highlight=False,
    )
    if not complete:
        err.print("not every step ran (see above)")
        raise typer.Exit(1)
