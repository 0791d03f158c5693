"""Benchmark both action heads side by side on this CPU: training step (forward + backward of the
flow-matching loss, batch 16), sampling latency of one chunk (K = 4, batch 1 and 16), and FLOPs
counted by torch's FlopCounterMode (matmuls and attention; elementwise ops are not counted, so
time / FLOPs exposes waste in the equivariant operations). No optimizer step is timed.

    python bench/heads.py            # paper config (cond_dim 2048) and the small CPU config
    python bench/heads.py --quick    # small config only, fewer repeats
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import ctypes
import time

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

from savla_cli.models import SMALL_CPU, GrootHead, HeadConfig, SavlaHead, param_count

# Condition tokens per sample. Paper config: 2 cameras x 64 visual tokens + 32 language tokens
# (GR00T N1.5's Eagle backbone gives 64 tokens per image); small config: a quarter of that.
N_TOKENS = {"paper": 160, "small": 40}
REPEATS = {"paper": 3, "small": 10}


def keep_freed_memory() -> bool:
    """Ask glibc to keep freed large blocks instead of unmapping them (M_MMAP_THRESHOLD and
    M_TRIM_THRESHOLD to 1 GiB), as jemalloc/tcmalloc do in tuned CPU training. Otherwise every
    fresh large tensor page-faults, and on this VM that alone cost up to ~1 s of a 5 s step,
    unevenly between the heads. Returns False where glibc's mallopt is unavailable."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(-3, 1 << 30)) and bool(libc.mallopt(-1, 1 << 30))
    except (OSError, AttributeError):
        return False


def inputs(cfg: HeadConfig, batch: int, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)
    conds = (
        r(batch, 4, 3),
        r(batch, 2),
        r(batch, n, cfg.cond_dim),
        r(batch, n, 3),
        torch.ones(batch, n, dtype=torch.bool),
    )  # s_vec, s_sca, c_sca, c_vec, c_mask
    action = (r(batch, cfg.horizon, 2, 3), r(batch, cfg.horizon, 1))  # a_vec, a_sca
    return action, conds


def timed(fns: dict, repeats: int) -> dict:
    """Fastest wall time in ms of each callable after one warm-up call each (the minimum, as
    timeit advises: on a shared CPU other processes only ever add time). The callables are
    interleaved in every repeat, so a load change hits both heads alike."""
    times = {k: [] for k in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: 1e3 * min(v) for k, v in times.items()}


def _cpu_sdpa(q, k, v, *args, out_shape=None, **kwargs):
    return sdpa_flop_count(q, k, v)


def _cpu_sdpa_backward(grad_out, q, k, v, *args, out_shape=None, **kwargs):
    return sdpa_backward_flop_count(grad_out, q, k, v)


# torch counts the CUDA attention kernels but not the CPU flash kernel: count it the same way.
CPU_ATTENTION = {
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_sdpa_backward,
}


def flops(fn) -> float:
    with FlopCounterMode(display=False, custom_mapping=CPU_ATTENTION) as counter:
        fn()
    return counter.get_total_flops()


def bench_pair(cfg: HeadConfig, n: int, repeats: int) -> dict:
    """Rows for both heads: params, train step (batch 16), sample latency (batch 1, 16), FLOPs."""
    (a_vec, a_sca), conds = inputs(cfg, 16, n)
    conds1 = tuple(x[:1] for x in conds)
    heads = {}
    for label, cls in (("savla", SavlaHead), ("groot", GrootHead)):
        torch.manual_seed(0)
        heads[label] = cls(cfg)

    def step(head):
        head.zero_grad(set_to_none=True)
        head.loss(a_vec, a_sca, *conds, generator=torch.Generator().manual_seed(0)).backward()

    def sample(head, c):
        head.sample(*c, generator=torch.Generator().manual_seed(0), steps=4)

    work = {"step": step, "sample1": lambda h: sample(h, conds1), "sample16": lambda h: sample(h, conds)}
    rows = {label: dict(params=param_count(type(h), cfg)) for label, h in heads.items()}
    for what, fn in work.items():
        for h in heads.values():
            h.train(what == "step")  # dropout on in training only, as in use
        t = timed({label: (lambda h=h: fn(h)) for label, h in heads.items()}, repeats)
        for label, h in heads.items():
            rows[label][f"{what}_ms"] = t[label]
            if what != "sample1":
                rows[label][f"{what}_flops"] = flops(lambda: fn(h))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the small config only")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1: stable on a shared 2-core CPU)")
    ap.add_argument(
        "--default-malloc", action="store_true", help="leave glibc's allocator as it is (see keep_freed_memory)"
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repeats per measurement (default: 3 at the paper config, 10 small)",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    kept = not args.default_malloc and keep_freed_memory()
    malloc = "malloc keeps freed memory" if kept else "default malloc"
    configs = [("small", SMALL_CPU)] if args.quick else [("paper", HeadConfig()), ("small", SMALL_CPU)]
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), {malloc}, best of repeats; "
        f"train step = loss forward + backward at batch 16, sample = K = 4 Euler steps"
    )
    head = (
        f"{'config':<6} {'head':<6} {'params':>8} {'step ms':>9} {'step GF':>8} {'GF/s':>6} "
        f"{'smp1 ms':>8} {'smp16 ms':>9} {'smp16 GF':>9}"
    )
    print(head + "\n" + "-" * len(head))
    for name, cfg in configs:
        rows = bench_pair(cfg, N_TOKENS[name], args.repeats or REPEATS[name])
        for label, r in rows.items():
            print(
                f"{name:<6} {label:<6} {r['params'] / 1e6:>7.2f}M {r['step_ms']:>9.1f} "
                f"{r['step_flops'] / 1e9:>8.2f} {r['step_flops'] / r['step_ms'] / 1e6:>6.1f} "
                f"{r['sample1_ms']:>8.1f} {r['sample16_ms']:>9.1f} {r['sample16_flops'] / 1e9:>9.2f}",
                flush=True,
            )
        s, g = rows["savla"], rows["groot"]
        t_ratio, f_ratio = s["step_ms"] / g["step_ms"], s["step_flops"] / g["step_flops"]
        print(
            f"{name:<6} SAVLA/GR00T step time {t_ratio:.3f} vs FLOP ratio {f_ratio:.3f}: "
            f"{100 * (t_ratio / f_ratio - 1):+.1f} % (goal: within 15 %)"
        )


if __name__ == "__main__":
    main()
