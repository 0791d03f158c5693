"""Where and in what precision a network runs: `--device` and `--dtype`, shared by every stage.

    dev = resolve_device(opts.device)              # cpu (default), cuda, cuda:N, auto
    dt = resolve_dtype(opts.dtype, dev)            # float32 (default) or bfloat16
    with autocast(dev, dt):                        # a no-op for float32
        ...

Defaults keep the CPU float32 behaviour bit for bit: no flag means cpu and float32, and every
model-layer entry point (backbones, canonicalizer, Policy) returns CPU float32 (or float64 numpy)
results whatever the device. bfloat16 runs on CPU too (slowly: few CPUs have bfloat16 units); it
is meant for GPUs. Errors are one-line `UserError`s naming the flag.
"""

from __future__ import annotations

import contextlib
import re

import torch

from savla_cli.infra.errors import UserError

DEVICES = ("cpu", "cuda", "cuda:<index>", "auto")
DEVICE_HELP = "cpu, cuda or cuda:<index>"  # savla_cli/train/config.py's wording; "auto" is accepted too
DTYPES = ("float32", "bfloat16")
DTYPE_HELP = "float32 (default) or bfloat16 (GPUs; breaks the SAVLA head's 1e-4 float32 equivariance bound)"
_TORCH_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def resolve_device(spec: str | torch.device | None, flag: str = "--device", *, default: str = "cpu") -> torch.device:
    """The torch device named by `spec`: "cpu", "cuda", "cuda:N", "auto" (cuda if torch can use
    one, else cpu); None means `default` ("cpu"; savla_cli/train/config.py's resolver treated None as
    "auto": pass default="auto" for that). An unknown name or a CUDA device this machine lacks
    raises a one-line UserError naming `flag`."""
    if isinstance(spec, torch.device):
        spec = str(spec)
    if spec is None:
        spec = default
    s = str(spec).strip().lower()
    if s == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if s == "cpu":
        return torch.device("cpu")
    m = re.fullmatch(r"cuda(?::(\d+))?", s)
    if not m:
        raise UserError(f"{flag}: '{spec}' must be {DEVICE_HELP} (or auto: cuda if available, else cpu)")
    if not torch.cuda.is_available():
        raise UserError(f"{flag} {spec}: this machine has no CUDA device that torch can use; use {flag} cpu")
    n = torch.cuda.device_count()
    if m.group(1) is not None and int(m.group(1)) >= n:
        raise UserError(f"{flag} {spec}: only {n} CUDA device(s) here (cuda:0 to cuda:{n - 1})")
    return torch.device(s)


def resolve_dtype(
    spec: str | torch.dtype | None, device: torch.device | str | None = None, flag: str = "--dtype"
) -> torch.dtype:
    """torch.float32 for None or "float32", torch.bfloat16 for "bfloat16" (on any device: on CPU it
    runs, slowly; "fp32" and "bf16" are accepted as aliases); anything else raises a one-line
    UserError naming `flag`. `device` is accepted so that a caller can pass it; every device
    takes both dtypes (pre-Ampere CUDA cards emulate bfloat16, slowly)."""
    del device
    if isinstance(spec, torch.dtype):
        if spec in _TORCH_DTYPES.values():
            return spec
        raise UserError(f"{flag}: {spec} is not supported; choose one of {', '.join(DTYPES)}")
    if spec is None:
        return torch.float32
    s = str(spec).strip().lower()
    aliases = {"fp32": "float32", "bf16": "bfloat16"}
    s = aliases.get(s, s)
    if s not in _TORCH_DTYPES:
        raise UserError(f"{flag}: '{spec}' must be one of {', '.join(DTYPES)}")
    return _TORCH_DTYPES[s]


def as_device(device) -> torch.device:
    """`resolve_device` for a value that may already be a torch.device (None -> cpu)."""
    return device if isinstance(device, torch.device) else resolve_device(device)


def dtype_name(dtype: torch.dtype) -> str:
    """ "float32" / "bfloat16": the flag value of a torch dtype (for params and manifests)."""
    for name, dt in _TORCH_DTYPES.items():
        if dt == dtype:
            return name
    raise ValueError(f"no --dtype name for {dtype}")


def canonical_dtype(spec) -> str:
    """The canonical --dtype name of a flag value ("bf16" -> "bfloat16")."""
    return dtype_name(resolve_dtype(spec))


def hash_dtype(params: dict, spec) -> dict:
    """`params` with "dtype" added when it is not float32: a precision changes a stage's output,
    so it is part of the id, and float32 adds nothing, so the ids of float32 runs stay as they were."""
    dtype = canonical_dtype(spec)
    if dtype != "float32":
        params["dtype"] = dtype
    return params


def autocast(device, dtype):
    """A context manager running the block's matmuls and convolutions in `dtype` on `device`:
    `contextlib.nullcontext()` for float32 (today's code path, bit for bit), else `torch.autocast`."""
    dt = resolve_dtype(dtype)
    if dt == torch.float32:
        return contextlib.nullcontext()
    dev = as_device(device)
    return torch.autocast(device_type=dev.type, dtype=dt)


def sync(device) -> None:
    """Wait for the device's queued work (for timings); a no-op on CPU."""
    dev = as_device(device)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


__all__ = [
    "DEVICES",
    "DEVICE_HELP",
    "DTYPES",
    "DTYPE_HELP",
    "resolve_device",
    "resolve_dtype",
    "as_device",
    "dtype_name",
    "autocast",
    "sync",
]
