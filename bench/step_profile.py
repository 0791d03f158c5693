"""Where a training step's time goes, for both heads at the long run's sizes (`--preset cpu-fair`
at the default backbone's width, cond_dim 384, 104 condition tokens, batch 16), on one thread.

For each head: the whole step as fit-head runs it (zero_grad, flow-matching loss, backward,
AdamW step), its FLOPs (torch's FlopCounterMode: matmuls and attention, the arithmetic that
matters), and a torch.profiler breakdown of the step's self CPU time into
  gemm         matrix products and attention kernels (aten::mm, addmm, bmm, the CPU flash kernel)
  elementwise  pointwise arithmetic and activations (add, mul, gelu, silu, ...)
  reduction    sums, means, norms (LayerNorm and its backward, the vector norms)
  memory       copies, layout changes, cat/stack, fills, allocation (copy_, clone, cat, zeros ...)
  optimizer    AdamW's foreach kernels
  other        everything else (autograd bookkeeping, indexing, ...)
The figures: `arithmetic fraction` = the step's FLOPs at the one-thread 1024^3 matmul rate over the
step's wall time (the issue's measure: 1.0 would be a step that is all large matmuls), and the
rate reached inside the gemm kernels themselves (how much of the gap is small matrices, how much
is time outside them).

    python bench/step_profile.py                 # both heads, prints a table, writes --json
    python bench/step_profile.py --repeats 5 --json docs/bench/step_profile.json
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import json
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `python bench/...` from anywhere: bench.* imports

from bench.heads import flops, keep_freed_memory
from savla_cli.models import GrootHead, HeadConfig, SavlaHead, budget_matched, param_count

# the long run's sizes: cli/head.py's "cpu-fair" preset, the default backbone (DINOv2-S, 384 wide,
# 2 x 36 patch tokens at 84 px plus language and register tokens: 104 in the features)
CPU = {
    "depth": 4,
    "c0": 128,
    "c1": 128,
    "heads": 4,
    "ffn_mult": 2.0,
    "groot_heads": 4,
    "groot_head_dim": 16,
    "groot_mlp_hidden": 256,
}
COND_DIM, N_TOKENS, BATCH = 384, 104, 16

CATEGORIES = {
    "gemm": (
        "aten::mm",
        "aten::addmm",
        "aten::bmm",
        "aten::baddbmm",
        "aten::_scaled_dot_product_flash",
        "aten::linear",
        "aten::matmul",
        "aten::addbmm",
        "mkldnn",
    ),
    "optimizer": ("aten::_foreach", "Optimizer", "adamw"),
    "reduction": (
        "aten::sum",
        "aten::mean",
        "aten::norm",
        "aten::native_layer_norm",
        "aten::linalg_vector_norm",
        "aten::var",
        "aten::std",
        "aten::amax",
        "aten::_softmax",
        "aten::softmax",
        "aten::logsumexp",
    ),
    "memory": (
        "aten::copy_",
        "aten::clone",
        "aten::cat",
        "aten::stack",
        "aten::fill_",
        "aten::zero_",
        "aten::zeros",
        "aten::empty",
        "aten::contiguous",
        "aten::_to_copy",
        "aten::to",
        "aten::new_",
        "aten::ones",
        "aten::resize_",
        "aten::index",
        "aten::scatter",
        "aten::gather",
        "aten::expand",
        "aten::repeat",
    ),
    "elementwise": (
        "aten::add",
        "aten::sub",
        "aten::mul",
        "aten::div",
        "aten::gelu",
        "aten::silu",
        "aten::sigmoid",
        "aten::tanh",
        "aten::exp",
        "aten::sqrt",
        "aten::rsqrt",
        "aten::pow",
        "aten::neg",
        "aten::where",
        "aten::relu",
        "aten::threshold",
        "aten::clamp",
        "aten::sin",
        "aten::cos",
        "aten::mse",
        "aten::addcmul",
        "aten::addcdiv",
        "aten::lerp",
        "aten::dropout",
        "aten::native_dropout",
        "aten::bernoulli",
        "aten::reciprocal",
        "aten::abs",
        "aten::sign",
        "aten::maximum",
    ),
}


def category(name: str) -> str:
    low = name.lower()
    for cat, keys in CATEGORIES.items():
        if any(name.startswith(k) or k.lower() in low for k in keys):
            return cat
    return "other"


def configs() -> dict[str, HeadConfig]:
    """SAVLA's config and the baseline's, budget-matched on the trunk, with the run's dropout 0
    (experiments/spatial.toml's groot_dropout)."""
    from dataclasses import replace

    cfg = HeadConfig(**CPU, cond_dim=COND_DIM)
    return {"savla": cfg, "groot": replace(budget_matched(cfg, "trunk"), groot_dropout=0.0)}


def inputs(cfg: HeadConfig, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)
    conds = (
        r(BATCH, 4, 3),
        r(BATCH, 2),
        r(BATCH, N_TOKENS, cfg.cond_dim),
        r(BATCH, N_TOKENS, 3),
        torch.ones(BATCH, N_TOKENS, dtype=torch.bool),
    )
    return (r(BATCH, cfg.horizon, 2, 3), r(BATCH, cfg.horizon, 1)), conds


def matmul_rate(n: int = 1024, repeats: int = 5) -> float:
    """FLOP/s of an n^3 float32 matmul on this thread (best of repeats)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n**3 / best


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def profile_head(label: str, cfg: HeadConfig, repeats: int) -> dict:
    torch.manual_seed(0)
    head = (SavlaHead if label == "savla" else GrootHead)(cfg)
    head.train()
    opt = torch.optim.AdamW(head.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-5)
    (a_vec, a_sca), conds = inputs(cfg)

    def fwd_bwd():
        head.zero_grad(set_to_none=True)
        head.loss(a_vec, a_sca, *conds, generator=torch.Generator().manual_seed(0)).backward()

    def step():
        fwd_bwd()
        opt.step()

    for _ in range(2):  # warm-up: allocator, optimizer state
        step()
    fb, op = [], []  # each repeat times its forward+backward and its optimizer step, back to back
    for _ in range(repeats):
        fb.append(_timed(fwd_bwd))
        op.append(_timed(opt.step))
    best = min(range(repeats), key=lambda i: fb[i] + op[i])  # the fastest whole step
    step_s, fb_s = fb[best] + op[best], fb[best]
    n_flops = flops(fwd_bwd)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            step()
    by_cat: dict[str, float] = defaultdict(float)
    top = []
    for e in prof.key_averages():
        us = e.self_cpu_time_total / repeats
        by_cat[category(e.key)] += us
        top.append((us, e.key, e.count // repeats))
    total_us = sum(by_cat.values())
    top.sort(reverse=True)
    return {
        "params": param_count(type(head), cfg),
        "step_ms": 1e3 * step_s,
        "fwd_bwd_ms": 1e3 * fb_s,
        "optimizer_ms": 1e3 * (step_s - fb_s),
        "flops": n_flops,
        "profiled_ms": total_us / 1e3,
        "share": {k: v / total_us for k, v in sorted(by_cat.items(), key=lambda kv: -kv[1])},
        "gemm_ms": by_cat["gemm"] / 1e3,
        "ops_per_step": sum(c for _, _, c in top),
        "top_ops": [{"op": k, "self_ms": us / 1e3, "calls": c} for us, k, c in top[:12]],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed steps per head (default 5; the minimum counts)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here (default: print only)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    kept = keep_freed_memory()
    peak = matmul_rate()
    rows = {label: profile_head(label, cfg, args.repeats) for label, cfg in configs().items()}
    print(
        f"torch {torch.__version__}, 1 thread, {'malloc keeps freed memory' if kept else 'default malloc'}; "
        f"1024^3 matmul {peak / 1e9:.1f} GFLOP/s; batch {BATCH}, {N_TOKENS} tokens, cond_dim {COND_DIM}"
    )
    for label, r in rows.items():
        r["gflops_per_s"] = r["flops"] / (r["step_ms"] / 1e3) / 1e9
        r["arithmetic_fraction"] = (r["flops"] / peak) / (r["step_ms"] / 1e3)
        r["gemm_gflops_per_s"] = r["flops"] / (r["gemm_ms"] / 1e3) / 1e9 if r["gemm_ms"] else None
        r["gemm_efficiency"] = r["gemm_gflops_per_s"] * 1e9 / peak if r["gemm_gflops_per_s"] else None
        print(
            f"\n{label}: {r['params'] / 1e6:.2f} M params, step {r['step_ms']:.1f} ms (forward+backward "
            f"{r['fwd_bwd_ms']:.1f}, AdamW {r['optimizer_ms']:.1f}), {r['flops'] / 1e9:.2f} GFLOP, "
            f"{r['gflops_per_s']:.1f} GFLOP/s = {100 * r['arithmetic_fraction']:.0f} % of the matmul rate; "
            f"inside gemm kernels {r['gemm_gflops_per_s']:.1f} GFLOP/s "
            f"({100 * r['gemm_efficiency']:.0f} %); {r['ops_per_step']} ops a step"
        )
        print("  share of profiled self time: " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in r["share"].items()))
        for t in r["top_ops"][:8]:
            print(f"    {t['op']:<44} {t['self_ms']:8.2f} ms  {t['calls']:5d} calls")
    if args.json:
        out = {
            "machine": {"platform": platform.platform(), "torch": torch.__version__},
            "matmul_1024_gflops_per_s": peak / 1e9,
            "batch": BATCH,
            "tokens": N_TOKENS,
            "cond_dim": COND_DIM,
            "heads": rows,
        }
        tmp = args.json.with_name(f".{args.json.name}.tmp")
        tmp.write_text(json.dumps(out, indent=2) + "\n")
        tmp.replace(args.json)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
