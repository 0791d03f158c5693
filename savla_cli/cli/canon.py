"""CLI for `fit-canon`: train the canonicalizer's scorer, calibrate its gain, report its accuracy."""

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
    check_threads,
    get_store,
    out,
    report,
)
from savla_cli.cli.features import DEVICE_HELP, DTYPE_HELP, check_device_dtype

MAX_STEPS = 10_000_000
MAX_BATCH = 4096
N_FIXED_INIT_STATES = 50  # LIBERO's fixed init states per task: the held-out report renders from these


@app.command("fit-canon", rich_help_panel=PIPELINE)
def fit_canon(
    demos: Annotated[
        str,
        typer.Option(
            "--demos",
            help="Demos artifact (name, id or prefix) whose third-person frames are the canonical views to train on.",
            show_default=False,
        ),
    ],
    steps: Annotated[int, typer.Option("--steps", help="Training steps (paper: 3,000).")] = 3000,
    batch: Annotated[int, typer.Option("--batch", help="Frames per step (paper: 32).")] = 32,
    lr: Annotated[float, typer.Option("--lr", help="AdamW learning rate (paper: 1e-4).")] = 1e-4,
    lam: Annotated[float, typer.Option("--lam", help="Weight of the rotation-consistency term of L_canon.")] = 1.0,
    image_size: Annotated[int, typer.Option("--image-size", help="Side of the candidate views in pixels.")] = 48,
    passes: Annotated[
        int,
        typer.Option(
            "--passes",
            help="Candidate passes at inference: 1 is the paper's circular "
            "mean; 2 re-centres the 8 candidates on the first estimate (refinement). "
            "Both are calibrated and reported either way.",
        ),
    ] = 1,
    disk: Annotated[
        float,
        typer.Option(
            "--disk",
            help="Refinement: score only the support-plane disk about c_ws "
            "(this fraction of the largest in-view radius; 0 = off, the paper).",
        ),
    ] = 0.0,
    max_frames: Annotated[
        int, typer.Option("--max-frames", help="Training frames, evenly spaced over the demos.")
    ] = 4000,
    n_cal: Annotated[int, typer.Option("--n-cal", help="Calibration frames at known angles (paper: 12).")] = 12,
    cal_deg: Annotated[
        float,
        typer.Option(
            "--cal-deg",
            help="Calibration angles are drawn from U(-D, D) degrees; "
            "the one scalar gain is fitted over this range (default: the paper's "
            "evaluation range -30..30).",
        ),
    ] = 30.0,
    n_eval: Annotated[int, typer.Option("--n-eval", help="Held-out fixed init states rendered for the report.")] = 3,
    eval_task: Annotated[
        int,
        typer.Option(
            "--eval-task", help="Which task of the demos artifact (0-based) is rendered for calibration and the report."
        ),
    ] = 0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of initialisation, batches and angles.")] = 0,
    rendered: Annotated[
        str | None,
        typer.Option(
            "--rendered",
            help="Not the paper: a rerender artifact of these demos (e.g. savla rerender --random-deg 30); "
            "part of every batch trains on its real renders at known angles instead of synthetic "
            "warps.",
            show_default=False,
        ),
    ] = None,
    rendered_frac: Annotated[
        float,
        typer.Option(
            "--rendered-frac", help="With --rendered: fraction of every batch that are rendered pairs, in (0, 1]."
        ),
    ] = 0.5,
    threads: Annotated[
        int | None,
        typer.Option(
            "--threads",
            help="torch and OpenCV threads (default: "
            "$OMP_NUM_THREADS, else the cores the load average leaves free "
            "less one: 1 on 2 cores).",
            show_default=False,
        ),
    ] = None,
    device: Annotated[
        str,
        typer.Option(
            "--device",
            help=f"Where the scorer trains and scores the calibration "
            f"and report frames: {DEVICE_HELP}, or auto (cuda if available, else "
            f"cpu). Not part of the artifact id.",
        ),
    ] = "cpu",
    dtype: Annotated[
        str,
        typer.Option(
            "--dtype",
            help=f"The scorer's compute precision: {DTYPE_HELP}; bfloat16 "
            f"autocasts its convolutions (weights stay float32) and changes the "
            f"artifact id.",
        ),
    ] = "float32",
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Fit the canonicalizer (paper Sec. IV-C) and report its angle error on held-out rendered frames."""
    check_int(steps, "--steps", 1, MAX_STEPS, "paper: 3,000")
    check_int(batch, "--batch", 1, MAX_BATCH, "paper: 32")
    check_float(lr, "--lr", 0, lo_open=True, hint="paper: 1e-4")
    check_float(lam, "--lam", 0)
    check_int(image_size, "--image-size", 8, 512, "side of the candidate views; default 48")
    check_int(passes, "--passes", 1, 8)
    check_float(disk, "--disk", 0, 1, hint="a fraction of the largest in-view radius; 0 = off")
    check_int(max_frames, "--max-frames", 1)
    check_int(n_cal, "--n-cal", 1, 100_000)
    check_float(cal_deg, "--cal-deg", 0, 180, lo_open=True, hint="degrees")
    check_int(n_eval, "--n-eval", 1, N_FIXED_INIT_STATES, "LIBERO's fixed init states per task")
    check_int(eval_task, "--eval-task", 0)
    check_seed(seed)
    check_float(rendered_frac, "--rendered-frac", 0, 1, lo_open=True, hint="a fraction of every batch")
    check_threads(threads)
    check_device_dtype(device, dtype)
    from savla_cli.infra.threads import set_threads

    set_threads(threads)
    from savla_cli.infra import ui
    from savla_cli.canon.scorer import CanonConfig
    from stages import fit_canon as stage

    store = get_store(data_dir)
    art_in = store.resolve(demos, kind="demos", flag="--demos")
    rendered_art = store.resolve(rendered, kind="rerender", flag="--rendered") if rendered else None
    opts = stage.Options(
        config=CanonConfig(image_size=image_size, steps=steps, batch=batch, lr=lr, lam=lam, passes=passes, disk=disk),
        max_frames=max_frames,
        n_cal=n_cal,
        cal_deg=cal_deg,
        n_eval=n_eval,
        eval_task=eval_task,
        seed=seed,
        rendered_frac=rendered_frac,
        device=device,
        dtype=dtype,
    )
    with ui.progress("fit-canon") as bar:
        task = bar.add_task("train", total=steps, info="")
        run = {"avg": None}

        def on_step(step: int, loss: float, stats: dict) -> None:
            run["avg"] = loss if run["avg"] is None else 0.98 * run["avg"] + 0.02 * loss
            info = f"loss {run['avg']:.4f}  err0 {stats['err0_deg']:.1f} deg  errD {stats['errD_deg']:.1f} deg"
            bar.update(task, completed=step + 1, info=info)  # a resumed build starts part-way

        art = stage.run(store, art_in, opts, rendered=rendered_art, name=name, force=force, on_step=on_step, log=ui.log)
    m = art.metrics
    out.print(
        f"scorer: {m['params']:,} parameters, {m['frames']} frames, {m['steps']} steps, "
        f"loss {m['loss_first']:.4f} -> {m['loss_last']:.4f}"
    )
    for p, r in m["report"]["passes"].items():
        s = r["summary"]
        what = "paper recipe, 1 pass" if p == "1" else f"refined, {p} passes"
        out.print(
            f"{what}: gain {r['gain']:.4f} (fitted over ±{cal_deg:g}°); mean|max abs error (deg) after gain: "
            f"-30..30 {s['pm30']['cal']['mean_abs_deg']:.2f}|{s['pm30']['cal']['max_abs_deg']:.2f}, "
            f"-45..45 {s['pm45']['cal']['mean_abs_deg']:.2f}|{s['pm45']['cal']['max_abs_deg']:.2f}, "
            f"circle {s['circle']['cal']['mean_abs_deg']:.2f}|{s['circle']['cal']['max_abs_deg']:.2f}; "
            f"before gain -30..30 {s['pm30']['raw']['mean_abs_deg']:.2f}"
        )
    report(art, store)
