"""The one equivariance test helper (e3nn's assert_equivariant idea), used by every layer test,
the whole-head test and the sampler test.

It draws random R in SO(3), rotates every type-1 input, runs the function, and compares with
the rotated type-1 outputs and the unchanged type-0 outputs. Types: "0" invariant (also masks,
None), "1" a vector with a trailing axis of 3 (rotates as `v @ R.T`), "1c" the layers' internal
channels-last layout (..., 3, C) (rotates as R @ V); a tuple argument takes a tuple of types.
"""

from __future__ import annotations

import copy

import torch

from savla_cli.geometry.rotations import random_rotation

TOL = {torch.float64: 1e-10, torch.float32: 1e-4}  # max error relative to the output scale


def _map(fn, x, t):
    if isinstance(x, (tuple, list)):
        return type(x)(_map(fn, xi, ti) for xi, ti in zip(x, t))
    return fn(x, t)


def _flatten(x, t):
    if isinstance(x, (tuple, list)):
        return [p for xi, ti in zip(x, t) for p in _flatten(xi, ti)]
    return [(x, t)]


def _as_tuple(y):
    return y if isinstance(y, (tuple, list)) else (y,)


def _rotate(x, t, R):
    if x is None or t == "0":
        return x
    if t == "1":
        return x @ R.T
    if t == "1c":
        return torch.einsum("ij,...jc->...ic", R, x)
    raise ValueError(f"unknown type {t!r}: use '0', '1' or '1c'")


def _cast(x, dtype):
    return x.to(dtype) if isinstance(x, torch.Tensor) and x.is_floating_point() else x


def equivariance_error(module, call, args, in_types, out_types, dtype=torch.float64, n_rotations=3, seed=0) -> float:
    """Max over `n_rotations` random R and over outputs of |f(R x) - R f(x)| / max|f(x)|.

    `module` (or None) is deep-copied, cast to `dtype` and put in eval mode; `call(module, *args)`
    evaluates the function; `args` are cast to `dtype` (floating tensors only). Raises if an
    output is identically zero, since a zero map is trivially equivariant.
    """
    if module is not None:
        module = copy.deepcopy(module).to(dtype).eval()
    args = _map(lambda x, t: _cast(x, dtype), list(args), list(in_types))
    gen = torch.Generator().manual_seed(seed)
    run = lambda a: _flatten(_as_tuple(call(module, *a)), list(out_types))
    with torch.no_grad():
        ref = run(args)
        scales = [y.abs().max().item() for y, _ in ref]
        if min(scales) == 0.0:
            raise AssertionError("an output is identically zero: equivariance test is vacuous")
        err = 0.0
        for _ in range(n_rotations):
            R = torch.as_tensor(random_rotation(gen), dtype=dtype)
            rot_args = _map(lambda x, t: _rotate(x, t, R), args, list(in_types))
            out = run(rot_args)
            for (y, t), (y_rot, _), s in zip(ref, out, scales):
                err = max(err, (y_rot - _rotate(y, t, R)).abs().max().item() / s)
    return err
