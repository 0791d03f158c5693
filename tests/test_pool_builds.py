"""experiments/pool_builds.py: rows of several builds pooled and paired from exported folders,
with the report's own pooling and comparison code."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WRAP = "GR00T N1.5 + canonicalization (full)"  # the report's name of a groot head behind the learned canonicalizer


def _script():
    spec = importlib.util.spec_from_file_location("pool_builds", ROOT / "experiments" / "pool_builds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _export(
    folder: Path, head: str, canon_mode: str, wins, angles=(-30.0, 0.0, 30.0), inits=(0,), manifest=None
) -> Path:
    """An exported eval: one episode per (task, angle, init state), succeeding where wins(task,
    angle); `manifest` (the inputs of a whole export's manifest.json) is written where given."""
    folder.mkdir(parents=True)
    recs = [
        {"task": t, "angle": a, "seed": 0, "init": i, "success": bool(wins(t, a))}
        for t in range(4)
        for a in angles
        for i in inits
    ]
    (folder / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    (folder / "metrics.json").write_text(
        json.dumps({"suite": "libero_spatial", "head": head, "canon_mode": canon_mode})
    )
    if manifest is not None:
        params = {"suite": "libero_spatial", "canon_mode": canon_mode, "rotations": list(angles)}
        (folder / "manifest.json").write_text(json.dumps({"inputs": manifest, "params": params}))
    return folder


def test_replicates_pool_and_pair_in_order_and_extra_angles_stay_out(tmp_path, capsys):
    pb = _script()
    s0 = _export(tmp_path / "s0", "savla", "learned", lambda t, a: t < 3)  # 9 of 12
    s0x = _export(tmp_path / "s0x", "savla", "learned", lambda t, a: True, angles=(45.0,))  # beyond -30..30
    s1 = _export(tmp_path / "s1", "savla", "learned", lambda t, a: t < 2)  # 6 of 12
    g0 = _export(tmp_path / "g0", "groot", "none", lambda t, a: a == 0.0)  # 4 of 12
    g1 = _export(tmp_path / "g1", "groot", "none", lambda t, a: t == 0)  # 3 of 12
    w0 = _export(tmp_path / "w0", "groot", "learned", lambda t, a: t == 1)  # one replicate only
    out, png = tmp_path / "pooled.json", tmp_path / "pooled.png"
    rows = [f"SAVLA={s0}+{s0x}", f"SAVLA={s1}", f"GR00T N1.5={g0}", f"GR00T N1.5={g1}", f"{WRAP}={w0}"]
    assert pb.main([x for r in rows for x in ("--row", r)] + ["--out", str(out), "--plot", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    curves = pb.curves([pb.read_row(*a) for a in [("SAVLA", [s0, s0x], 0), (WRAP, [w0], 0), ("SAVLA", [s1], 1)]])
    pooled = "SAVLA (replicates 0, 1 pooled; 45 deg: replicate 0 only)"  # says what the 45 deg point pools
    assert list(curves) == [pooled, f"{WRAP} (1 replicate)"]
    assert curves[pooled]["per_angle"]["45"]["n"] == 4  # the pooled curve keeps 45 deg (4 tasks)
    res = json.loads(out.read_text())
    pools = {p["method"]: (p["successes"], p["n"], p["replicates"]) for p in res["pooled"]}
    assert pools == {"SAVLA": (15, 24, 2), "GR00T N1.5": (7, 24, 2)}
    c, w, sw = res["comparisons"]
    assert (w["a"], w["b"], w["head_seeds"], w["matched"]) == (WRAP, "GR00T N1.5", [[0, 0]], 12)
    assert (sw["a"], sw["b"], sw["head_seeds"], sw["matched"]) == ("SAVLA", WRAP, [[0, 0]], 12)
    assert (sw["only_a"], sw["only_b"], sw["both"]) == (6, 0, 3)  # SAVLA tasks 0-2 against the wrapper's task 1
    assert (c["a"], c["b"], c["head_seeds"], c["matched"]) == ("SAVLA", "GR00T N1.5", [[0, 0], [1, 1]], 24)
    # replicate 0 (SAVLA tasks 0-2, GR00T 0 deg): both 3, only SAVLA 6, only GR00T 1 (task 3 at 0 deg);
    # replicate 1 (SAVLA tasks 0-1, GR00T task 0): both 3, only SAVLA 3 (task 1)
    assert (c["only_a"], c["only_b"], c["both"]) == (9, 1, 6)
    out, err = capsys.readouterr()
    assert "pooled SAVLA (2 replicates): 15/24" in out
    assert err == (
        f"note: {WRAP} vs GR00T N1.5: 1 and 2 rows, only the 1 of equal order paired\n"
        f"note: SAVLA vs {WRAP}: 2 and 1 rows, only the 1 of equal order paired\n"
    )


def test_a_bad_row_is_one_line_exit_2(tmp_path, capsys):
    pb = _script()
    assert pb.main(["--row", "SAVLA"]) == 2
    assert pb.main(["--row", f"SAVLA={tmp_path / 'nope'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("error: --row: 'SAVLA' must be") and "nope" in err[1]


def test_named_replicates_pair_a_one_build_method_with_that_builds_baseline(tmp_path, capsys):
    pb = _script()
    g_b1 = _export(tmp_path / "g_b1", "groot", "none", lambda t, a: True)  # 12 of 12
    g_r2 = _export(tmp_path / "g_r2", "groot", "none", lambda t, a: a == 0.0)  # 4 of 12
    w_r2 = _export(tmp_path / "w_r2", "groot", "learned", lambda t, a: a != 0.0)  # 8 of 12, none where g_r2 wins
    out = tmp_path / "pooled.json"
    rows = [f"GR00T N1.5@b1-s0={g_b1}", f"GR00T N1.5@r2-s0={g_r2}", f"{WRAP}@r2-s0={w_r2}"]
    assert pb.main([x for r in rows for x in ("--row", r)] + ["--out", str(out)]) == 0
    (c,) = json.loads(out.read_text())["comparisons"]
    assert c["head_seeds"] == [["r2-s0", "r2-s0"]] and (c["only_a"], c["only_b"], c["both"]) == (8, 4, 0)
    assert pb.main(["--row", f"GR00T N1.5@b1-s0={g_b1}", "--row", f"GR00T N1.5={g_r2}"]) == 2
    assert pb.main(["--row", f"GR00T N1.5@={g_b1}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "error: --row: name the replicate of every row (METHOD@REPLICATE=...) or of none"
    assert err[1].startswith("error: --row: 'GR00T N1.5@=") and len(err) == 2


def test_a_row_of_two_heads_is_refused_and_named_builds_never_cross(tmp_path, capsys):
    pb = _script()
    s = _export(tmp_path / "s", "savla", "learned", lambda t, a: True)
    gx = _export(tmp_path / "gx", "groot", "none", lambda t, a: True, angles=(45.0,))
    assert pb.main(["--row", f"SAVLA={s}+{gx}"]) == 2  # a baseline's +-45 joined into a SAVLA row
    err = capsys.readouterr().err.strip()
    assert (
        err.startswith("error: --row SAVLA: its folders are evals of different") and "gx: libero_spatial/groot" in err
    )
    g = _export(tmp_path / "g", "groot", "none", lambda t, a: a == 0.0)
    out = tmp_path / "pooled.json"
    # one row each, but of other builds: named replicates meet only their own build
    assert pb.main(["--row", f"SAVLA@r2-s0={s}", "--row", f"GR00T N1.5@b1-s0={g}", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["comparisons"] == []
    assert pb.main(["--row", f"SAVLA={s}", "--row", f"GR00T N1.5={g}", "--out", str(out)]) == 0  # unnamed: they do
    (c,) = json.loads(out.read_text())["comparisons"]
    assert c["matched"] == 12 and c["bootstrap_by_scene"]["clusters"] == 4  # 4 tasks x 1 init state
    assert "12/12 = 100.0 % [75.8, 100.0], 3 angles (missing: -25, -20" in capsys.readouterr().out


def test_rows_named_unlike_their_evals_given_twice_or_of_two_heads_are_refused(tmp_path, capsys):
    pb = _script()
    s = _export(tmp_path / "s", "savla", "learned", lambda t, a: True)
    v = _export(tmp_path / "v", "savla", "oracle-view", lambda t, a: True)
    g = _export(tmp_path / "g", "groot", "none", lambda t, a: True)
    assert pb.main(["--row", f"SAVLA + true canonical view={s}"]) == 2  # a plain SAVLA sweep under the oracle's name
    assert pb.main(["--row", f"SAVLA={v}"]) == 2  # and the oracle under SAVLA's
    assert pb.main(["--row", f"GR00T N1.5 + rotation aug. (warped)={g}"]) == 0  # a suffix the report adds
    assert pb.main(["--row", f"SAVLA@b1-s0={s}", "--row", f"SAVLA@b1-s0={s}"]) == 2
    sw = _export(tmp_path / "sw", "savla", "learned", lambda t, a: True, manifest={"head": "h0", "canon": "c0"})
    ex = _export(
        tmp_path / "ex", "savla", "learned", lambda t, a: True, (45.0,), manifest={"head": "h1", "canon": "c0"}
    )
    assert pb.main(["--row", f"SAVLA={sw}+{ex}"]) == 2  # another head's +-45 joined into the row
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4
    assert err[0].startswith(f"error: --row SAVLA + true canonical view: {s} is an eval of a savla head")
    assert err[0].endswith("which the report names 'SAVLA'; name the row so")
    assert "which the report names 'SAVLA + true canonical view'" in err[1]
    assert err[2].startswith("error: --row: SAVLA@b1-s0 given twice")
    assert err[3].startswith("error: --row SAVLA: its folders are evals of different heads") and "sw, ex" in err[3]
    ex0 = _export(
        tmp_path / "ex0", "savla", "learned", lambda t, a: True, (45.0,), manifest={"head": "h0", "canon": "c0"}
    )
    assert pb.main(["--row", f"SAVLA={sw}+{ex0}"]) == 0  # the same head's sweep and +-45: one row


def test_a_replicate_without_its_baseline_is_said_and_scenes_are_drawn_with_all_their_replicates(tmp_path, capsys):
    pb = _script()
    two = dict(inits=(0, 1))  # 4 tasks x 2 init states = 8 scenes, played by every replicate
    rows = [
        f"SAVLA@b1-s0={_export(tmp_path / 's0', 'savla', 'learned', lambda t, a: t < 3, **two)}",
        f"SAVLA@b1-s1={_export(tmp_path / 's1', 'savla', 'learned', lambda t, a: t < 2, **two)}",
        f"SAVLA@r4-s0={_export(tmp_path / 's4', 'savla', 'learned', lambda t, a: True, **two)}",
        f"GR00T N1.5@b1-s0={_export(tmp_path / 'g0', 'groot', 'none', lambda t, a: a == 0.0, **two)}",
        f"GR00T N1.5@b1-s1={_export(tmp_path / 'g1', 'groot', 'none', lambda t, a: t == 0, **two)}",
    ]
    out = tmp_path / "pooled.json"
    assert pb.main([x for r in rows for x in ("--row", r)] + ["--out", str(out)]) == 0
    (c,) = json.loads(out.read_text())["comparisons"]
    assert c["head_seeds"] == [["b1-s0", "b1-s0"], ["b1-s1", "b1-s1"]] and c["matched"] == 48
    assert c["bootstrap_by_scene"]["clusters"] == 8  # scenes, each drawn with both replicates' episodes
    err = capsys.readouterr().err
    assert err == "note: SAVLA@r4-s0 vs GR00T N1.5: left out of the comparison (GR00T N1.5 has no replicate r4-s0)\n"
