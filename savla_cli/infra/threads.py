"""Thread counts shared by every stage: the default (`default_threads`, `set_threads`), llvmpipe's
(`set_render_threads`) and a one-thread block for training loops (`one_thread`).

Why the default leaves a core free: on a shared CPU a torch process with one intra-op thread per
core collapses as soon as anything else is busy (each small op ends at a barrier where one thread
waits for the other, which waits for the core). Measured on the 2-core machine with
`bench/contention.py` (throughput beside one busy single-thread process / alone):

    workload                      1 thread   2 threads   2 threads alone vs 1 alone
    fit-head step, SAVLA            ~1.0       0.39        0.62x
    fit-head step, baseline         0.78       0.53        1.22x
    fit-canon scorer step           0.96       0.63        1.33x
    backbone forward (84 px)        0.97       0.38        1.32x
    two-camera render (llvmpipe)    0.79       1.05        0.95x

A second thread gains at most 1.33x alone and loses up to 2.6x when a neighbour appears, which
the start-up load cannot foresee (the plan's second job, a test run). So a stage takes the cores
other work leaves free, as the 1-minute load average showed when this process started, less one
kept free for whatever comes next: 1 thread on an idle 2-core machine, 15 on an idle 16-core one.
Thread counts never enter an artifact's params: they do not change any output.
"""

from __future__ import annotations

import contextlib
import functools
import os

DEFAULT_HELP = "default: $OMP_NUM_THREADS, else the cores the load average leaves free less one (1 on 2 cores)"


@functools.cache
def start_load() -> float | None:
    """The 1-minute load average when this process first asked (cached), or None where the OS has
    none. The CLI asks at start-up, before the process has done work that the average would count."""
    try:
        return os.getloadavg()[0]
    except (OSError, AttributeError):
        return None


def default_threads(cap: int | None = None) -> int:
    """Threads for this process when no --threads is given (callers pass an explicit flag first):
    $OMP_NUM_THREADS if it is a positive integer, else the cores that other work leaves free less
    one kept in reserve, max(1, min(cap or cpus, cpus - round(load) - 1)), with cpus the machine's
    (the load average counts the whole machine) and load `start_load()`; 1 where there is no load
    average (module docstring: why one core stays free)."""
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    load = start_load()
    if load is None:
        return 1
    cpus = os.cpu_count() or 1
    return max(1, min(cap or cpus, cpus - round(load) - 1))


def set_render_threads() -> str:
    """Set LP_NUM_THREADS (llvmpipe, MuJoCo's software OpenGL under EGL here; unset it starts one
    rasterizer thread per core) to `default_threads()` unless already set; call it before the first
    render context exists (llvmpipe reads it once). Returns the value in force."""
    return os.environ.setdefault("LP_NUM_THREADS", str(default_threads()))


def set_threads(threads: int | None = None) -> int:
    """Set torch's and OpenCV's thread counts for this process to `threads` (an explicit --threads),
    else to `default_threads()`; returns the count."""
    import cv2
    import torch

    n = threads or default_threads()
    torch.set_num_threads(n)
    cv2.setNumThreads(n)
    return n


@contextlib.contextmanager
def one_thread(device: str = "cpu"):
    """Run the block on one torch thread on CPU, then restore the thread count. Training steps use
    it so that their weights are the same bits at any `torch.set_num_threads`: multi-threaded
    reductions (Linear and LayerNorm weight gradients, oneDNN convolution gradients) sum in a
    thread-count-dependent order. A no-op on CUDA and when torch already runs one thread."""
    import torch

    n = torch.get_num_threads()
    if device != "cpu" or n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)
