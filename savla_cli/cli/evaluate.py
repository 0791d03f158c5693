"""CLI for `eval`: closed-loop episodes under scene rotations, with a table of the results."""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.table import Table

from savla_cli.cli.app import PIPELINE, DataDir, Force, Name, app, get_store, out, report
from savla_cli.cli.features import DEVICE_HELP, DTYPE_HELP, check_device_dtype


CanonRef = Annotated[  # eval's and probe's --canon
    Optional[str],
    typer.Option(
        "--canon",
        help="fit-canon artifact for --canon-mode learned. Default: the one the head's features were made with.",
        show_default=False,
    ),
]


def print_eval_table(metrics: dict, title: str) -> None:
    from savla_cli.report.stats import pct

    t = Table(title=title, title_justify="left")
    for c in ("angle (deg)", "success % [Wilson 95 %] (n)"):
        t.add_column(c)
    for a, c in sorted(metrics["per_angle"].items(), key=lambda kv: float(kv[0])):
        t.add_row(a, pct(c))
    out.print(t)
    for key, what in (
        ("mean_in_range_30", "mean over -30..30"),
        ("mean_extrapolation_35_45", "mean at +-35/45"),
        ("mean_abs_ge_25", "mean at |theta| >= 25"),
    ):
        m = metrics.get(key)
        if m:
            lo, hi = m["ci95_pooled"]
            out.print(f"{what}: {100 * m['mean']:.1f} % (pooled 95 % [{100 * lo:.1f}, {100 * hi:.1f}], n={m['n']})")


def print_profile(metrics: dict) -> None:
    """The table of where the episodes' wall time went (metrics.json's `profile`)."""
    p = metrics.get("profile")
    if not p:
        out.print("profile: none recorded (an eval made before savla timed its episodes)")
        return
    n = p["episodes"]
    t = Table(title=f"wall time of {n} episode(s), {p['total_s']:.1f} s", title_justify="left")
    for c in ("phase", "seconds", "share %", "ms per episode"):
        t.add_column(c, justify="left" if c == "phase" else "right")
    for phase, sec in p["seconds"].items():
        t.add_row(phase, f"{sec:.2f}", f"{100 * p['fraction'][phase]:.1f}", f"{1e3 * sec / n:.0f}")
    out.print(t)
    out.print(f"outside physics: {100 * p['non_physics_fraction']:.1f} % of the episodes' wall time")


@app.command("eval", rich_help_panel=PIPELINE)
def evaluate(
    head: Annotated[
        str, typer.Option("--head", help="fit-head artifact (name, id or prefix) to evaluate.", show_default=False)
    ],
    suite: Annotated[
        str, typer.Option("--suite", help="LIBERO suite: libero_spatial, libero_object, libero_goal or libero_10.")
    ] = "libero_object",
    tasks: Annotated[
        str,
        typer.Option(
            "--tasks", help="Task indices in LIBERO's order, e.g. 0-9 or 0,3 (each below the suite's task count)."
        ),
    ] = "0",
    rotations: Annotated[
        str,
        typer.Option(
            "--rotations",
            help="Scene rotations in degrees: start:stop:step "
            "(inclusive) or a list, e.g. -30:30:5 or -45,-35,35,45; each in "
            "[-180, 180], no two within 1e-6 deg, at most 361.",
        ),
    ] = "-30:30:5",
    episodes_per_angle: Annotated[
        Optional[int],
        typer.Option(
            "--episodes-per-angle",
            help="Episodes per task, angle and seed (1-50); episode e uses LIBERO's fixed init "
            "state e. Default: 10, or as many as --init-states lists.",
            show_default=False,
        ),
    ] = None,
    init_states: Annotated[
        Optional[str],
        typer.Option(
            "--init-states",
            help="Which of LIBERO's 50 fixed init states (indices 0-49) each task, angle and seed "
            "runs, e.g. 40-49 or 0,3,7; each once. Defines the episodes per angle. Default: 0 to "
            "--episodes-per-angle - 1. Screen checkpoints on states disjoint from the reported ones "
            "(`savla report --screening`).",
            show_default=False,
        ),
    ] = None,
    seeds: Annotated[
        str, typer.Option("--seeds", help="Seeds of the policy's sampling noise, e.g. 0 or 0-2 (at most 100 seeds).")
    ] = "0",
    canon_mode: Annotated[
        str,
        typer.Option(
            "--canon-mode",
            help="learned (the fitted canonicalizer), none "
            "(theta_hat = 0, no warp), oracle-angle (true angle, warped image) or "
            "oracle-view (true angle and the true canonical render). Must suit the "
            "front end the head was trained on (see --allow-frontend-mismatch).",
        ),
    ] = "learned",
    canon: CanonRef = None,
    allow_frontend_mismatch: Annotated[
        bool,
        typer.Option(
            "--allow-frontend-mismatch",
            help="Run although the eval's front end mismatches the head's training front end "
            "(a baseline trained on canonical views given raw views with --canon-mode none, or a --canon other than the "
            "canonicalizer the head's features were made with); recorded in metrics.json and the report's label. "
            "Default: refuse. SAVLA's none/oracle modes and the canonicalization wrapper around a head trained on raw "
            "frames need no flag.",
        ),
    ] = False,
    n_exec: Annotated[
        int,
        typer.Option(
            "--n-exec",
            help="Actions executed from each predicted chunk before the "
            "next query (GR00T executes 8 of 16); 1 to the head's chunk length.",
        ),
    ] = 8,
    max_steps: Annotated[
        Optional[int],
        typer.Option(
            "--max-steps",
            help="Step limit per episode (control steps, "
            "1-10000). Default: the suite's (spatial 220, object 280, "
            "goal 300, libero_10 520).",
            show_default=False,
        ),
    ] = None,
    videos: Annotated[
        int,
        typer.Option(
            "--videos",
            help="Write MP4s (third-person | wrist) of the first K episodes; those episodes render every step.",
        ),
    ] = 0,
    workers: Annotated[int, typer.Option("--workers", help="Local worker processes (each with its own env).")] = 1,
    shard: Annotated[
        Optional[str],
        typer.Option(
            "--shard",
            help="Run only shard i of n (i/n): episode k goes to shard k mod n; `savla report` merges the shards.",
            show_default=False,
        ),
    ] = None,
    checkpoint: Annotated[
        Optional[int],
        typer.Option(
            "--checkpoint",
            help="Evaluate the head's checkpoint at this "
            "step (fit-head --checkpoints) instead of its final weights; "
            "screen checkpoints on --init-states disjoint from the "
            "reported evals' (`savla report --screening`).",
            show_default=False,
        ),
    ] = None,
    profile: Annotated[
        bool,
        typer.Option(
            "--profile",
            help="Also print where the episodes' wall time went: "
            "physics (env.step), reset, rendering, canonicalizer, backbone, head "
            "(sampling) and other, in seconds and shares. Always recorded in "
            "metrics.json (`profile`), so a cache hit prints it too; it changes "
            "neither the results nor the artifact id.",
        ),
    ] = False,
    device: Annotated[
        str,
        typer.Option(
            "--device",
            help=f"Where the head, backbone and canonicalizer run: "
            f"{DEVICE_HELP}, or auto (cuda if available, else cpu); one query per "
            f"control step, so a GPU helps big heads and backbones only. Not part "
            f"of the artifact id.",
        ),
    ] = "cpu",
    dtype: Annotated[
        str,
        typer.Option(
            "--dtype",
            help=f"Precision of all three: {DTYPE_HELP}. The backbone is "
            f"built in this dtype whatever the head's features used. bfloat16 changes "
            f"the artifact id.",
        ),
    ] = "float32",
    treatment: Annotated[
        str,
        typer.Option(
            "--treatment",
            help="What is done about the warp's zero-filled wedge (beyond the paper; --canon-mode learned or "
            "oracle-angle): none (the paper), mask-wedge (tokens whose patch is under half covered are masked in "
            "the head's cross-attention), fill-replicate (the warp's replicate border), fill-telea (OpenCV "
            "inpainting). Changes the id when not none; the probe's oracle treatments are not run closed-loop.",
        ),
    ] = "none",
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Run closed-loop LIBERO episodes of a trained head under virtual scene rotations."""
    from savla_cli.canon import require_canonicalizer
    from savla_cli.sim.env import num_tasks
    from savla_cli.infra.specs import parse_indices, parse_rotations
    from stages import evaluate as stage

    check_device_dtype(device, dtype)  # before any artifact is read
    store = get_store(data_dir)
    head_art = store.resolve(head, kind="head", flag="--head")
    canon_art = require_canonicalizer(store.resolve(canon, flag="--canon")) if canon else None
    inits = (
        parse_indices(init_states, "--init-states", upper=stage.N_INIT_STATES, duplicates=False)
        if init_states is not None
        else None
    )
    n_tasks = num_tasks(suite)  # also checks the suite; the range is bounded by it before it is expanded
    task_list = parse_indices(
        tasks, "--tasks", upper=n_tasks, upper_text=f"{suite} has {n_tasks} tasks (0-{n_tasks - 1})"
    )
    opts = stage.Options(
        suite=suite,
        tasks=task_list,
        rotations=parse_rotations(rotations),
        episodes_per_angle=episodes_per_angle,
        seeds=parse_indices(seeds, "--seeds", max_count=stage.MAX_SEEDS),
        canon_mode=canon_mode,
        n_exec=n_exec,
        max_steps=max_steps,
        videos=videos,
        workers=workers,
        shard_spec=shard,
        checkpoint=checkpoint,
        init_states=inits,
        allow_frontend_mismatch=allow_frontend_mismatch,
        device=device,
        dtype=dtype,
        treatment=treatment,
    )
    art = stage.run(store, head_art, opts, canon=canon_art, name=name, force=force)
    m = art.metrics
    fe = m.get("frontend")
    if fe:
        out.print(
            f"front end: trained on {fe['train']['text']}; {fe['eval']['text']} ({fe['relation']}"
            f"{', mismatch allowed' if fe['mismatch_allowed'] else ''})",
            highlight=False,
        )
    print_eval_table(m, f"{m['head']} head, canon {m['canon_mode']}, {m['suite']}")
    if m.get("episodes_per_hour"):
        out.print(f"{m['episodes_per_hour']:.0f} episodes/hour this run")
    if profile:
        print_profile(m)
    out.print(f"plot: {art.path / 'success_vs_angle.png'}")
    report(art, store)
