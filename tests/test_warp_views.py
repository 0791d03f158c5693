"""experiments/warp_views.py: the figure of what the backbone is fed under rotation, on a real
LIBERO scene. Its columns must mean what they say: at 0 deg the warp is the identity and the
rotated render is the canonical one, and the true canonical view is the same render at every angle
(the virtual rotation orbits the camera; the oracle keeps it where it was)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("warp_views", ROOT / "experiments" / "warp_views.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_the_columns_are_the_rotated_render_its_warp_and_the_true_view(tmp_path, capsys):
    wv = _script()
    (r0, w0, v0), (r20, w20, v20) = wv.views("libero_spatial", 0, 0, [0.0, 20.0], 32)
    assert r0.shape == (32, 32, 3) and r0.dtype == np.uint8
    assert np.array_equal(w0, r0) and np.array_equal(v0, r0)  # 0 deg: one image three times
    assert np.array_equal(v20, r0)  # the oracle's view does not move with the angle
    assert not np.array_equal(r20, r0) and not np.array_equal(w20, r20)  # the camera orbits; the warp acts
    assert (w20 == 0).all(axis=2).mean() > 0.02  # the warp's zero-filled border the figure shows
    out = tmp_path / "views.png"
    assert wv.main(["--angles=0,20", "--image-size", "32", "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG" and not list(tmp_path.glob(".*tmp*"))
    assert "2 angles x 3 views" in capsys.readouterr().out


def test_bad_flags_are_one_line_exit_2(tmp_path, capsys):
    wv = _script()
    assert wv.main(["--task", "12", "--out", str(tmp_path / "a.png")]) == 2
    assert wv.main(["--angles", "1:2", "--out", str(tmp_path / "a.png")]) == 2
    assert wv.main(["--out", str(tmp_path / "nope" / "a.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and err[0].startswith("error: --task: libero_spatial has tasks 0-9")
    assert err[1].startswith("error: --angles:") and err[2].startswith("error: --out: folder")
