"""numpy's BLAS kernels are pinned (savla_cli/infra/blas.py): in the tests, in the CLI, and a user's choice wins."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from savla_cli.infra import blas, provenance

_PROBE = "import os, {first}; from savla_cli.infra import blas; print(os.environ.get('OPENBLAS_CORETYPE'), blas.core())"


def _probe(first: str, **env: str) -> tuple[list[str], str]:
    base = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE.format(first=first)],
        env={**base, **env},
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.split(), out.stderr


def test_the_tests_run_the_pinned_kernels_where_the_cpu_has_them():
    chosen = os.environ.get("OPENBLAS_CORETYPE")
    if blas.PINNED_HERE:
        assert chosen == blas.PINNED and blas.core() == blas.PINNED and provenance.host()["blas"] == blas.PINNED
    elif chosen:  # the user's choice is kept, and it is what runs
        assert blas.core().lower() == chosen.lower() and provenance.host()["blas"] == blas.core()
    else:  # a CPU without AVX2 + FMA (or not Linux x86-64), or an empty value: OpenBLAS's own choice
        assert chosen == "" or not blas.pinnable()


def test_importing_savla_first_pins_them_and_numpy_first_cannot():
    pinned, said = _probe("savla_cli, numpy")
    assert pinned == ([blas.PINNED, blas.PINNED] if blas.pinnable() else ["None", str(blas.core())]) and not said
    too_late, said = _probe("numpy, savla_cli")
    assert too_late[0] == "None"  # numpy had loaded OpenBLAS: the environment is left as it was
    assert ("import savla_cli first" in said) == blas.pinnable()  # and a warning says so


@pytest.mark.skipif(not blas.pinnable(), reason="Sandybridge's kernels need AVX: only tried where the pin applies")
def test_a_kernel_set_the_user_chose_is_kept_and_reported():
    assert _probe("savla_cli, numpy", OPENBLAS_CORETYPE="Sandybridge")[0] == ["Sandybridge", "Sandybridge"]
    own, _ = _probe("savla_cli, numpy", OPENBLAS_CORETYPE="")  # empty: OpenBLAS's own choice by CPU
    assert own == [_probe("numpy, savla_cli")[0][1]]  # what runs when savla comes too late to pin
