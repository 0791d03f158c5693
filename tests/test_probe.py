"""`savla probe` (the warp-failure study's open-loop probe): its metric, its summaries, the
policy's wedge treatments, bad flags as one-line errors, and a real rotated render of a LIBERO
scene probed under every front end and treatment (slow)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from conftest import cli_result, ok_cli, plane_camera
from evalkit import kit_in
from stages import probe as P


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    return kit_in(tmp_path_factory.mktemp("probekit"))


def test_chunk_errors_are_fit_heads_metric_and_the_direction_is_the_summed_motion():
    target = np.zeros((3, 7))
    target[:, 0] = 0.5  # the demo moves along +x
    target[:, 6] = -1.0
    pred = np.zeros((4, 7))  # one step longer than what is left of the demo: the extra step is ignored
    pred[:, 1] = 0.5  # along +y, 90 degrees off
    pred[3, 1] = 99.0
    e = P.chunk_errors(pred, target)
    assert e["err_xyz"] == pytest.approx((0.5 * 3 + 0.5 * 3) / 9) and e["zero_xyz"] == pytest.approx(1.5 / 9)
    assert e["err_grip"] == pytest.approx(1.0) and e["zero_grip"] == pytest.approx(1.0) and e["err_rot"] == 0
    assert e["dir_err_deg"] == pytest.approx(90.0)
    assert math.isnan(P.chunk_errors(pred, np.zeros((3, 7)))["dir_err_deg"])  # a demo at rest has no direction


def test_summaries_by_angle_sign_and_task():
    recs = [
        {"task": t, "angle": a, "theta_hat": math.radians(a + 1), **{k: float(t + abs(a)) for k in P.ERRORS}}
        for t in (0, 1)
        for a in (-10.0, 0.0, 10.0)
    ]
    s = P.summarize(recs)
    assert set(s["by_angle"]) == {"-10", "0", "10"} and s["by_angle"]["10"]["err_xyz"] == pytest.approx(10.5)
    assert s["by_sign"]["negative"]["n"] == 2 and s["by_sign"]["zero"]["err_xyz"] == pytest.approx(0.5)
    assert s["by_task"]["1"]["n"] == 3 and s["by_task_sign"]["0/positive"]["err_xyz"] == pytest.approx(10.0)
    assert s["rotated"]["n"] == 4 and s["rotated"]["theta_err_deg"] == pytest.approx(1.0)


def test_treatments_change_nothing_without_a_wedge_and_masking_changes_the_chunk_with_one(kit):
    """At theta = 0 the warp covers every pixel, so every treatment is the plain front end; at 25
    degrees masking the wedge's tokens changes what the head samples."""
    from savla_cli.rollout.runner import build_policy

    store, k = kit
    cam = plane_camera()
    rng = np.random.default_rng(0)
    image = (64 + rng.integers(0, 128, (32, 32, 3))).astype(np.uint8)
    wrist, state = image.copy(), np.array([0.05, 0.0, 0.95, 0.1, 0.0, 0.0, 0.02, -0.02])

    def chunk(treatment, theta_deg):
        policy, _ = build_policy(store, k["savla-a"], "oracle-angle", None, treatment=treatment)
        policy.bind_task("pick it up", cam, [0.0, 0.0, 0.9])
        gen = torch.Generator().manual_seed(3)
        out, _ = policy.act(image, wrist, state, theta_true=math.radians(theta_deg), generator=gen, true_view=image)
        return out

    plain = chunk("none", 0.0)
    for treatment in P.TREATMENTS:
        np.testing.assert_allclose(chunk(treatment, 0.0), plain, atol=1e-6, err_msg=treatment)
    assert not np.allclose(chunk("mask-wedge", 25.0), chunk("none", 25.0), atol=1e-6)
    with pytest.raises(ValueError, match="needs a canon_mode in"):
        build_policy(store, k["savla-a"], "oracle-view", None, treatment="mask-wedge")


@pytest.mark.parametrize(
    "args, message",
    [
        (["--canon-mode", "sideways"], "--canon-mode: 'sideways' is not one of"),
        (["--treatment", "blur"], "--treatment: 'blur' is not one of"),
        (["--canon-mode", "none", "--treatment", "mask-wedge"], "--treatment mask-wedge: treats the warp's wedge"),
        (["--seed", "-1"], "--seed: -1 must be in"),
    ],
)
def test_bad_flags_are_one_line_errors(kit, capsys, args, message):
    store, _ = kit
    code, _, err = cli_result(
        ["probe", "--head", "savla-a", "--rerendered", "nothing", *args, "--data-dir", str(store.root)], capsys
    )
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_probe_needs_a_head_and_a_rerender(kit, capsys):
    store, _ = kit
    code, _, err = cli_result(
        ["probe", "--head", "feats-a", "--rerendered", "x", "--data-dir", str(store.root)], capsys
    )
    assert code == 2 and "--head" in err and len(err.strip().splitlines()) == 1


def test_a_strided_rerender_is_refused_for_training_and_its_flag_checked(tmp_path):
    from savla_cli.infra.errors import UserError
    from stages import rerender

    with pytest.raises(UserError, match="--frame-stride: 0 must be in 1-1000"):
        rerender.Options(rotations=[0.0], frame_stride=0)
    with pytest.raises(UserError, match="only with swept angles"):
        rerender.Options(rotations=[], random_deg=30.0, frame_stride=4)
    assert "frame_stride" not in rerender.Options(rotations=[0.0, 10.0]).params()  # the ids made before
    assert rerender.Options(rotations=[0.0, 10.0], frame_stride=8).params()["frame_stride"] == 8


@pytest.mark.slow
def test_a_real_rotated_render_is_probed_under_every_front_end_and_treatment(kit, tmp_path, capsys):
    """A LIBERO-Spatial demo collected and rerendered at -20, 0 and 20 degrees (every 25th frame),
    probed with a tiny SAVLA head under each front end and treatment: one query per rendered frame
    and angle, the true angle's theta_hat exact, the 0-degree queries untouched by the wedge
    treatments, and a rerender that lacks 0 degrees refused."""
    import libero.libero  # noqa: F401  (a declared dependency: a missing install fails, never skips)
    from savla_cli.formats.rerendered import Rerendered
    from stages import collect, rerender

    store, k = kit
    demos = collect.run(store, suite="libero_spatial", tasks=[0], demos_per_task=1, seed=5, image_size=32)
    rr = rerender.run(store, demos, rotations=[-20.0, 0.0, 20.0], frame_stride=25, name="rr-probe")
    from savla_cli.formats import demos as D

    with pytest.raises(Exception, match="renders every 25th frame only"):
        Rerendered(rr, D.load_demos(store, demos))
    (td,) = D.load_demos(store, demos)
    T = td.lengths[td.demos[0]]
    frames = len(range(0, T - 1, 25))
    base = ["probe", "--head", "savla-a", "--rerendered", "rr-probe", "--data-dir", str(store.root)]
    for mode, treatment in [("learned", "none"), ("oracle-view", "none"), ("none", "none")] + [
        ("oracle-angle", t) for t in P.TREATMENTS
    ]:
        out = ok_cli([*base, "--canon-mode", mode, "--treatment", treatment, "--canon", "canon-a"], capsys)
        assert "queries," in out and "plot:" in " ".join(out.split())
    probes = [a for a in store.artifacts("probe")]
    assert len(probes) == 3 + len(P.TREATMENTS)
    for a in probes:
        recs = [json.loads(line) for line in (a.path / "records.jsonl").read_text().splitlines()]
        assert len(recs) == frames * 3 and (a.path / "probe.png").stat().st_size > 0
        p = json.loads((a.path / "probe.json").read_text())
        assert set(p["by_angle"]) == {"-20", "0", "20"}
        if a.params["canon_mode"] == "oracle-angle":
            assert p["rotated"]["theta_err_deg"] == pytest.approx(0.0, abs=1e-9)
    # the 0-degree queries of oracle-angle are the same under every treatment that only touches the wedge
    zero = {
        a.params["treatment"]: json.loads((a.path / "probe.json").read_text())["by_angle"]["0"]["err_xyz"]
        for a in probes
        if a.params["canon_mode"] == "oracle-angle"
    }
    assert max(zero.values()) - min(zero.values()) < 1e-9, zero
    no_zero = rerender.run(store, demos, rotations=[-20.0, 20.0], frame_stride=25, name="rr-nozero")
    code, _, err = cli_result([*base[:4], "rr-nozero", *base[5:], "--canon", "canon-a"], capsys)
    assert code == 2 and "with 0 among them" in err and no_zero.id


def test_the_validation_script_ranks_probe_error_against_sweep_success(tmp_path, capsys):
    """experiments/probe_validation.py: Spearman's rho with average ranks for ties, one point per
    (row, angle) that both the probe and the sweep have."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import probe_validation as V

    assert V.spearman([1, 2, 3, 4], [40, 30, 20, 10]) == -1.0
    assert V.spearman([1, 1, 2], [1, 2, 3]) == pytest.approx(0.866, abs=1e-3)
    assert V.spearman([1, 1, 1], [1, 2, 3]) is None
    for row, slope in (("a", 1.0), ("b", 2.0)):
        probe, sweep = tmp_path / f"probe-{row}", tmp_path / f"sweep-{row}"
        probe.mkdir()
        sweep.mkdir()
        by_angle = {f"{a:g}": {q: slope * abs(a) for q in V.QUANTITIES} for a in (-20.0, 0.0, 20.0, 40.0)}
        (probe / "probe.json").write_text(json.dumps({"by_angle": by_angle}))
        eps = [{"angle": a, "success": i < 4 - abs(a) / 10} for a in (-20.0, 0.0, 20.0) for i in range(4)]
        (sweep / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in eps))
    args = [f"--pair={r}={tmp_path / f'probe-{r}'}:{tmp_path / f'sweep-{r}'}" for r in ("a", "b")]
    V.main([*args, "--out", str(tmp_path / "val" / "v")])
    out = json.loads((tmp_path / "val" / "v.json").read_text())
    assert out["correlations"]["points"] == 6  # 40 degrees has no sweep
    assert out["correlations"]["per_row"]["a"]["err_xyz"] == -1.0 and (tmp_path / "val" / "v.png").is_file()
    with pytest.raises(SystemExit, match="expected LABEL=PROBE:SWEEP"):
        V.main(["--pair", "nothing", "--out", str(tmp_path / "x")])


def test_eval_takes_the_non_oracle_treatments_and_hashes_them_only_when_given(kit, capsys):
    """eval --treatment (the fixes screened closed-loop): mask-wedge and the image fills; the
    oracles need the true render of every query and stay the probe's; 'none' keeps every id; the
    report labels a treated row apart."""
    from savla_cli.infra.errors import UserError
    from savla_cli.report.methods import label
    from stages import evaluate

    base = dict(suite="libero_spatial", tasks=[0], rotations=[0.0])
    assert "treatment" not in evaluate.Options(**base).params()
    assert evaluate.Options(**base, treatment="mask-wedge").params()["treatment"] == "mask-wedge"
    with pytest.raises(UserError, match="--treatment: 'fill-true' is not one of .* savla probe runs them"):
        evaluate.Options(**base, treatment="fill-true")
    with pytest.raises(UserError, match="--treatment fill-telea: treats the warp's wedge"):
        evaluate.Options(**base, canon_mode="none", treatment="fill-telea")
    info = {"head": "savla", "canon_mode": "learned", "fraction": 1.0, "treatment": "fill-replicate"}
    assert label(info).endswith("+ wedge fill-replicate") and "wedge" not in label(dict(info, treatment=None))
