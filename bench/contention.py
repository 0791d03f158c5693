"""Each stage's throughput ALONE and BESIDE ONE BUSY single-thread process, at 1 and 2 threads.

Why: a torch process with one thread per core collapses on a shared CPU (savla_cli/infra/threads.py:
10-20x slower at 2 threads beside one busy process on 2 cores, ~2x at 1 thread), and the stages'
thread defaults are chosen from that. This bench measures it per workload. Each measurement runs
in its own subprocess, with OMP_NUM_THREADS, MKL_NUM_THREADS and LP_NUM_THREADS set before torch
or llvmpipe start, and the stages' own `set_threads` (torch and OpenCV); the busy neighbour is
`python -c "while True: pass"`. Workloads (setup and warm-up untimed):

  head-savla, head-groot  fit-head's training step (loss forward and backward, AdamW step), all at
             the thread count (fit-head itself runs its CPU loop on one), --preset
             cpu-fair sizes (the baseline budget-matched on the trunk), cond_dim 384, 104
             condition tokens (the default backbone at 84 px: 2 x 36 patches + 32 word pieces),
             batch 16; no batch assembly                                        unit: steps
  head-savla-toggle  the SAVLA step as fit-head ran it before: forward and backward on one thread
             (`one_thread`, which sets the count back and forth every step), AdamW at the count
                                                                                unit: steps
  canon      fit-canon's scorer training step (savla_cli.canon.scorer.train, batch 32, 48 px
             candidates from 128 px frames)                                     unit: steps
  backbone   cache-features' backbone forward: the default backbone (DINOv2 ViT-S/14 layer 8 +
             MiniLM, offline; weights converted once into --data-dir) at 84 px, batch 16
                                                                                unit: frames
  render     a two-camera (agentview + wrist) 128 px render of a LIBERO scene (libero_spatial
             task 0); threads = LP_NUM_THREADS (llvmpipe)                       unit: renders

    python bench/contention.py --out bench/results/contention.json   # all, 10 s per measurement
    python bench/contention.py --quick --only head-savla,render       # 3 s each, one warm-up unit

Run it on an otherwise idle machine: other load skews both columns (it warns when the load
average says the machine is busy).
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

N_TOKENS = 2 * 36 + 32  # default backbone at 84 px: 6 x 6 patches per camera + 32 word pieces
BATCH = 16  # fit-head's and cache-features' batch (paper)
INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"
WORKLOADS = {
    "head-savla": "steps",
    "head-groot": "steps",
    "head-savla-toggle": "steps",
    "canon": "steps",
    "backbone": "frames",
    "render": "renders",
}


# ---------------------------------------------------------------------------------- workloads (child side)


def head_step(kind: str, toggle: bool = False):
    """fit-head's step (savla_cli.train.loop.train) on one seeded batch of random inputs."""
    import torch

    from bench.heads import inputs
    from savla_cli.cli.head import PRESETS
    from savla_cli.models import HEADS
    from savla_cli.infra.threads import one_thread
    from stages.fit_head import TrainConfig, head_config

    sizes = dict(PRESETS["cpu-fair"])
    scope = sizes.pop("match_scope")
    cfg = head_config(384, sizes, match_budget=scope)
    tc = TrainConfig()
    (a_vec, a_sca), conds = inputs(cfg, BATCH, N_TOKENS)
    torch.manual_seed(0)
    head = HEADS[kind](cfg).train()
    opt = torch.optim.AdamW(head.parameters(), lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay)
    k = [0]

    def unit() -> int:
        k[0] += 1
        gen = torch.Generator().manual_seed(k[0])
        with one_thread() if toggle else contextlib.nullcontext():
            loss = head.loss(a_vec, a_sca, *conds, generator=gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
        opt.step()
        return 1

    return unit


def canon_step():
    """One step of the canonicalizer's scorer training (`train` with steps=1, continuing)."""
    from savla_cli.canon.homography import PlaneCamera
    from savla_cli.canon.scorer import CanonConfig, Canonicalizer, prepare, train

    K = np.array([[154.51, 0, 63.5], [0, 154.51, 63.5], [0, 0, 1]])  # LIBERO's agentview at 128 px
    R = np.array([[0, 0.5288, -0.8488], [1, 0, 0], [0, -0.8488, -0.5288]])
    cam = PlaneCamera(K, R, np.array([0.8966, 0, 0.65]), 0.0, np.zeros(3), 128, 128)
    config = CanonConfig(steps=1)
    frames = prepare(np.random.default_rng(0).integers(0, 255, (64, 128, 128, 3), dtype=np.uint8), config.image_size)
    owner = np.zeros(len(frames), dtype=int)
    model = Canonicalizer(config)
    k = [0]

    def unit() -> int:
        k[0] += 1
        train(model, frames, [cam], owner, seed=k[0], reinit=False)
        return 1

    return unit


def backbone_forward(data_dir: str):
    """cache-features' `bb.encode` of a batch of 16 frame pairs (the instruction's tokens cached)."""
    from savla_cli.backbones import get_backbone
    from savla_cli.infra.store import Store

    bb = get_backbone("default", store=Store(data_dir), image_size=84)
    rng = np.random.default_rng(0)
    tp, wr = (rng.integers(0, 255, (BATCH, 128, 128, 3), dtype=np.uint8) for _ in range(2))

    def unit() -> int:
        bb.encode(tp, wr, INSTRUCTION)
        return BATCH

    return unit


def render_pair():
    """Both cameras of a LIBERO scene at 128 px, through the env's own renderer."""
    from savla_cli.sim import make_env
    from savla_cli.sim.env import CAMERAS

    env = make_env("libero_spatial", 0, image_size=128, render=True)

    def unit() -> int:
        for c in CAMERAS:
            env.render(c)
        return 1

    return unit


def child(workload: str, threads: int, seconds: float, quick: bool, data_dir: str) -> dict:
    from savla_cli.infra.threads import set_threads

    set_threads(threads)
    make = {
        "head-savla": lambda: head_step("savla"),
        "head-groot": lambda: head_step("groot"),
        "head-savla-toggle": lambda: head_step("savla", toggle=True),
        "canon": canon_step,
        "backbone": lambda: backbone_forward(data_dir),
        "render": render_pair,
    }[workload]
    unit = make()
    t_warm = time.perf_counter() + (0.0 if quick else 1.0)  # warm-up: one unit, or at least 1 s
    while True:
        unit()
        if time.perf_counter() >= t_warm:
            break
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        n += unit()
        wall = time.perf_counter() - t0
        if wall >= seconds:
            break
    cpu = time.process_time() - c0
    return {
        "units": n,
        "seconds": round(wall, 4),
        "per_s": n / wall,
        "cpu_per_wall": cpu / wall,
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
    }


# ---------------------------------------------------------------------------------- the bench (parent side)


def measure(workload: str, threads: int, busy: bool, args) -> dict:
    env = dict(
        os.environ,
        OMP_NUM_THREADS=str(threads),
        MKL_NUM_THREADS=str(threads),
        LP_NUM_THREADS=str(threads),
        PYTHONPATH=str(ROOT),
    )
    env.setdefault("HF_HUB_OFFLINE", "1")
    cmd = [
        sys.executable,
        __file__,
        "_child",
        workload,
        str(threads),
        str(args.seconds),
        str(int(args.quick)),
        str(args.data_dir),
    ]
    neighbour = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        if neighbour is not None:
            time.sleep(0.5)  # running before the child starts
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300 + 3 * args.seconds)
    finally:
        if neighbour is not None:
            neighbour.kill()
            neighbour.wait()
    lines = [x for x in p.stdout.splitlines() if x.startswith("{")]
    if p.returncode != 0 or not lines:
        tail = " | ".join((p.stderr or p.stdout).strip().splitlines()[-3:])
        return {"error": f"exit {p.returncode}: {tail}"}
    return json.loads(lines[-1])


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_child":
        workload, threads, seconds, quick, data_dir = sys.argv[2:]
        print(json.dumps(child(workload, int(threads), float(seconds), quick == "1", data_dir)))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--seconds", type=float, default=None, help="timed seconds per measurement (default 10; 3 with --quick)"
    )
    ap.add_argument("--only", default=",".join(WORKLOADS), help=f"comma list of workloads: {', '.join(WORKLOADS)}")
    ap.add_argument("--threads", default="1,2", help="thread counts to measure (default 1,2)")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="3 s per measurement and a warm-up of one unit (a check that the bench works, not numbers to report)",
    )
    ap.add_argument(
        "--data-dir",
        type=Path,
        default=Path(os.environ.get("SAVLA_DATA", "data")),
        help="store holding (or receiving, once) the default backbone's converted weights "
        "(default: $SAVLA_DATA or ./data, as savla)",
    )
    ap.add_argument("--out", type=Path, default=None, help="also write the results as JSON here")
    args = ap.parse_args()
    args.seconds = args.seconds or (3.0 if args.quick else 10.0)
    workloads = [w.strip() for w in args.only.split(",") if w.strip()]
    bad = [w for w in workloads if w not in WORKLOADS]
    if bad or not workloads:
        ap.error(f"--only: unknown workload(s) {bad}; choose from {', '.join(WORKLOADS)}")
    thread_counts = [int(x) for x in args.threads.split(",")]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    cpus = os.cpu_count() or 1
    print(
        f"{cpus} CPUs, load average {load if load is None else round(load, 2)}, {args.seconds:g} s per "
        f"measurement{', quick' if args.quick else ''}",
        flush=True,
    )
    if load is not None and load > 0.5:
        print(f"warning: the load average is {load:.2f}: other work is running and skews every number", flush=True)
    if "backbone" in workloads:  # convert the weights once, here, rather than inside a timed child
        from savla_cli.backbones.dinov2 import ensure_weights
        from savla_cli.infra.store import Store

        ensure_weights(Store(args.data_dir))
    header = f"{'workload':<11} {'unit':<8} {'threads':>7} {'alone /s':>10} {'busy /s':>10} {'busy/alone':>10}"
    print(header + "\n" + "-" * len(header), flush=True)
    rows = []
    for w in workloads:
        for n in thread_counts:
            alone, busy = measure(w, n, False, args), measure(w, n, True, args)
            ratio = busy["per_s"] / alone["per_s"] if "per_s" in alone and "per_s" in busy else None
            rows.append(
                {
                    "workload": w,
                    "unit": WORKLOADS[w],
                    "threads": n,
                    "alone": alone,
                    "busy": busy,
                    "busy_over_alone": ratio,
                }
            )
            cell = lambda m: f"{m['per_s']:>10.2f}" if "per_s" in m else f"{'error':>10}"  # noqa: E731
            print(
                f"{w:<11} {WORKLOADS[w]:<8} {n:>7} {cell(alone)} {cell(busy)} "
                f"{'-' if ratio is None else f'{ratio:.3f}':>10}",
                flush=True,
            )
            for m in (alone, busy):
                if "error" in m:
                    print(f"  {w} at {n} thread(s): {m['error']}", flush=True)
    if args.out:
        import torch

        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps(
                {
                    "cpus": cpus,
                    "load_average_at_start": load,
                    "seconds": args.seconds,
                    "quick": args.quick,
                    "torch": torch.__version__,
                    "results": rows,
                },
                indent=2,
            )
            + "\n"
        )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
