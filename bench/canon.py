"""Benchmarks of the canonicalizer: inference latency, and a stand-in demos artifact for fit-canon.

python bench/canon.py speed [--canon REF]         theta_hat + canonical view latency on CPU
python bench/canon.py reeval --canon REF [REF ...] --M 8,16
    re-runs fit-canon's calibration + held-out report on trained artifacts with M candidates at
    inference (finer spacing than the M = 8 the scorer was trained with), 1 and 2 passes
python bench/canon.py frames --suite libero_object --tasks 0-4 --name canon-frames
    renders canonical (theta = 0) agentview frames of seeded random layouts with a randomly
    wandering arm, one subprocess per task (one GL context per process), and imports them as
    a demos artifact: training frames for `savla fit-canon` when no collected demos exist.
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TRAIN_SEED = 20_000  # layouts for training frames; fit-canon calibrates on 10_000 + i, evaluates on fixed states


def render_task(suite: str, task: int, episodes: int, steps: int, every: int, out: Path) -> None:
    """One task's frames as a LIBERO-layout file (runs in its own process)."""
    from savla_cli.formats.demos import LiberoFileWriter
    from savla_cli.formats.orientation import bottom_up
    from savla_cli.sim import make_env

    env = make_env(suite, task, render=True)
    rng = np.random.default_rng(TRAIN_SEED + task)
    info = {"problem_name": env.info.name, "domain_name": "robosuite", "language_instruction": env.instruction}
    with LiberoFileWriter(
        out,
        env_name="canon-frames",
        problem_info=info,
        bddl_file_name=env.info.bddl_file,
        bddl_file_content="",
        env_args={"source": "bench/canon.py frames"},
    ) as w:
        for e in range(episodes):
            np.random.seed(TRAIN_SEED + 100 * task + e)
            obs = env.reset()
            a = np.zeros(7)
            rec = {k: [] for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_pos", "ee_ori", "gripper_states")}
            states, actions = [], []
            for t in range(steps):
                a = 0.8 * a + 0.2 * rng.uniform(-1, 1, 7)  # a smooth random walk of the arm
                obs, *_ = env.step(a, images=t % every == 0)
                if t % every == 0:
                    rec["agentview_rgb"].append(bottom_up(obs.images["agentview"]))  # stored as LIBERO does
                    rec["eye_in_hand_rgb"].append(bottom_up(obs.images["robot0_eye_in_hand"]))
                    rec["ee_pos"].append(obs.state[:3])
                    rec["ee_ori"].append(obs.state[3:6])
                    rec["gripper_states"].append(obs.state[6:])
                    states.append(env.get_state())
                    actions.append(a.copy())
            n = len(actions)
            o = {k: np.stack(v) for k, v in rec.items()}
            o["ee_states"] = np.concatenate([o["ee_pos"], o["ee_ori"]], 1)
            o["joint_states"] = np.zeros((n, 7))
            w.add_demo(f"demo_{e}", obs=o, actions=np.stack(actions), states=np.stack(states))
    env.close()


def frames(args) -> None:
    from savla_cli.infra.specs import parse_indices
    from savla_cli.infra.store import Store
    from stages import import_demos

    tasks = parse_indices(args.tasks)
    tmp = Path(tempfile.mkdtemp(prefix="canon-frames-"))
    paths = []
    for t in tasks:
        out = tmp / f"{args.suite}_task{t}_demo.hdf5"
        t0 = time.time()
        subprocess.run(
            [
                sys.executable,
                __file__,
                "_task",
                args.suite,
                str(t),
                str(args.episodes),
                str(args.steps),
                str(args.every),
                str(out),
            ],
            check=True,
        )
        print(f"task {t}: {time.time() - t0:.0f} s", flush=True)
        paths.append(out)
    store = Store(args.data_dir)
    art = import_demos.run(store, paths, name=args.name)
    print(json.dumps(art.metrics), art.id)


def speed(args) -> None:
    import torch

    from savla_cli.canon.homography import PlaneCamera
    from savla_cli.canon.scorer import CanonConfig, Canonicalizer, load

    torch.set_num_threads(args.threads)
    if args.canon:
        from savla_cli.infra.store import Store

        model, cams = load(Store(args.data_dir).resolve(args.canon, kind="canon", flag="--canon").path)
        cam = next(iter(cams.values()))
    else:
        model = Canonicalizer(CanonConfig()).eval()
        K = np.array([[154.51, 0, 63.5], [0, 154.51, 63.5], [0, 0, 1]])
        R = np.array([[0, 0.5288, -0.8488], [1, 0, 0], [0, -0.8488, -0.5288]])
        cam = PlaneCamera(K, R, np.array([0.8966, 0, 0.65]), 0.0, np.zeros(3), 128, 128)
    imgs = np.random.default_rng(0).integers(0, 255, (args.n, cam.height, cam.width, 3), dtype=np.uint8)
    model.theta_hat(imgs[0], cam)  # warm-up
    for label, batch in (("batch 1", 1), (f"batch {args.n}", args.n)):
        t = time.perf_counter()
        for i in range(0, args.n, batch):
            model.theta_hat(imgs[i : i + batch] if batch > 1 else imgs[i], cam)
        ms = (time.perf_counter() - t) / args.n * 1e3
        print(f"theta_hat {label}: {ms:.2f} ms/image (passes={model.config.passes}, {model.config.image_size} px)")
    t = time.perf_counter()
    for i in range(args.n):
        model.canonical_view(imgs[i], 0.3, cam)
    print(f"canonical_view: {(time.perf_counter() - t) / args.n * 1e3:.2f} ms/image ({cam.width} px)")


def reeval(args) -> None:
    import torch

    from savla_cli.canon.scorer import load
    from savla_cli.infra.store import Store
    from stages.fit_canon import SimViews, accuracy_report

    torch.set_num_threads(args.threads)
    store = Store(args.data_dir)

    class Cached:  # one render per (layout, angle) for all artifacts and M
        def __init__(self, v):
            self.v, self.c = v, {}

        def eval_camera(self):
            return self.v.eval_camera()

        def render(self, layout, t):
            if (layout, t) not in self.c:
                self.c[layout, t] = self.v.render(layout, t)
            return self.c[layout, t]

    arts = [store.resolve(r, kind="canon", flag="--canon") for r in args.canon]
    p = arts[0].params
    views = Cached(SimViews(*p["eval_task"], 128))
    for art in arts:
        for M in (int(m) for m in args.M.split(",")):
            model, _ = load(art.path)
            model.config.M = M
            n_cal = args.n_cal or p["n_cal"]
            rep = accuracy_report(
                model, views, n_cal=n_cal, n_eval=p["n_eval"], seed=p["seed"] + 1, passes=(1, 2), cal_deg=args.cal_deg
            )
            for n, r in rep["passes"].items():
                s = r["summary"]
                print(
                    f"{art.id[:12]} M={M} n_cal={n_cal} cal_deg={args.cal_deg:g} passes={n}: gain {r['gain']:.3f}; mean|max abs error after gain (deg) "
                    f"-30..30 {s['pm30']['cal']['mean_abs_deg']:.2f}|{s['pm30']['cal']['max_abs_deg']:.2f}, -45..45 "
                    f"{s['pm45']['cal']['mean_abs_deg']:.2f}, circle {s['circle']['cal']['mean_abs_deg']:.2f}; "
                    f"before gain -30..30 {s['pm30']['raw']['mean_abs_deg']:.2f}",
                    flush=True,
                )


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_task":
        s, t, e, n, k, out = sys.argv[2:]
        return render_task(s, int(t), int(e), int(n), int(k), Path(out))
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", default=os.environ.get("SAVLA_DATA"))
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("frames")
    f.add_argument("--suite", default="libero_object")
    f.add_argument("--tasks", default="0-4")
    f.add_argument("--episodes", type=int, default=12)
    f.add_argument("--steps", type=int, default=60)
    f.add_argument("--every", type=int, default=3)
    f.add_argument("--name", default="canon-frames")
    s = sub.add_parser("speed")
    s.add_argument("--canon", default=None)
    s.add_argument("--n", type=int, default=32)
    s.add_argument("--threads", type=int, default=1)
    r = sub.add_parser("reeval")
    r.add_argument("--canon", nargs="+", required=True)
    r.add_argument("--M", default="8,16")
    r.add_argument("--threads", type=int, default=2)
    r.add_argument("--n-cal", type=int, default=0, help="calibration frames (default: the artifact's)")
    r.add_argument("--cal-deg", type=float, default=30.0, help="calibration angles ~ U(-D, D) degrees")
    args = p.parse_args()
    {"frames": frames, "speed": speed, "reeval": reeval}[args.cmd](args)


if __name__ == "__main__":
    main()
