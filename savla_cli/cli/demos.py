"""CLI for the demonstration stages that need no simulator: `import-demos` and `subset`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from savla_cli.cli.app import PIPELINE, DataDir, Force, Name, app, get_store, out, report


@app.command("import-demos", rich_help_panel=PIPELINE)
def import_demos(
    paths: Annotated[
        list[Path],
        typer.Argument(
            help="LIBERO demonstration files in the official HDF5 layout, one per task (*_demo.hdf5), or ONE "
            "LeRobot dataset folder (it has meta/info.json; formats v2.0, v2.1, v3.0).",
            show_default=False,
        ),
    ],
    image_key: Annotated[
        Optional[str],
        typer.Option(
            "--image-key",
            help="LeRobot: the third-person camera feature (default: observation.images.image or image).",
            show_default=False,
        ),
    ] = None,
    wrist_key: Annotated[
        Optional[str],
        typer.Option(
            "--wrist-key",
            help="LeRobot: the wrist camera feature "
            "(default: observation.images.image2, "
            "observation.images.wrist_image or wrist_image).",
            show_default=False,
        ),
    ] = None,
    state_key: Annotated[
        Optional[str],
        typer.Option(
            "--state-key",
            help="LeRobot: the 8-D state feature, eef "
            "pos, eef axis-angle and 2 gripper joints (default: "
            "observation.state or state).",
            show_default=False,
        ),
    ] = None,
    action_key: Annotated[
        Optional[str],
        typer.Option(
            "--action-key", help="LeRobot: the 7-D action feature (default: action or actions).", show_default=False
        ),
    ] = None,
    orientation: Annotated[
        Optional[str],
        typer.Option(
            "--orientation",
            help="LeRobot: how its frames are "
            "stored: rotated-180 (the public LIBERO datasets: the "
            "raw render turned by 180 degrees), bottom-up (LIBERO's "
            "HDF5 order) or upright. Default: rotated-180.",
            show_default=False,
        ),
    ] = None,
    suite: Annotated[
        Optional[str],
        typer.Option(
            "--suite",
            help="LeRobot: import only the episodes of this "
            "suite's tasks (libero_spatial, libero_object, libero_goal, "
            "libero_10); needed when an instruction is a task of two.",
            show_default=False,
        ),
    ] = None,
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Register LIBERO demonstrations as a demos artifact: official-layout HDF5 files (validated first),
    or a LeRobot dataset folder converted into that layout (one HDF5 file per task; frames, states
    and actions checked against the dataset's meta data; no MuJoCo states, so no rerender)."""
    from stages import import_demos as stage

    flags = dict(
        image_key=image_key,
        wrist_key=wrist_key,
        state_key=state_key,
        action_key=action_key,
        orientation=orientation,
        suite=suite,
    )
    given = {k: v for k, v in flags.items() if v is not None}
    opts = stage.Options(lerobot=stage.LeRobotOptions(**given) if given else None)
    store = get_store(data_dir)
    art = stage.run(store, paths, opts, name=name, force=force)
    m = art.metrics
    source = f" from a LeRobot {m['format'].split()[-1]} dataset" if "format" in m else ""
    skipped = f" ({m['episodes_skipped']} episodes of other suites left out)" if m.get("episodes_skipped") else ""
    out.print(f"imported {m['tasks']} task file(s), {m['demos']} demos, {m['frames']} frames{source}{skipped}")
    report(art, store)


@app.command("subset", rich_help_panel=PIPELINE)
def subset(
    demos: Annotated[
        str,
        typer.Option(
            "--demos", help="Demos artifact (name, id or id prefix) to take the subset of.", show_default=False
        ),
    ],
    fraction: Annotated[
        float,
        typer.Option(
            "--fraction",
            help="Fraction of each task's demos to keep, in (0, 1]; "
            "round(F*n), at least 1 per task. The paper uses 0.1 and 0.25.",
            show_default=False,
        ),
    ],
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the per-task demo order; subsets at one seed are nested.")
    ] = 0,
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Make a data-efficiency subset: the same demos for every method, nested across fractions."""
    from stages import subset as stage

    store = get_store(data_dir)
    parent = store.resolve(demos, kind="demos", flag="--demos")
    opts = stage.Options(fraction=fraction, seed=seed)
    art = stage.run(store, parent, opts, name=name, force=force)
    m = art.metrics
    out.print(f"kept {m['demos']} of {m['parent_demos']} demos over {m['tasks']} task(s)")
    report(art, store)
