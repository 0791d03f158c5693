"""What the frozen backbone is fed under scene rotation: one figure, a row per angle.

Columns: the rotated third-person render (what the camera sees after the virtual scene rotation,
`savla_cli.sim.rotation.RotatedScene`), that render warped back by the TRUE angle (the canonical
view of `--canon-mode oracle-angle`: `savla_cli.policy.frontend.canonical_image`, a homography of the
table plane), and the true canonical view (`--canon-mode oracle-view`: the unrotated camera on the
rotated scene). The learned canonicalizer's view is the middle column with theta_hat in place of
the angle. Each scene is reset as eval resets it (`scene_seed`, LIBERO's init state, the eval's
no-op settling steps), at the image size the heads were trained at (84 px by default), then
enlarged without smoothing so its pixels stay visible.

    python experiments/warp_views.py --task 0 --angles=-25,-15,0,15,25 --out docs/warp_views_spatial0.png
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import savla_cli  # noqa: E402,F401  first: pins numpy's BLAS kernels before numpy loads (savla_cli/infra/blas.py)
from savla_cli.infra.errors import UserError  # noqa: E402
from savla_cli.report.plots import plot_image_grid  # noqa: E402
from savla_cli.infra.specs import parse_rotations  # noqa: E402

COLUMNS = ("rotated render", "warped back by the true angle", "true canonical view")


def views(suite: str, task: int, init: int, angles: list[float], size: int) -> list[tuple]:
    """Per angle (deg): (rotated render, its warp back by the true angle, the true canonical view),
    uint8 (size, size, 3) each."""
    from savla_cli.policy import frontend
    from savla_cli.canon.homography import PlaneCamera
    from savla_cli.sim import make_env
    from savla_cli.sim.env import scene_seed
    from savla_cli.sim.rotation import RotatedScene
    from stages.evaluate import WAIT_STEPS
    from savla_cli.rollout.episodes import NOOP

    out = []
    with make_env(suite, task, image_size=size, render=True) as env:
        camera = PlaneCamera.from_geometry(env.camera_geometry())  # canonical: before any orbit
        for angle in angles:
            renders = []
            for oracle_view in (False, True):
                scene = RotatedScene(env, angle, oracle_view=oracle_view)
                scene.reset(init, seed=scene_seed(suite, task, init))
                for _ in range(WAIT_STEPS):
                    scene.step(NOOP)
                renders.append(scene.render())
            rotated, true_view = renders
            warped = frontend.canonical_image("oracle-angle", rotated, math.radians(angle), camera)
            out.append((rotated, warped, true_view))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="libero_spatial", help="LIBERO suite (default libero_spatial)")
    ap.add_argument("--task", type=int, default=0, help="task index in the suite (default 0)")
    ap.add_argument("--init", type=int, default=0, help="LIBERO init state (default 0)")
    ap.add_argument("--angles", default="-25,-15,0,15,25", help="scene rotations in degrees, as eval's --rotations")
    ap.add_argument("--image-size", type=int, default=84, help="render size in pixels (default 84, the heads')")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    args = ap.parse_args(argv)
    try:
        angles = parse_rotations(args.angles, flag="--angles")
        if args.image_size < 16:
            raise UserError(f"--image-size: {args.image_size} px is too small to show; give 16 or more")
        if not args.out.parent.is_dir():
            raise UserError(f"--out: folder {args.out.parent} does not exist")
        from savla_cli.sim.env import num_tasks

        if not 0 <= args.task < num_tasks(args.suite):
            raise UserError(f"--task: {args.suite} has tasks 0-{num_tasks(args.suite) - 1}, not {args.task}")
        rows = views(args.suite, args.task, args.init, angles, args.image_size)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    title = f"{args.suite} task {args.task}, init state {args.init}, {args.image_size} px"
    plot_image_grid(args.out, rows, [f"θ = {a:+g}°" for a in angles], COLUMNS, title)
    print(f"{args.out}: {len(angles)} angles x {len(COLUMNS)} views")
    return 0


if __name__ == "__main__":
    sys.exit(main())
