"""`report`: merging evals by episode identity, the front-end label, and checkpoint screening.
The eval artifacts are made in eval's layout by `evalkit.fake_eval` (real heads, hand-made
episode records), so the report's logic is tested without hours of closed-loop episodes."""

from __future__ import annotations

import json

import pytest

from conftest import ok_cli
from evalkit import kit_in, run_cli, fake_eval
from savla_cli.infra.errors import UserError
from stages import report


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    return kit_in(tmp_path_factory.mktemp("reportkit"))


def test_shards_merge_and_a_shard_with_the_unsharded_eval_is_refused(kit, capsys):
    store, k = kit
    head = k["groot-raw"]
    win = lambda r: r["init"] == 0  # noqa: E731
    whole = fake_eval(store, head, successes=win, name="r-whole")  # 4 episodes: angles 0, 30 x inits 0, 1
    s0 = fake_eval(store, head, shard=(0, 2), successes=win, name="r-s0")
    s1 = fake_eval(store, head, shard=(1, 2), successes=win, name="r-s1")
    (row,) = report.merge(store, [s0, s1])
    assert row["summary"]["episodes"] == 4 and row["complete"] and row["shards"] == "2/2"
    assert row["summary"] == report.merge(store, [whole])[0]["summary"]
    with pytest.raises(UserError, match=r"both hold episode task\|angle\|seed\|init = "):
        report.merge(store, [whole, s0])
    code, _, err = run_cli(["report", "r-whole", "r-s1", "--data-dir", str(store.root)], capsys)
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "of one method (GR00T N1.5) both hold episode" in err
    # other angles of the same method add their episodes to the row
    far = fake_eval(store, head, angles=(35.0, 45.0), successes=win)
    (row,) = report.merge(store, [whole, far])
    assert row["summary"]["episodes"] == 8 and set(row["summary"]["per_angle"]) == {"0", "30", "35", "45"}
    # another method (the wrapper: a canonicalizer around the same head) is another row
    wrapped = fake_eval(store, head, canon_mode="learned", canon=k["canon-a"])
    assert len(report.merge(store, [whole, wrapped])) == 2


def test_an_allowed_frontend_mismatch_shows_in_the_label(kit):
    store, k = kit
    fe = {
        "train": {"text": "canonical views through canonicalizer canon-a (features abc)"},
        "eval": {"text": "--canon-mode none feeds raw views"},
        "relation": "mismatch",
        "mismatch_allowed": True,
    }
    ev = fake_eval(store, k["groot-a"], frontend=fe)
    (row,) = report.merge(store, [ev])
    assert row["label"] == (
        "GR00T N1.5 [front-end mismatch allowed: trained on canonical views through canonicalizer "
        "canon-a; --canon-mode none feeds raw views]"
    )
    assert row["info"]["frontend"]["relation"] == "mismatch"
    ok = fake_eval(store, k["groot-raw"], frontend=dict(fe, relation="matched", mismatch_allowed=False))
    assert report.merge(store, [ok])[0]["label"] == "GR00T N1.5"


def test_screening_picks_the_best_checkpoint_later_on_ties_and_checks_the_reported_evals(kit, capsys):
    store, k = kit
    head = k["savla-a"]  # steps 2 with a checkpoint at step 1
    screen_inits = (40, 41)
    one = lambda r: r["init"] == 40 and r["angle"] == 0  # noqa: E731  1 of 4
    two = lambda r: r["init"] == 40  # noqa: E731  2 of 4
    ck1 = fake_eval(
        store,
        head,
        checkpoint=1,
        inits=screen_inits,
        canon_mode="learned",
        canon=k["canon-a"],
        successes=one,
        name="scr-1",
    )
    final = fake_eval(
        store, head, inits=screen_inits, canon_mode="learned", canon=k["canon-a"], successes=one, name="scr-final"
    )
    reported = fake_eval(store, head, inits=(0, 1), canon_mode="learned", canon=k["canon-a"], name="rep-final")
    dd = ["--data-dir", str(store.root)]
    out = ok_cli(
        ["report", "rep-final", "--screening", "scr-1", "--screening", "scr-final", "--name", "rep", *dd], capsys
    )
    assert "screening: head" in out and "-> step 2 (step 1: 1/4, step 2: 1/4" in out  # a tie: the later step
    rep = store.resolve("rep")
    data = json.loads((rep.path / "report.json").read_text())
    (s,) = data["screening"].values()
    assert s["chosen_step"] == 2 and s["chosen_checkpoint"] is None and s["init_states"] == [40, 41]
    assert [c["step"] for c in s["candidates"]] == [1, 2] and "ties go to the later step" in s["rule"]
    assert (
        rep.params["screening"] == sorted([ck1.id, final.id])
        and "Checkpoint screening" in (rep.path / "report.md").read_text()
    )
    # a better early checkpoint wins; the final-weights eval then contradicts the choice
    ck1b = fake_eval(
        store,
        head,
        checkpoint=1,
        inits=screen_inits,
        canon_mode="learned",
        canon=k["canon-a"],
        successes=two,
        tag="better",
    )
    with pytest.raises(UserError, match=r"runs head .* at step 2, but screening chose step 1 \(2/4\)"):
        report.run(store, [reported], screening=[ck1b, final])
    rep1 = fake_eval(store, head, checkpoint=1, inits=(0, 1), canon_mode="learned", canon=k["canon-a"])
    r = report.run(store, [rep1], screening=[ck1b, final])
    assert next(iter(r.metrics["screening"].values()))["chosen_step"] == 1
    # reported init states must be disjoint from the screening ones
    fake_eval(store, head, inits=(1, 41), canon_mode="learned", canon=k["canon-a"], name="rep-overlap")
    code, _, err = run_cli(["report", "rep-overlap", "--screening", "scr-1", "--screening", "scr-final", *dd], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "uses init states [41] that also screened head" in err
    # a head nobody screened is not checked; the same eval cannot be both
    other = fake_eval(store, k["groot-raw"], inits=(40, 41))
    report.run(store, [other], screening=[ck1, final])
    with pytest.raises(UserError, match="given both as a reported and as a screening eval"):
        report.run(store, [final], screening=[ck1, final])


def test_mcnemar_and_the_paired_bootstrap():
    from savla_cli.report import stats

    for n in (1, 3, 7, 20, 50, 260):  # the interval holds the rate, at 0 and n successes too
        for k in (0, 1, n - 1, n):
            lo, hi = stats.wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
    assert stats.mcnemar_exact(0, 0) == 1.0
    assert stats.mcnemar_exact(0, 5) == stats.mcnemar_exact(5, 0) == 2 / 32
    assert stats.mcnemar_exact(3, 3) == 1.0  # a tie: no evidence either way
    assert abs(stats.mcnemar_exact(2, 8) - 2 * (1 + 10 + 45) / 1024) < 1e-15
    a, b = [True] * 30 + [False] * 10, [True] * 10 + [False] * 30  # rates 0.75 and 0.25
    bs = stats.paired_bootstrap(a, b, draws=500, seed=3)
    assert bs == stats.paired_bootstrap(a, b, draws=500, seed=3)  # seeded
    assert bs["ratio_ci95"][0] < 3.0 < bs["ratio_ci95"][1] and bs["diff_ci95"][0] < 0.5 < bs["diff_ci95"][1]
    assert bs["diff_ci95"][0] > 0  # 20 pairs only A, none only B: the difference is clear
    none = stats.paired_bootstrap([True, False], [False, False], draws=50)
    assert none["ratio_ci95"] is None and none["ratio_draws_defined"] == 0
    with pytest.raises(ValueError, match="equally long"):
        stats.paired_bootstrap([True], [True, False])
    # by cluster: 8 scenes of 5 angles, A wins a scene's every angle or none, B the same in other
    # scenes; 40 pairs resampled alone look like 40 independent ones, resampled by scene like 8
    a = [s < 6 for s in range(8) for _ in range(5)]
    b = [s in (0, 1, 6) for s in range(8) for _ in range(5)]
    scenes = [s for s in range(8) for _ in range(5)]
    alone = stats.paired_bootstrap(a, b, draws=4000, seed=1)
    whole = stats.paired_bootstrap(a, b, draws=4000, seed=1, clusters=scenes)
    assert whole == stats.paired_bootstrap(a, b, draws=4000, seed=1, clusters=scenes) and whole["clusters"] == 8
    width = lambda bs: bs["diff_ci95"][1] - bs["diff_ci95"][0]  # noqa: E731
    assert width(whole) > 1.8 * width(alone)  # sqrt(5) wider in theory
    assert whole["diff_ci95"][0] < 0.375 < whole["diff_ci95"][1]  # 24/40 - 9/40
    one_each = stats.paired_bootstrap(a, b, draws=4000, seed=1, clusters=list(range(40)))
    assert abs(width(one_each) - width(alone)) < 0.03  # a cluster of one pair is the plain bootstrap
    with pytest.raises(ValueError, match="one cluster key per pair"):
        stats.paired_bootstrap(a, b, clusters=scenes[:-1])


def test_head_seeds_label_and_pool_rows_and_methods_are_compared_on_matched_episodes(kit, capsys):
    """Two seeds of SAVLA and of GR00T, and an oracle of the seed-0 SAVLA head: rows are labelled by
    seed, pooled per method, and compared pairwise at -30..30 only (the 45 deg episodes, where
    GR00T wins every one, must not count), seed 0 with seed 0 and seed 1 with seed 1."""
    from stages import fit_head

    from evalkit import TINY

    store, k = kit
    tc = fit_head.TrainConfig(steps=2, batch=4, seed=1, log_every=1, save_every=1)
    s1 = {
        kind: fit_head.run(store, k[feats], head=kind, config=TINY, train_config=tc, progress=False)
        for kind, feats in (("savla", "feats-a"), ("groot", "feats-raw"))
    }
    grid = dict(angles=(-30.0, 0.0, 30.0, 45.0), inits=(0, 1, 2, 3))
    savla_wins = lambda r: r["init"] != 3 and r["angle"] != 45  # noqa: E731  9 of the 12 in range
    groot_wins = lambda r: r["init"] == 0 or r["angle"] == 45  # noqa: E731  3 of the 12 in range
    learned = dict(canon_mode="learned", canon=k["canon-a"])
    evals = [
        fake_eval(store, k["savla-a"], successes=savla_wins, **learned, **grid),
        fake_eval(store, s1["savla"], successes=savla_wins, **learned, **grid),
        fake_eval(store, k["groot-raw"], successes=groot_wins, **grid),
        fake_eval(store, s1["groot"], successes=groot_wins, **grid),
        fake_eval(store, k["savla-a"], canon_mode="oracle-view", successes=lambda r: True, **grid),
    ]
    rows = report.merge(store, evals[::-1])
    assert [r["label"] for r in rows] == [  # the method, its baseline, then the oracle; seeds in order
        "SAVLA (seed 0)",
        "SAVLA (seed 1)",
        "GR00T N1.5 (seed 0)",
        "GR00T N1.5 (seed 1)",
        "SAVLA + true canonical view",
    ]
    pools = {p["method"]: p for p in report.pooled(rows)}
    assert set(pools) == {"SAVLA", "GR00T N1.5"} and pools["SAVLA"]["seeds"] == [0, 1]
    m = pools["SAVLA"]["summary"]["mean_in_range_30"]
    assert (m["successes"], m["n"]) == (18, 24)  # both seeds' episodes, none dropped as repeats
    comps = {(c["a"], c["b"]): c for c in report.comparisons(rows)}
    assert set(comps) == {
        ("SAVLA", "GR00T N1.5"),
        ("SAVLA + true canonical view", "GR00T N1.5"),
        ("SAVLA + true canonical view", "SAVLA"),
    }
    c = comps[("SAVLA", "GR00T N1.5")]
    assert c["head_seeds"] == [[0, 0], [1, 1]] and c["matched"] == 24
    assert (c["a_successes"], c["b_successes"], c["both"], c["only_a"], c["only_b"]) == (18, 6, 6, 12, 0)
    assert c["ratio"] == 3.0 and c["diff"] == 0.5 and c["mcnemar_p"] == 2 / 2**12
    assert c["paper_ratio"] == pytest.approx(81.8 / 40.5)
    lo, hi = c["bootstrap"]["ratio_ci95"]
    assert lo <= 3.0 <= hi
    assert c["bootstrap_by_scene"]["clusters"] == 4  # (task 0) x init states 0-3: each with both seed pairs
    assert [(x["head_seeds"], x["matched"], x["ratio"]) for x in c["per_seed_pair"]] == [
        ([0, 0], 12, 3.0),
        ([1, 1], 12, 3.0),
    ]
    lo, hi = c["bootstrap_by_scene"]["ratio_ci95"]
    assert lo <= 3.0 <= hi
    o = comps[("SAVLA + true canonical view", "SAVLA")]
    assert o["head_seeds"] == [[0, 0]] and o["matched"] == 12 and (o["only_a"], o["only_b"]) == (3, 0)
    rep = report.run(store, evals, name="rep-seeds")
    data = json.loads((rep.path / "report.json").read_text())
    assert "records" not in data["rows"][0] and len(data["pooled"]) == 2 and len(data["comparisons"]) == 3
    assert (rep.path / "success_vs_angle_pooled.png").is_file() and (rep.path / "success_vs_angle.png").is_file()
    md = (rep.path / "report.md").read_text()
    assert (
        "Seeds pooled" in md and "| SAVLA vs GR00T N1.5 | libero_spatial | 0, 0; 1, 1 | 24 | 75.0 | 25.0 | 3.00" in md
    )
    t5 = {r[0] for r in data["tables"]["table5"]["rows"]}
    assert {"SAVLA (seed 0)", "SAVLA (seed 1)"} <= t5  # one row per seed, not one overwriting the other


def test_savla_is_compared_against_the_wrapper_and_nothing_else_is(kit):
    """The wrapper (GR00T N1.5 trained on canonical views, the canonicalizer around it at test) is the
    paper's other baseline: SAVLA is paired against it as against the plain baseline; SAVLA's oracle
    is not (it meets SAVLA and the plain baseline), and the wrapper meets the plain baseline."""
    store, k = kit
    grid = dict(angles=(-30.0, 0.0, 30.0), inits=(0, 1))
    learned = dict(canon_mode="learned", canon=k["canon-a"])
    evals = [
        fake_eval(store, k["savla-a"], successes=lambda r: r["init"] == 0, **learned, **grid),
        fake_eval(store, k["groot-a"], successes=lambda r: True, **learned, **grid),
        fake_eval(store, k["groot-raw"], successes=lambda r: r["angle"] == 0, **grid),
        fake_eval(store, k["savla-a"], canon_mode="oracle-view", successes=lambda r: True, **grid),
    ]
    rows = report.merge(store, evals)
    assert [r["method"] for r in rows] == [
        "SAVLA",
        "GR00T N1.5",
        "GR00T N1.5 + canonicalization (full)",
        "SAVLA + true canonical view",
    ]
    comps = {(c["a"], c["b"]): c for c in report.comparisons(rows)}
    assert set(comps) == {
        ("SAVLA", "GR00T N1.5"),
        ("GR00T N1.5 + canonicalization (full)", "GR00T N1.5"),
        ("SAVLA + true canonical view", "GR00T N1.5"),
        ("SAVLA + true canonical view", "SAVLA"),
        ("SAVLA", "GR00T N1.5 + canonicalization (full)"),
    }
    c = comps[("SAVLA", "GR00T N1.5 + canonicalization (full)")]
    assert c["matched"] == 6 and (c["a_successes"], c["b_successes"], c["only_a"], c["only_b"]) == (3, 6, 0, 3)
    assert c["ratio"] == 0.5 and c["paper_ratio"] is None  # the paper gives the wrapper's mean on Goal only
