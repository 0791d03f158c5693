"""Thread counts shared by every stage: the default (`default_threads`, `set_threads`), llvmpipe's
(`set_render_threads`) and a one-thread block for training steps (`one_thread`).

Why the default is load-aware: on a shared CPU a torch process with one intra-op thread per core
collapses when anything else is busy. Measured on a 2-core machine beside one busy single-thread
process: 2 torch threads ran 10-20x slower (each small op ends at a barrier where one thread
waits for the other, which waits for the core), 1 thread only ~2x slower. So a stage takes only
the cores that other work leaves free, read from the 1-minute load average as this process
first saw it. Thread counts never enter an artifact's params: they do not change any output.
"""

from __future__ import annotations

import contextlib
import functools
import os

DEFAULT_HELP = "default: free cores from the load average, or $OMP_NUM_THREADS"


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
    $OMP_NUM_THREADS if it is a positive integer, else the cores that other work leaves free,
    max(1, min(cap or cpus, cpus - round(load))), with cpus the machine's (the load average counts
    the whole machine) and load `start_load()`; 1 where there is no load average."""
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    load = start_load()
    if load is None:
        return 1
    cpus = os.cpu_count() or 1
    return max(1, min(cap or cpus, cpus - round(load)))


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
