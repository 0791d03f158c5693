"""Measure the scripted expert per task on demo layouts (success per attempt, seconds per episode).

python bench/collect.py --attempts 4 libero_object:0-9 libero_spatial:0-9 libero_goal:1,2,4,6,8,9
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import json
import time

import numpy as np


def main() -> None:
    from savla_cli.sim import make_env
    from savla_cli.sim.expert import ScriptedExpert
    from savla_cli.infra.specs import parse_indices
    from stages.collect import demo_layout, episode_seed

    ap = argparse.ArgumentParser()
    ap.add_argument("specs", nargs="+", help="suite:tasks")
    ap.add_argument("--attempts", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    expert = ScriptedExpert()
    rows = []
    for spec in args.specs:
        suite, tasks = spec.split(":")
        for t in parse_indices(tasks):
            env = make_env(suite, t, render=False, hard_reset=True)  # the layouts collect uses
            ok, secs, outcomes = 0, [], {}
            for a in range(args.attempts):
                s = episode_seed(args.seed, t, a)
                t0 = time.time()
                try:
                    demo_layout(env, s)
                    ep = expert.rollout(env, seed=s)
                    reason, success = ep.reason, ep.success
                except RuntimeError:
                    reason, success = "no layout", False
                secs.append(time.time() - t0)
                ok += success
                outcomes[reason] = outcomes.get(reason, 0) + 1
            env.close()
            row = {
                "suite": suite,
                "task": t,
                "successes": ok,
                "attempts": args.attempts,
                "sec_per_episode": round(float(np.mean(secs)), 2),
                "outcomes": outcomes,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
