"""savla's render paths against a bare MuJoCo render of the same two cameras, side by side in one
process on one LIBERO scene.

Paths, each timed per frame (both 128 px cameras, agentview and the wrist camera):
  bare      mujoco.Renderer on the env's own model and data: update_scene + render per camera,
            with multisampling and reflections off as savla sets them (the renderer's own speed)
  env       LiberoEnv.render for both cameras (robosuite's offscreen context, the upright flip)
  collect   collect's render pass per frame: set_state of a recorded state, then env.render x 2
            and the robot arrays (stages/collect.py render_demo)
  eval      one policy query's images: env.observe(images=True) (rendering + state + object poses)
The paths are interleaved in every repeat so that a load change hits them alike; each figure is
the median of the repeats' per-frame times. The ratio to `bare` is what the issue asks for (goal:
within 1.3x); rerender's pass is collect's plus a camera move (`place_camera`) per frame.

    python bench/render.py                          # libero_spatial task 0, 128 px, 30 frames x 5
    python bench/render.py --size 84 --json docs/bench/render.json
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

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="libero_spatial", help="LIBERO suite (default libero_spatial)")
    ap.add_argument("--task", type=int, default=0, help="task index (default 0)")
    ap.add_argument("--size", type=int, default=128, help="image side in pixels (default 128, collect's)")
    ap.add_argument("--frames", type=int, default=30, help="frames per path per repeat (default 30)")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved repeats (default 5)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from savla_cli.sim import make_env
    from savla_cli.infra.threads import set_render_threads

    set_render_threads()
    env = make_env(args.suite, args.task, render=True, image_size=args.size)
    env.reset(init_state=0)
    rng = np.random.default_rng(0)
    states = []  # a short random-action rollout: frames that differ, as in a demo
    for _ in range(args.frames):
        env.step(np.concatenate([rng.uniform(-0.3, 0.3, 6), [-1.0]]))
        states.append(env.get_state())
    cams = list(env.cameras)
    model, data = env.sim.model._model, env.sim.data._data
    bare = mujoco.Renderer(model, args.size, args.size)
    bare.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def run_bare():
        for cam in cams:
            bare.update_scene(data, camera=cam)
            bare.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            bare.render()

    def run_env():
        for cam in cams:
            env.render(cam)

    def run_collect(state):
        env.set_state(state)
        for cam in cams:
            env.render(cam)
        env.robot_arrays()

    def run_eval():
        env.observe(images=True)

    paths = {
        "bare": lambda s: run_bare(),
        "env": lambda s: run_env(),
        "collect": run_collect,
        "eval": lambda s: run_eval(),
    }
    per_frame = {k: [] for k in paths}
    for fn in paths.values():  # warm-up
        fn(states[0])
    for _ in range(args.repeats):
        for k, fn in paths.items():
            env.set_state(states[0])
            t0 = time.perf_counter()
            for s in states:
                fn(s)
            per_frame[k].append((time.perf_counter() - t0) / len(states))
    med = {k: statistics.median(v) for k, v in per_frame.items()}
    load = os.getloadavg()[0]
    print(
        f"{args.suite} task {args.task}, {len(cams)} cameras at {args.size} px, {args.frames} frames x "
        f"{args.repeats} repeats, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')}, load {load:.2f}"
    )
    for k, v in med.items():
        print(
            f"  {k:<8} {1e3 * v:7.2f} ms/frame   {v / med['bare']:5.2f}x bare   "
            f"(min {1e3 * min(per_frame[k]):.2f}, max {1e3 * max(per_frame[k]):.2f})"
        )
    if args.json:
        out = {
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_1min": load},
            "suite": args.suite,
            "task": args.task,
            "size": args.size,
            "cameras": cams,
            "frames": args.frames,
            "repeats": args.repeats,
            "ms_per_frame": {k: 1e3 * v for k, v in med.items()},
            "ratio_to_bare": {k: v / med["bare"] for k, v in med.items()},
            "all_ms": {k: [1e3 * x for x in v] for k, v in per_frame.items()},
        }
        tmp = args.json.with_name(f".{args.json.name}.tmp")
        tmp.write_text(json.dumps(out, indent=2) + "\n")
        tmp.replace(args.json)
        print(f"wrote {args.json}")
    bare.close()
    env.close()


if __name__ == "__main__":
    main()
