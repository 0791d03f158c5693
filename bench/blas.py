"""What the pinned BLAS kernels cost: one scripted-expert episode on a demo layout, timed whole.

savla pins numpy's OpenBLAS to its AVX2 kernels (savla_cli/infra/blas.py). Time an episode under the
pin against the CPU's own choice, side by side (an empty OPENBLAS_CORETYPE: OpenBLAS chooses):

    farm-bench -n 5 --timeout 600 --vs "env OPENBLAS_CORETYPE= python bench/blas.py" \\
        -- python bench/blas.py

It prints the kernels in use, the episode's steps, success and seconds, and a hash of its actions
(equal hashes: the two kernel sets gave the same episode).
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import hashlib
import time


def main() -> None:
    from savla_cli.infra import blas
    from savla_cli.sim import make_env
    from savla_cli.sim.expert import ScriptedExpert
    from stages.collect import demo_layout, episode_seed

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="libero_object", help="LIBERO suite (default libero_object)")
    ap.add_argument("--task", type=int, default=0, help="task index in the suite (default 0)")
    ap.add_argument("--attempt", type=int, default=0, help="collect's attempt index at seed 0 (default 0)")
    args = ap.parse_args()
    env = make_env(args.suite, args.task, render=False, hard_reset=True)
    try:
        seed = episode_seed(0, args.task, args.attempt)
        demo_layout(env, seed)
        t0 = time.perf_counter()
        ep = ScriptedExpert().rollout(env, seed=seed)
        seconds = time.perf_counter() - t0
    finally:
        env.close()
    sha = hashlib.sha256(ep.actions.tobytes()).hexdigest()[:12]
    print(f"kernels {blas.core()}  steps {ep.steps}  success {ep.success}  {seconds:.2f} s  actions {sha}")


if __name__ == "__main__":
    main()
