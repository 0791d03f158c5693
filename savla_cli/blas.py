"""One BLAS kernel set on every x86-64 machine, so that the same command gives the same numbers.

numpy's OpenBLAS picks its kernels at load time by CPU (Haswell on an AVX2 machine, SkylakeX on
an AVX-512 one), and the two sum in another order: the last bits of a matrix product differ. The
simulator's controller and the scripted expert multiply small matrices every step, and contacts
amplify a last-bit difference into another trajectory within a few steps, so `collect` gave other
demos on another CPU from the same seed and code (docs/facts.md, "Reproduction across machines").
With the kernels pinned to Haswell's (AVX2 and FMA, present on every x86-64 CPU of the last ten
years), an AVX-512 machine reproduces an AVX2 machine's rollouts bit for bit.

`pin()` runs when the package is imported, before numpy is: OpenBLAS reads `OPENBLAS_CORETYPE`
once, as it loads. A value the user set is kept. If numpy was imported first (a notebook that
imports numpy, then savla), the pin cannot act; `core()` says which kernels run, and every
manifest records it (`provenance.host`).
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
from pathlib import Path

PINNED = "Haswell"  # OpenBLAS's name for its AVX2 + FMA kernels
_CORENAME = (  # the symbol by the OpenBLAS build: numpy >= 2 bundles scipy-openblas (64-bit ints)
    "scipy_openblas_get_corename64_",
    "scipy_openblas_get_corename",
    "openblas_get_corename64_",
    "openblas_get_corename",
)


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.partition(":")[2].split())


def pinnable() -> bool:
    """True on Linux x86-64 with AVX2 and FMA: where OpenBLAS's Haswell kernels run."""
    if sys.platform != "linux" or platform.machine() not in ("x86_64", "AMD64"):
        return False
    return {"avx2", "fma"} <= _cpu_flags()


def pin() -> str | None:
    """Set `OPENBLAS_CORETYPE` to `PINNED` unless set already, numpy is loaded or the CPU cannot
    run those kernels; returns the value now in the environment (None: none)."""
    if "OPENBLAS_CORETYPE" not in os.environ and "numpy" not in sys.modules and pinnable():
        os.environ["OPENBLAS_CORETYPE"] = PINNED
    return os.environ.get("OPENBLAS_CORETYPE")


def core() -> str | None:
    """The kernel set numpy's OpenBLAS runs ("Haswell", "SkylakeX", ...); None where numpy uses
    another BLAS or the library does not say."""
    import numpy as np

    libs = Path(np.__file__).resolve().parent.parent / "numpy.libs"
    for path in sorted(libs.glob("lib*openblas*.so*")):
        try:
            lib = ctypes.CDLL(str(path))  # the copy numpy loaded: dlopen returns the same handle
        except OSError:
            continue
        for name in _CORENAME:
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                value = fn()
                return value.decode().strip() if value else None
    return None
