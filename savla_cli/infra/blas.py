"""One BLAS kernel set on every x86-64 machine, so that the same command gives the same numbers.

numpy's OpenBLAS picks its kernels at load time by CPU (SkylakeX on an AVX-512 machine; on an
AMD AVX2 one "Zen", which runs Haswell's), and the two sum in another order: the last bits of a
matrix product differ. The simulator's controller and the scripted expert multiply small matrices every step, and contacts
amplify a last-bit difference into another trajectory within a few steps, so `collect` gave other
demos on another CPU from the same seed and code (docs/facts.md, "Reproduction across machines").
With the kernels pinned to Haswell's (AVX2 and FMA: most x86-64 CPUs since 2013, not every
low-end one), an AVX-512 machine reproduces an AVX2 machine's rollouts bit for bit.

`pin()` runs when the package is imported, before numpy is: OpenBLAS reads `OPENBLAS_CORETYPE`
once, as it loads. A value the user set is kept (an empty one: OpenBLAS's own choice by CPU). If
numpy was imported first (a notebook that imports numpy, then savla), the pin cannot act and a
warning says so; `core()` says which kernels run, and every manifest records it
(`provenance.host`). Only Linux is pinned; numpy's own SIMD dispatch (its ufunc loops) is not,
and changed nothing measured (docs/facts.md, "Reproduction across machines").
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
import warnings
from pathlib import Path

PINNED = "Haswell"  # OpenBLAS's name for its AVX2 + FMA kernels
_CORENAME = (  # the symbol by the OpenBLAS build: numpy >= 2 bundles scipy-openblas (64-bit ints)
    "scipy_openblas_get_corename64_",
    "scipy_openblas_get_corename",
    "openblas_get_corename64_",
    "openblas_get_corename",
)


def cpuinfo(field: str) -> str | None:
    """The first `field : value` of /proc/cpuinfo ("model name", "flags"); None where there is none."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(field):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return None


def pinnable() -> bool:
    """True on Linux x86-64 with AVX2 and FMA: where OpenBLAS's Haswell kernels run."""
    if sys.platform != "linux" or platform.machine() not in ("x86_64", "AMD64"):
        return False
    return {"avx2", "fma"} <= set((cpuinfo("flags") or "").split())


PINNED_HERE = False  # True once pin() set the variable in this process (not the user)


def pin() -> None:
    """Set `OPENBLAS_CORETYPE` to `PINNED` unless set already, numpy is loaded (a warning) or the
    CPU cannot run those kernels."""
    global PINNED_HERE
    if "OPENBLAS_CORETYPE" not in os.environ and pinnable():
        if "numpy" in sys.modules:
            warnings.warn(
                "savla: numpy was imported before savla_cli, so its BLAS kernels are the CPU's own, not "
                f"{PINNED}'s: rollouts may differ from other machines' (import savla_cli first)",
                stacklevel=3,
            )
        else:
            os.environ["OPENBLAS_CORETYPE"] = PINNED
            PINNED_HERE = True


def core() -> str | None:
    """The kernel set numpy's OpenBLAS runs ("Haswell", "SkylakeX", ...); None where numpy's wheel
    bundles no OpenBLAS under `numpy.libs` (macOS and Windows wheels, distro or conda numpy) or
    the library does not say."""
    import numpy as np

    libs = Path(np.__file__).resolve().parent.parent / "numpy.libs"
    for path in sorted(libs.glob("lib*openblas*.so*")):
        try:  # only the copy numpy loaded: RTLD_NOLOAD never loads (and initialises) another
            lib = ctypes.CDLL(str(path), mode=os.RTLD_NOLOAD | os.RTLD_LOCAL)
        except OSError:
            continue
        for name in _CORENAME:
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                value = fn()
                return value.decode().strip() if value else None
    return None
