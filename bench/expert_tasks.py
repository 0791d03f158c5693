"""The scripted expert on `collect`'s demo layouts of one task, states only (no renderer): per
attempt its success, steps, the stage that failed and why, and the stage trace of failures.

    python bench/expert_tasks.py libero_10 3 0,1,2        # attempts 0-2 (seed 0), as collect draws them
    python bench/expert_tasks.py libero_goal 7 0-9 -v     # every attempt's trace
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import json
import time


def main() -> None:
    from savla_cli.sim import make_env
    from savla_cli.sim.expert import ScriptedExpert, plan
    from savla_cli.infra.specs import parse_indices
    from stages.collect import demo_layout, episode_seed

    ap = argparse.ArgumentParser()
    ap.add_argument("suite")
    ap.add_argument("task", type=int)
    ap.add_argument("attempts", nargs="?", default="0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    env = make_env(args.suite, args.task, render=False, hard_reset=True)  # the layouts collect uses
    attempts = parse_indices(args.attempts, "attempts")
    ok = 0
    for i, a in enumerate(attempts):
        s = episode_seed(args.seed, args.task, a)
        t0 = time.time()
        try:
            demo_layout(env, s)
        except RuntimeError as e:
            print(f"attempt {a}: no layout ({e})", flush=True)
            continue
        if i == 0:
            print("plan", [(st.atom, st.skill) for st in plan(env)], flush=True)
        ep = ScriptedExpert().rollout(env, seed=s)
        ok += ep.success
        print(
            f"attempt {a}: success={ep.success} steps={ep.steps} reason={ep.reason} {time.time() - t0:.1f}s", flush=True
        )
        if args.verbose or not ep.success:
            print("   ", json.dumps(ep.info, default=str)[:1500], flush=True)
    env.close()
    print(f"TOTAL {args.suite} {args.task}: {ok}/{len(attempts)}")


if __name__ == "__main__":
    main()
