"""Check that the split expert (savla_cli/sim/skills) makes the same pick-and-place demos as the
single-file expert of another checkout: the first demo of `collect` (seed 0, attempt 0) per task,
its actions compared exactly.

    PYTHONPATH=/work/main   python bench/expert_equality.py dump libero_spatial:4 libero_object:0 --out /tmp/main.npz
    PYTHONPATH=/work/skills python bench/expert_equality.py dump libero_spatial:4 libero_object:0 --out /tmp/skills.npz
    python bench/expert_equality.py compare /tmp/main.npz /tmp/skills.npz

`dump` uses whichever code PYTHONPATH points at (ScriptedExpert, or PickPlaceExpert before the split).
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import sys

import numpy as np


def dump(specs: list[str], out: str, seed: int) -> None:
    from savla_cli.sim import make_env
    from stages.collect import demo_layout, episode_seed

    try:
        from savla_cli.sim.expert import ScriptedExpert as Expert
    except ImportError:
        from savla_cli.sim.expert import PickPlaceExpert as Expert
    arrays = {}
    for spec in specs:
        suite, task = spec.split(":")
        t = int(task)
        env = make_env(suite, t, render=False, hard_reset=True)
        try:
            s = episode_seed(seed, t, 0)
            demo_layout(env, s)
            ep = Expert().rollout(env, seed=s)
        finally:
            env.close()
        print(f"{spec}: {Expert.__name__} success={ep.success} steps={ep.steps} reason={ep.reason}", flush=True)
        arrays[f"{spec}/actions"] = ep.actions
        arrays[f"{spec}/states"] = ep.states
    np.savez(out, **arrays)


def compare(a_path: str, b_path: str) -> int:
    a, b = np.load(a_path), np.load(b_path)
    bad = 0
    for k in sorted(a.files):
        same = k in b.files and a[k].shape == b[k].shape and np.array_equal(a[k], b[k])
        print(f"{k}: {'EQUAL' if same else 'DIFFERENT'} {a[k].shape} vs {b[k].shape if k in b.files else None}")
        bad += not same
    return 1 if bad or set(a.files) != set(b.files) else 0


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("specs", nargs="+", help="suite:task")
    d.add_argument("--out", required=True)
    d.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args()
    if args.cmd == "dump":
        dump(args.specs, args.out, args.seed)
    else:
        sys.exit(compare(args.a, args.b))


if __name__ == "__main__":
    main()
