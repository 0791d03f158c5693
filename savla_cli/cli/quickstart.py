"""`quickstart`: the whole pipeline on the embedded default, with no flags (the README's command).

collect scripted demos -> fit-canon -> cache-features (default backbone, canonical views) ->
fit-head (SAVLA and the GR00T-style baseline, CPU-sized) -> eval both under rotations -> report.
Every step is an artifact, so a second run is a chain of cache hits and finishes in seconds.
This is orchestration only: each step is the same stage function its own command calls.
"""

from __future__ import annotations

import time
from typing import Annotated, Optional

import typer

from savla_cli.cli.app import PIPELINE, DataDir, app, get_store, out


@app.command("quickstart", rich_help_panel=PIPELINE)
def quickstart(
    suite: Annotated[str, typer.Option("--suite", help="LIBERO suite to run on.")] = "libero_object",
    tasks: Annotated[str, typer.Option("--tasks", help="Task indices, e.g. 0 or 0-9.")] = "0",
    demos_per_task: Annotated[int, typer.Option("--demos-per-task", help="Scripted demos collected per task.")] = 10,
    canon_steps: Annotated[
        int, typer.Option("--canon-steps", help="Training steps of the canonicalizer's scorer (paper: 3,000).")
    ] = 300,
    steps: Annotated[
        int,
        typer.Option(
            "--steps",
            help="Training steps of each head (CPU-sized heads, batch 16); a checkpoint is also kept at half of them.",
        ),
    ] = 3000,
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
    data_dir: DataDir = None,
) -> None:
    """Run the whole pipeline end to end on one LIBERO task and print the SAVLA vs. baseline table."""
    from savla_cli import ui
    from savla_cli.canon.scorer import CanonConfig
    from savla_cli.cli.evaluate import print_eval_table
    from savla_cli.cli.head import PRESETS
    from savla_cli.errors import UserError
    from savla_cli.specs import parse_indices, parse_rotations
    from savla_cli.threads import set_threads
    from stages import cache_features, collect, evaluate, fit_canon, fit_head, report

    if preset not in PRESETS:
        raise UserError(f"--preset: '{preset}' must be one of {', '.join(PRESETS)}")
    if demos_per_task < 1 or steps < 1 or canon_steps < 1:
        raise UserError("--demos-per-task, --steps and --canon-steps must be at least 1")
    task_list = parse_indices(tasks, "--tasks")
    angles = parse_rotations(rotations)
    store = get_store(data_dir)
    set_threads()  # torch and OpenCV threads of the stages below (cache-features and eval pick theirs alike)
    t_start = time.time()
    timings: dict[str, float] = {}

    def step(label: str):
        ui.console.rule(f"[bold]{label}")
        return time.time()

    t = step(f"1/6 collect {demos_per_task} scripted demos per task ({suite}, tasks {tasks})")
    demos = collect.run(
        store,
        collect.Options(suite=suite, tasks=task_list, demos_per_task=demos_per_task, seed=seed),
        name="quickstart-demos",
    )
    timings["collect"] = time.time() - t

    t = step(f"2/6 fit-canon ({canon_steps} steps)")
    with ui.progress("fit-canon") as bar:
        tid = bar.add_task("train", total=canon_steps, info="")
        canon = fit_canon.run(
            store,
            demos,
            fit_canon.Options(config=CanonConfig(steps=canon_steps), seed=seed),
            name="quickstart-canon",
            on_step=lambda k, loss, s: bar.update(tid, advance=1, info=f"loss {loss:.4f}"),
            log=ui.log,
        )
    timings["fit-canon"] = time.time() - t
    cm = canon.metrics
    ui.log(f"canonicalizer: {canon.id[:12]}  {_canon_summary(cm)}")

    t = step(f"3/6 cache-features (default backbone at {image_size} px, canonical views)")
    feature_opts = cache_features.Options(backbone="default", backbone_options={"image_size": image_size})
    feats = {"savla": cache_features.run(store, demos, feature_opts, canon=canon, name="quickstart-features")}
    timings["cache-features"] = time.time() - t
    t = step(f"3/6 cache-features (default backbone at {image_size} px, raw views: the baseline trains on them)")
    feats["groot"] = cache_features.run(store, demos, feature_opts, name="quickstart-features-raw")
    timings["cache-features raw"] = time.time() - t

    heads = {}
    for kind in ("savla", "groot"):
        t = step(f"4/6 fit-head {kind} ({preset} preset, {steps} steps)")
        tc = fit_head.TrainConfig(
            steps=steps,
            seed=seed,
            checkpoints=[steps // 2] if steps >= 2 else [],
            save_every=max(1, min(500, steps // 10 or 1)),
        )
        heads[kind] = fit_head.run(
            store,
            feats[kind],
            fit_head.Options(head=kind, config=dict(PRESETS[preset]), train_config=tc),
            name=f"quickstart-{kind}",
        )
        timings[f"fit-head {kind}"] = time.time() - t

    evals = []
    for kind, mode in (("savla", "learned"), ("groot", "none"), ("groot", "learned")):
        t = step(f"5/6 eval {kind} head, canon {mode}, angles {rotations}, {episodes_per_angle} episodes each")
        opts = evaluate.Options(
            suite=suite,
            tasks=task_list,
            rotations=angles,
            episodes_per_angle=episodes_per_angle,
            seeds=[seed],
            canon_mode=mode,
            max_steps=max_steps,
            videos=1,
        )
        ev = evaluate.run(
            store, heads[kind], opts, canon=canon if mode == "learned" else None, name=f"quickstart-eval-{kind}-{mode}"
        )
        timings[f"eval {kind} {mode}"] = time.time() - t
        evals.append(ev)
        print_eval_table(ev.metrics, f"{kind} head, canon {mode}")

    t = step("6/6 report")
    rep = report.run(store, evals, name="quickstart-report")
    timings["report"] = time.time() - t
    out.print((rep.path / "report.md").read_text(), highlight=False, markup=False)
    out.print(f"plot: {rep.path / 'success_vs_angle.png'}")
    out.print(f"videos: {', '.join(str(e.path / 'videos') for e in evals)}")
    out.print("time per step (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    out.print(
        f"quickstart finished in {time.time() - t_start:.0f} s; every step is an artifact "
        f"(savla ls), so a rerun is a chain of cache hits"
    )


def _canon_summary(m: dict) -> str:
    try:
        s = m["report"]["passes"]["1"]["summary"]["pm30"]["cal"]
        return f"mean abs angle error over -30..30 after gain: {s['mean_abs_deg']:.2f} deg"
    except (KeyError, TypeError):
        return ""
