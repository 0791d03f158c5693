"""Does `torch.compile` (inductor's CPU code generation, which fuses pointwise operations and
copies) speed up a head's training step? Both heads at the long run's sizes (bench/step_profile.py's
`configs`: `--preset cpu-fair` at cond_dim 384, 104 condition tokens, batch 16), one thread.

For each head, eager and compiled are timed side by side in this one process: the same initial
weights and batches, the whole step as fit-head runs it (zero_grad, the flow-matching loss with its
noise drawn eagerly, backward, AdamW). It prints the compile time (the first steps), the best step
time of each, their ratio, and how far the compiled losses drift from the eager ones.

    python bench/compile_step.py --repeats 20 --json docs/bench/compile_step.json
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `python bench/...` from anywhere: bench.* imports

from bench.step_profile import configs, inputs
from savla_cli.models import GrootHead, SavlaHead
from savla_cli.models.flow import flow_matching_loss


def run_head(label: str, cfg, compiled: bool, repeats: int) -> dict:
    torch.manual_seed(0)
    head = (SavlaHead if label == "savla" else GrootHead)(cfg)
    head.train()
    fwd = torch.compile(head, dynamic=False) if compiled else head
    opt = torch.optim.AdamW(head.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-5)
    (a_vec, a_sca), conds = inputs(cfg)
    losses = []

    def step(i: int) -> None:
        opt.zero_grad(set_to_none=True)
        loss = flow_matching_loss(fwd, a_vec, a_sca, *conds, generator=torch.Generator().manual_seed(i))
        loss.backward()
        opt.step()
        losses.append(float(loss))

    t0 = time.perf_counter()
    for i in range(2):  # warm-up; compilation happens here
        step(i)
    warm = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        step(2 + i)
        times.append(time.perf_counter() - t)
    return {
        "warmup_s": warm,
        "step_ms": 1e3 * min(times),
        "median_ms": 1e3 * sorted(times)[len(times) // 2],
        "losses": losses,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--repeats", type=int, default=10, help="timed steps per head and mode (default 10; the best counts)"
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here (default: print only)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = {}
    for label, cfg in configs().items():
        eager = run_head(label, cfg, False, args.repeats)
        comp = run_head(label, cfg, True, args.repeats)
        drift = max(abs(a - b) / max(abs(a), 1e-12) for a, b in zip(eager["losses"], comp["losses"]))
        rows[label] = {
            "eager_step_ms": eager["step_ms"],
            "compiled_step_ms": comp["step_ms"],
            "eager_median_ms": eager["median_ms"],
            "compiled_median_ms": comp["median_ms"],
            "speedup": eager["step_ms"] / comp["step_ms"],
            "compile_warmup_s": comp["warmup_s"],
            "eager_warmup_s": eager["warmup_s"],
            "max_relative_loss_drift": drift,
        }
        r = rows[label]
        print(
            f"{label}: eager {r['eager_step_ms']:.1f} ms, compiled {r['compiled_step_ms']:.1f} ms a step "
            f"(best of {args.repeats}; medians {r['eager_median_ms']:.1f} / {r['compiled_median_ms']:.1f}): "
            f"{r['speedup']:.2f}x; compiling took {r['compile_warmup_s']:.0f} s; losses agree to "
            f"{r['max_relative_loss_drift']:.1e} (relative)",
            flush=True,
        )
    if args.json:
        out = {"machine": {"platform": platform.platform(), "torch": torch.__version__}, "threads": 1, "heads": rows}
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
