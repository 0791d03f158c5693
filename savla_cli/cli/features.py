"""CLI for `cache-features`: parse flags, run the stage, print what it made."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

import math

from savla_cli.cli.app import (
    PIPELINE,
    DataDir,
    Force,
    Name,
    app,
    check_int,
    check_seed,
    check_threads,
    get_store,
    out,
    report,
)
from savla_cli.infra.errors import UserError

# savla_cli.infra.device's DEVICE_HELP and DTYPE_HELP, copied (a test checks): importing it here would
# import torch for every `savla --help`. Shared by the CLI of every stage that runs a network.
DEVICE_HELP = "cpu, cuda or cuda:<index>"
DTYPE_HELP = "float32 (default) or bfloat16 (GPUs; breaks the SAVLA head's 1e-4 float32 equivariance bound)"


def check_device_dtype(device: str | None, dtype: str | None, *, default_device: str = "cpu") -> None:
    """--device and --dtype, checked before any artifact is read: an unknown name, or a CUDA device
    this machine lacks, is the one-line error naming the flag (`savla_cli.infra.device`)."""
    from savla_cli.infra.device import resolve_device, resolve_dtype

    resolve_device(device, default=default_device)
    resolve_dtype(dtype)


DEFAULT_PATCH = 14  # the default backbone's ViT-S/14 patch
DEFAULT_MAX_SIZE = 518  # DINOv2's training resolution (37 x 37 patches)
MAX_AUGMENT = 1000  # warped copies per frame
MAX_BATCH = 4096


def _floats(text: str, flag: str, n: int) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != n:
        raise UserError(f"{flag}: '{text}' must be {n} comma-separated numbers, e.g. 0,0,0.9")
    if not all(math.isfinite(x) for x in v):
        raise UserError(f"{flag}: '{text}' must be finite numbers (metres), e.g. 0,0,0.9")
    return v


def check_image_size(
    backbone: str, image_size: int | None, eagle_path: str | None, eagle_config: str | None = None
) -> None:
    """The input sizes each backbone takes: default, a multiple of 14 from 14 to 518; eagle, only its
    checkpoint's vision size (SigLIP's position embeddings are fixed); tiny pools any image, so none."""
    if image_size is None:
        return
    if backbone == "tiny":
        raise UserError(
            f"--image-size: the tiny backbone takes no input size (it pools any image to a fixed "
            f"grid); drop --image-size {image_size}"
        )
    if backbone == "default":
        if image_size % DEFAULT_PATCH or not DEFAULT_PATCH <= image_size <= DEFAULT_MAX_SIZE:
            raise UserError(
                f"--image-size: {image_size} must be a multiple of {DEFAULT_PATCH} from {DEFAULT_PATCH} "
                f"to {DEFAULT_MAX_SIZE} for the default backbone (ViT-S/14; default 126)"
            )
    if backbone == "eagle" and eagle_path:
        from savla_cli.backbones.eagle import native_image_size

        native = native_image_size(eagle_path, eagle_config)  # None: the backbone's loader reports the checkpoint
        if native is not None and image_size != native:
            raise UserError(
                f"--image-size: {image_size} is not {native}, the only size the eagle checkpoint's "
                f"vision tower takes (its position embeddings are fixed); drop --image-size"
            )


@app.command("cache-features", rich_help_panel=PIPELINE)
def cache_features(
    demos: Annotated[
        Optional[str],
        typer.Option(
            "--demos",
            help="Demos artifact (name, id or id prefix) to encode "
            "(default with --rerendered: the demos it re-rendered).",
            show_default=False,
        ),
    ] = None,
    backbone: Annotated[
        str,
        typer.Option(
            "--backbone",
            help="Frozen backbone: default (DINOv2 layer 8 + MiniLM, "
            "offline), eagle (GR00T N1.5 backbone, needs --eagle-path), tiny (tests).",
        ),
    ] = "default",
    eagle_path: Annotated[
        Optional[str],
        typer.Option(
            "--eagle-path",
            help="Local checkpoint folder for --backbone "
            "eagle: GR00T N1.5 as published (config.json, sharded "
            "safetensors + model.safetensors.index.json; the action head "
            "is ignored) or savla's own Eagle layout.",
            show_default=False,
        ),
    ] = None,
    eagle_config: Annotated[
        Optional[str],
        typer.Option(
            "--eagle-config",
            help="With a GR00T N1.5 --eagle-path: the "
            "folder of its Eagle architecture and tokenizer, "
            "gr00t/model/backbone/eagle2_hg_model of an Isaac-GR00T "
            "checkout (default: that of an installed gr00t package).",
            show_default=False,
        ),
    ] = None,
    image_size: Annotated[
        Optional[int],
        typer.Option(
            "--image-size",
            help="Backbone input size in pixels (default backbone: a multiple of 14, default 126).",
            show_default=False,
        ),
    ] = None,
    token_dtype: Annotated[
        str,
        typer.Option(
            "--token-dtype",
            help="Stored token precision: float16 or float32 (the backbone's own precision is --dtype).",
        ),
    ] = "float16",
    device: Annotated[
        str,
        typer.Option(
            "--device",
            help=f"Where the backbone runs: {DEVICE_HELP}, or auto (cuda "
            f"if available, else cpu). Not part of the artifact id; the canonicalizer "
            f"of --canon / --recipe consistent stays on the CPU.",
        ),
    ] = "cpu",
    dtype: Annotated[
        str,
        typer.Option(
            "--dtype",
            help=f"The backbone's weights and compute: {DTYPE_HELP}. "
            f"bfloat16 changes the features, so it changes the artifact id; float32 "
            f"keeps today's ids.",
        ),
    ] = "float32",
    batch_size: Annotated[int, typer.Option("--batch-size", help="Frames per backbone call.")] = 16,
    c_ws: Annotated[
        Optional[str],
        typer.Option(
            "--c-ws",
            help="Workspace rotation centre X,Y,Z (m) for every task; default: read from the simulator per task.",
            show_default=False,
        ),
    ] = None,
    canon: Annotated[
        Optional[str],
        typer.Option(
            "--canon",
            help="Canonicalizer artifact: feed the backbone warp(x, H(theta_hat)) and store theta_hat.",
            show_default=False,
        ),
    ] = None,
    augment_warped: Annotated[
        int,
        typer.Option(
            "--augment-warped",
            help="Add N copies of each frame at theta ~ "
            "U(-30, 30) deg: image warped by the plane homography, state and "
            "actions rotated exactly.",
        ),
    ] = 0,
    augment_seed: Annotated[int, typer.Option("--augment-seed", help="Seed of the augmentation angles.")] = 0,
    rerendered: Annotated[
        Optional[str],
        typer.Option(
            "--rerendered",
            help="Rerender artifact: add one copy of each "
            "frame per non-zero angle it rendered (its image, its rotated "
            "state and actions); the recorded frames stay in.",
            show_default=False,
        ),
    ] = None,
    recipe: Annotated[
        str,
        typer.Option(
            "--recipe",
            help="paper: the frames as given; consistent: canonicalization-"
            "consistent training, every --rerendered view (and the recording) through "
            "eval's front end warp(x, H(theta_hat)) with --canon's theta_hat.",
        ),
    ] = "paper",
    consistent_angle: Annotated[
        str,
        typer.Option(
            "--consistent-angle",
            help="--recipe consistent: estimated "
            "(--canon's theta_hat) or true (warp with the rendered angle; "
            "no --canon).",
        ),
    ] = "estimated",
    threads: Annotated[
        Optional[int],
        typer.Option(
            "--threads",
            help="torch threads (default: $OMP_NUM_THREADS, "
            "else the cores the load average leaves free less one, at "
            "most 2: 1 on 2 cores).",
            show_default=False,
        ),
    ] = None,
    data_dir: DataDir = None,
    name: Name = None,
    force: Force = False,
) -> None:
    """Run the frozen backbone once over demos into an HDF5 features artifact (resumable)."""
    from savla_cli.canon import require_canonicalizer
    from stages import cache_features as stage

    if backbone not in ("default", "eagle", "tiny"):
        raise UserError(f"--backbone: unknown backbone '{backbone}'; choose one of default, eagle, tiny")
    if eagle_config and backbone != "eagle":
        raise UserError("--eagle-config: only --backbone eagle reads it; drop --eagle-config or use --backbone eagle")
    check_image_size(backbone, image_size, eagle_path, eagle_config)
    check_threads(threads)
    check_int(batch_size, "--batch-size", 1, MAX_BATCH, "frames per backbone call")
    if dtype == "float16":  # --dtype was the stored token precision before the backbone's took the name
        raise UserError(
            "--dtype: 'float16' is not a backbone precision (float32, bfloat16); the stored token "
            "precision is --token-dtype (default float16)"
        )
    check_device_dtype(device, dtype)
    check_int(augment_warped, "--augment-warped", 0, MAX_AUGMENT, "copies per frame")
    check_seed(augment_seed, "--augment-seed")
    c_ws_v = _floats(c_ws, "--c-ws", 3) if c_ws else None
    store = get_store(data_dir)
    art_rr = store.resolve(rerendered, kind="rerender", flag="--rerendered") if rerendered else None
    if demos is None and art_rr is None:
        raise UserError("--demos REF is needed (or --rerendered REF, whose demos are then used)")
    art_demos = (
        store.resolve(demos, kind="demos", flag="--demos") if demos is not None else store.get(art_rr.inputs["demos"])
    )
    options: dict = {}
    if backbone == "eagle":
        if not eagle_path:
            raise UserError("--backbone eagle needs --eagle-path FOLDER (a local GR00T N1.5 / Eagle checkpoint)")
        options["path"] = eagle_path
        if eagle_config:
            options["eagle_config"] = eagle_config
    if image_size is not None:
        options["image_size"] = image_size
    art_canon = require_canonicalizer(store.resolve(canon, flag="--canon")) if canon else None
    opts = stage.Options(
        backbone=backbone,
        backbone_options=options,
        token_dtype=token_dtype,
        batch_size=batch_size,
        c_ws=c_ws_v,
        augment_warped=augment_warped,
        seed=augment_seed,
        recipe=recipe,
        consistent_angle=consistent_angle,
        threads=threads,
        device=device,
        dtype=dtype,
    )
    art = stage.run(store, art_demos, opts, canon=art_canon, rerendered=art_rr, name=name, force=force)
    m = art.metrics
    fps = m.get("frames_per_s")
    rate = f", {fps:.1f} frames/s ({m.get('throughput_ratio', 0):.0%} of the backbone's raw rate)" if fps else ""
    out.print(f"{m['frames']} frames x {m['tokens_per_frame']} tokens x {m['dim']}{rate}", highlight=False)
    report(art, store)
