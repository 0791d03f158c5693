"""CLI for the simulator data stages: `collect` (scripted demos) and `rerender` (rotated views)."""

from __future__ import annotations

from typing import Annotated

import typer

from savla_cli.cli.app import (
    PIPELINE,
    DataDir,
    Force,
    Name,
    app,
    check_float,
    check_int,
    check_seed,
    get_store,
    out,
    report,
)
from savla_cli.infra.errors import UserError

MAX_IMAGE_SIZE = 1024  # renders are stored uncompressed: 1024 px is ~3 MB per camera and frame
MAX_DEMOS_PER_TASK = 10_000


def suite_tasks(spec: str, suite: str) -> list[int]:
    """Task indices of `spec` checked against the suite's size (which also checks the suite)."""
    from savla_cli.sim.env import num_tasks
    from savla_cli.infra.specs import parse_indices

    n = num_tasks(suite)
    try:
        return parse_indices(spec, "--tasks", upper=n)
    except UserError as e:
        if "out of range" in e.message or "spans" in e.message or "more than" in e.message:
            raise UserError(f"--tasks: '{spec}' is out of range: {suite} has {n} tasks (0-{n - 1})") from None
        raise


def suite_list(spec: str) -> list[str]:
    """Suites of `--suite`: names, indices into SUITES or ranges of them, comma separated
    (`libero_goal,libero_10`, `2-3`), or `all`; in SUITES order, each once."""
    from savla_cli.sim.env import SUITES
    from savla_cli.infra.specs import parse_indices

    out: set[str] = set()
    for part in (p.strip() for p in spec.split(",")):
        if part == "all":
            out.update(SUITES)
        elif part in SUITES:
            out.add(part)
        elif part[:1].isdigit():
            out.update(
                SUITES[i]
                for i in parse_indices(
                    part,
                    "--suite",
                    upper=len(SUITES),
                    upper_text=f"there are {len(SUITES)} suites (0-{len(SUITES) - 1})",
                )
            )
        else:
            raise UserError(
                f"--suite: unknown suite '{part}'; choose from {', '.join(SUITES)}, their indices "
                f"0-{len(SUITES) - 1} (ranges too) or all"
            )
    return [s for s in SUITES if s in out]


@app.command("collect", rich_help_panel=PIPELINE)
def collect(
    suite: Annotated[
        str,
        typer.Option(
            "--suite",
            help="libero_spatial, libero_object, libero_goal, libero_10 (indices 0-3), a list or range "
            "of them (libero_goal,libero_10 or 2-3) or all; one artifact per suite.",
            show_default=False,
        ),
    ],
    tasks: Annotated[str, typer.Option("--tasks", help="Task indices, e.g. 0-9 or 1,2,4.")] = "0-9",
    demos_per_task: Annotated[int, typer.Option("--demos-per-task", help="Successful demos to keep per task.")] = 50,
    seed: Annotated[int, typer.Option("--seed", help="Seed of layouts and expert noise; same seed, same demos.")] = 0,
    image_size: Annotated[int, typer.Option("--image-size", help="Side of the square renders (LIBERO: 128).")] = 128,
    workers: Annotated[
        int,
        typer.Option(
            "--workers",
            help="Processes collecting whole tasks side by side (one thread "
            "each); the demos are the same at any count.",
        ),
    ] = 1,
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Record scripted demos (pick-and-place, drawers, knobs, pushes, doors) in the official LIBERO HDF5 layout."""
    from stages import collect as stage

    suites = suite_list(suite)
    task_lists = {s: suite_tasks(tasks, s) for s in suites}
    check_int(demos_per_task, "--demos-per-task", 1, MAX_DEMOS_PER_TASK)
    check_seed(seed)
    check_int(image_size, "--image-size", 8, MAX_IMAGE_SIZE, "pixels per side; LIBERO: 128")
    check_int(workers, "--workers", 1, 64, "processes")
    opts = {
        s: stage.Options(
            suite=s,
            tasks=task_lists[s],
            demos_per_task=demos_per_task,
            seed=seed,
            image_size=image_size,
            workers=workers,
        )
        for s in suites
    }  # all checked first
    store = get_store(data_dir)
    for s in suites:
        art = stage.run(store, opts[s], force=force, name=name if name is None or len(suites) == 1 else f"{name}-{s}")
        m = art.metrics
        out.print(
            f"{s}: kept {m['demos']} demos in {m['attempts']} attempts over {m['tasks']} task(s); "
            f"{m['demos_per_hour_states_only']:.0f} demos/h without rendering, "
            f"{m['demos_per_hour_with_rendering']:.0f} with"
        )
        report(art, store)


@app.command("rerender", rich_help_panel=PIPELINE)
def rerender(
    demos: Annotated[
        str, typer.Option("--demos", help="Demos artifact (name, id or id prefix) with sim states.", show_default=False)
    ],
    rotations: Annotated[
        str, typer.Option("--rotations", help="Scene rotations in degrees: start:stop:step or a list.")
    ] = "-30:30:5",
    random_deg: Annotated[
        float | None,
        typer.Option(
            "--random-deg",
            help="Instead of --rotations: render every frame once, at its own angle drawn from "
            "U(-D, D) degrees (consistent training's views; one render per frame).",
            show_default=False,
        ),
    ] = None,
    seed: Annotated[
        int,
        typer.Option("--seed", help="Seed of the --random-deg angles (a pure function of seed, file, demo and frame)."),
    ] = 0,
    frame_stride: Annotated[
        int,
        typer.Option(
            "--frame-stride",
            help="Render only every Nth frame (frames 0, N, 2N, ...; states and actions of every frame are "
            "kept): the held-out renders of 'savla probe', N times cheaper. Training stages refuse such a "
            "rerender. 1: every frame.",
        ),
    ] = 1,
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Re-render every frame's third-person image from orbited cameras, state and actions rotated to match."""
    from savla_cli.infra.specs import parse_rotations
    from stages import rerender as stage

    check_float(random_deg, "--random-deg", 0, 180, lo_open=True, hint="degrees")
    check_seed(seed)
    angles = parse_rotations(rotations)
    store = get_store(data_dir)
    parent = store.resolve(demos, kind="demos", flag="--demos")
    opts = stage.Options(rotations=angles, random_deg=random_deg, seed=seed, frame_stride=frame_stride)
    art = stage.run(store, parent, opts, name=name, force=force)
    m = art.metrics
    what = (
        f"one angle each from U(-{m['random_deg']:g}, {m['random_deg']:g}) deg"
        if m.get("random_deg")
        else f"{len(m['rotations'])} rotation(s)"
    )
    out.print(f"re-rendered {m['frames']} frames at {what} over {m['tasks']} task(s)")
    report(art, store)
