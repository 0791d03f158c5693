"""An eval episode's scene reset: LIBERO's rebuild against savla's replay of a seed it has seen,
side by side in one process on one LIBERO scene.

Paths, each timed per reset (`RotatedScene.reset(init, seed=scene_seed(...))`, as `eval` does):
  rebuild   the env forgets its scenes first, so every reset rebuilds the MuJoCo model and its
            render context (savla before the replay, and LIBERO's own evaluation)
  replay    the seed was reset before: a soft reset replays the rebuild's draws and restores the
            fixture poses (`LiberoEnv._reset_scene`); the scene is the rebuild's, bit for bit
            (tests/test_sim.py)
A sweep's episodes repeat each (task, init state) at every angle, so all but the first reset of a
scene take the replay path. The paths alternate in every repeat so that a load change hits them
alike; each figure is the median over the resets.

    python bench/reset.py                                  # libero_spatial task 0, 3 init states x 4
    python bench/reset.py --suite libero_goal --json docs/bench/reset.json
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="libero_spatial", help="LIBERO suite (default libero_spatial)")
    ap.add_argument("--task", type=int, default=0, help="task index (default 0)")
    ap.add_argument("--size", type=int, default=128, help="image side in pixels (default 128)")
    ap.add_argument("--inits", type=int, default=3, help="init states, one scene each (default 3)")
    ap.add_argument("--repeats", type=int, default=4, help="alternating repeats per path (default 4)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()

    from savla_cli.sim import make_env
    from savla_cli.sim.rotation import RotatedScene
    from savla_cli.sim.env import scene_seed

    times = {"rebuild": [], "replay": []}
    with make_env(args.suite, args.task, image_size=args.size) as env:
        angles = [-30.0, 0.0, 15.0, 30.0]
        for r in range(args.repeats):
            for init in range(args.inits):
                seed = scene_seed(args.suite, args.task, init)
                angle = angles[r % len(angles)]
                env.forget_scenes()  # forget every scene: a rebuild
                t = time.perf_counter()
                RotatedScene(env, angle).reset(init, seed=seed)
                times["rebuild"].append(time.perf_counter() - t)
                t = time.perf_counter()  # the same scene again at another angle: a replay
                RotatedScene(env, angles[(r + 1) % len(angles)]).reset(init, seed=seed)
                times["replay"].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    out = {
        "suite": args.suite,
        "task": args.task,
        "size": args.size,
        "resets_per_path": len(times["rebuild"]),
        "median_s": {k: round(v, 4) for k, v in med.items()},
        "rebuild_over_replay": round(med["rebuild"] / med["replay"], 1),
        "load_1min": round(os.getloadavg()[0], 2),
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus",
    }
    print(
        f"{args.suite} task {args.task}, {out['resets_per_path']} resets per path: rebuild "
        f"{med['rebuild'] * 1e3:.0f} ms, replay {med['replay'] * 1e3:.0f} ms "
        f"({out['rebuild_over_replay']}x); load {out['load_1min']}"
    )
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
