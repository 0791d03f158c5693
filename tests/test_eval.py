"""`eval`: the front-end guard, init states, argument bounds, resuming after a killed --workers
run, (slow, real LIBERO) episodes that do not depend on what ran before them, and a head exported
whole acting the same in another store."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from evalkit import TINY_EVAL_FLAGS, fake_eval, kit_in, records_of, run_cli
from savla_cli.infra.errors import UserError
from savla_cli.policy.frontend import relation
from savla_cli.infra import provenance
from savla_cli.infra.store import artifact_id
from stages import evaluate
from savla_cli.rollout.runner import PHASES, build_policy, run_one
from savla_cli.rollout.records import episode_problems
from savla_cli.sim.env import scene_seed
from savla_cli.rollout.frontends import training_frontend


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    return kit_in(tmp_path_factory.mktemp("evalkit"))


def one_line_error(args, store, capsys) -> str:
    code, _, err = run_cli([*args, "--data-dir", str(store.root)], capsys)
    assert code == 2 and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    return err.strip()


EVAL = ["eval", *TINY_EVAL_FLAGS]


# ---------------------------------------------------------------------------------- front end


def test_frontend_relation_table():
    R = lambda *a: relation(*a)[0]  # noqa: E731
    # raw-trained heads: raw views match; the canonicalizer around them is the wrapper
    assert R("raw", None, "groot", "none", None) == "matched"
    assert R("raw", None, "savla", "none", None) == "matched"
    assert R("raw", None, "groot", "learned", "c1") == "wrapper"  # GR00T + canonicalization (full)
    assert R("raw", None, "groot", "oracle-view", None) == "oracle"
    # heads trained through canonicalizer X
    for train in ("canonical", "consistent"):
        assert R(train, "x", "savla", "learned", "x") == "matched"
        assert R(train, "x", "savla", "learned", "y") == "mismatch"
        assert R(train, "x", "groot", "learned", "y") == "mismatch"
        assert R(train, "x", "savla", "none", None) == "ablation"  # SAVLA w/o canonicalization
        assert R(train, "x", "groot", "none", None) == "mismatch"  # raw views to a canonical-view baseline
        for mode in ("oracle-angle", "oracle-view"):
            assert R(train, "x", "savla", mode, None) == "oracle"
            assert R(train, "x", "groot", mode, None) == "oracle"
    # consistent training warped by the true angle
    assert R("consistent", None, "savla", "oracle-angle", None) == "matched"
    assert R("consistent", None, "savla", "learned", "c") == "wrapper"
    assert R("consistent", None, "groot", "none", None) == "mismatch"
    assert R("consistent", None, "savla", "none", None) == "ablation"


def test_training_frontend_is_read_from_the_features_provenance(kit):
    store, k = kit
    meta = lambda h: json.loads((h.path / "head.json").read_text())  # noqa: E731
    fe = training_frontend(store, k["groot-a"], meta(k["groot-a"]))
    assert fe["kind"] == "canonical" and fe["canon"] == k["canon-a"].id and fe["features"] == k["feats-a"].id
    fe = training_frontend(store, k["groot-raw"], meta(k["groot-raw"]))
    assert fe["kind"] == "raw" and fe["canon"] is None


def test_eval_refuses_a_frontend_mismatch_in_one_line(kit, capsys):
    store, k = kit
    err = one_line_error([*EVAL, "--head", "groot-a", "--canon-mode", "none"], store, capsys)
    assert "the head was trained on canonical views through canonicalizer canon-a" in err
    assert f"(features {k['feats-a'].id[:12]})" in err and "--canon-mode none feeds raw views" in err
    assert "pass --allow-frontend-mismatch" in err
    for head in ("savla-a", "groot-a"):
        err = one_line_error([*EVAL, "--head", head, "--canon", "canon-b"], store, capsys)
        assert err.startswith("error: --canon:") and "through canonicalizer canon-a" in err
        assert "--canon-mode learned feeds canonical views through canonicalizer canon-b" in err


def _prep(store, head, **kw):
    args = dict(suite="libero_spatial", tasks=[0], rotations=[0.0], episodes_per_angle=1, max_steps=5, n_exec=4)
    args.update(kw)
    return evaluate.prepare(store, head, **args)


def test_named_ablations_need_no_flag_and_the_frontend_is_recorded(kit):
    store, k = kit
    for mode, rel in (
        ("none", "ablation"),
        ("oracle-angle", "oracle"),
        ("oracle-view", "oracle"),
        ("learned", "matched"),
    ):
        p = _prep(store, k["savla-a"], canon_mode=mode)
        assert p.frontend["relation"] == rel and not p.frontend["mismatch_allowed"]
    p = _prep(store, k["groot-raw"], canon_mode="learned", canon=k["canon-b"])  # GR00T + full canonicalization
    assert p.frontend["relation"] == "wrapper" and p.frontend["eval"]["canon"] == k["canon-b"].id
    assert _prep(store, k["groot-raw"], canon_mode="none").frontend["relation"] == "matched"
    p = _prep(store, k["groot-a"], canon_mode="none", allow_frontend_mismatch=True)
    fe = p.frontend
    assert fe["relation"] == "mismatch" and fe["mismatch_allowed"]
    assert fe["train"]["kind"] == "canonical" and fe["eval"]["canon_mode"] == "none"
    assert "allow_frontend_mismatch" not in p.params  # the flag does not change what runs, nor the id


# ---------------------------------------------------------------------------------- init states, bounds


def test_init_states_define_the_episodes_and_enter_params_only_when_not_the_default(kit):
    store, k = kit
    p = _prep(
        store,
        k["groot-raw"],
        canon_mode="none",
        episodes_per_angle=None,
        init_states=[49, 40, 41],
        rotations=[0.0, 30.0],
    )
    assert p.params["init_states"] == [40, 41, 49] and p.params["episodes_per_angle"] == 3
    assert [e.init for e in p.episodes] == [40, 41, 49, 40, 41, 49]
    default = _prep(store, k["groot-raw"], canon_mode="none", episodes_per_angle=3)
    same = _prep(store, k["groot-raw"], canon_mode="none", episodes_per_angle=None, init_states=[0, 1, 2])
    assert "init_states" not in default.params and same.params == default.params  # equal work, equal id
    with pytest.raises(UserError, match="--episodes-per-angle: 2 disagrees with --init-states"):
        _prep(store, k["groot-raw"], canon_mode="none", episodes_per_angle=2, init_states=[0, 1, 2])


def test_the_stage_checks_angles_and_tasks_given_through_the_api(kit):
    store, k = kit
    with pytest.raises(UserError, match="--rotations: angle 1e-07 .* repeats 0.0"):
        _prep(store, k["groot-raw"], canon_mode="none", rotations=[0.0, 1e-7])
    with pytest.raises(UserError, match="--rotations: angle 200 .* outside"):
        _prep(store, k["groot-raw"], canon_mode="none", rotations=[200.0])
    with pytest.raises(UserError, match="--tasks: \\[0, 0\\] repeats a task"):
        _prep(store, k["groot-raw"], canon_mode="none", tasks=[0, 0])
    with pytest.raises(UserError, match="--seeds: give 1-100 distinct seeds"):
        _prep(store, k["groot-raw"], canon_mode="none", seeds=list(range(101)))


BAD = [
    (["--init-states", "0,3,3"], "--init-states: index 3 is given twice"),
    (["--init-states", "48-50"], "--init-states: index out of range"),
    (["--init-states", ""], "--init-states: empty index list"),
    (["--max-steps", "-5"], "--max-steps: -5 must be in 1-10000"),
    (["--max-steps", "0"], "--max-steps: 0 must be in 1-10000"),
    (["--max-steps", "10001"], "--max-steps: 10001 must be in 1-10000"),
    (["--rotations", "0,0,30.0000001,30"], "--rotations: angle 0.0 in '0,0,30.0000001,30' repeats 0.0"),
    (["--rotations", "30.0000001,30"], "--rotations: angle 30.0 in '30.0000001,30' repeats 30.0000001"),
    (["--rotations", "-190,0"], "--rotations: angle -190 in '-190,0' is outside [-180, 180]"),
    (["--rotations", "-180:180:0.5"], "--rotations: '-180:180:0.5' gives 721 angles; at most 361"),
    (["--rotations", "0:1e12:1e-9"], "at most 361"),
    (["--seeds", "0-100"], "--seeds: '0-100' gives 101 indices; at most 100"),
    (["--tasks", "0-1000000000"], "--tasks: '0-1000000000' is out of range: libero_spatial has 10 tasks (0-9)"),
    (["--tasks", "3,10"], "--tasks: '3,10' is out of range: libero_spatial has 10 tasks (0-9)"),
    (["--episodes-per-angle", "51"], "--episodes-per-angle: must be in 1-50"),
    (["--episodes-per-angle", "0"], "--episodes-per-angle: must be in 1-50"),
]


@pytest.mark.parametrize("extra,message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_eval_bounds_are_one_line_errors(kit, capsys, extra, message):
    store, _ = kit
    args = ["eval", "--head", "groot-raw", "--canon-mode", "none", *TINY_EVAL_FLAGS]
    for j in range(0, len(extra), 2):  # the flag under test replaces the valid one
        if extra[j] in args:
            i = args.index(extra[j])
            del args[i : i + 2]
    if "--init-states" in extra:
        i = args.index("--episodes-per-angle")
        del args[i : i + 2]
    err = one_line_error([*args, *extra], store, capsys)
    assert message in err, err


# ---------------------------------------------------------------------------------- resuming

PHASES_S = {
    "physics": 0.05,
    "reset": 0.02,
    "rendering": 0.01,
    "canonicalizer": 0.0,
    "backbone": 0.007,
    "head": 0.011,
    "other": 0.002,
}  # an episode's phases_s, 0.1 s in all


def _record(ep, success, tag=""):
    return {
        "task": ep.task,
        "angle": ep.angle,
        "seed": ep.seed,
        "init": ep.init,
        "success": success,
        "steps": 5,
        "queries": 2,
        "theta_true_deg": ep.angle,
        "theta_hat_deg_first": 0.0,
        "theta_hat_deg_mean": 0.0,
        "theta_abs_err_deg_mean": abs(ep.angle),
        "actions_sha256": tag,
        "wall_s": 0.1,
        "phases_s": PHASES_S,
    }


def check_profile(p: dict, episodes: int) -> None:
    """metrics.json's profile: every phase, none negative, shares summing to 1."""
    assert p["episodes"] == episodes
    assert set(p["seconds"]) == set(p["fraction"]) == {*PHASES, "other"}
    assert all(v >= 0 for v in p["seconds"].values()) and all(f >= 0 for f in p["fraction"].values())
    assert abs(sum(p["fraction"].values()) - 1) < 1e-9
    assert abs(p["total_s"] - sum(p["seconds"].values())) < 1e-2
    assert p["non_physics_fraction"] == pytest.approx(1 - p["fraction"]["physics"])


def test_rerun_after_a_killed_workers_run_counts_each_episode_once(kit, capsys):
    """A killed `--workers 2` run leaves part files and a partial episodes.jsonl (its last line
    cut) in the build folder; the rerun folds them in, each episode once, and runs the rest."""
    store, k = kit
    head = k["groot-raw"]
    kw = dict(
        suite="libero_spatial",
        tasks=[0],
        rotations=[0.0, 30.0],
        episodes_per_angle=2,
        canon_mode="none",
        max_steps=5,
        n_exec=4,
    )
    p = evaluate.prepare(store, head, **kw)
    eps = p.episodes
    assert len(eps) == 4
    aid = artifact_id(
        evaluate.STAGE,
        evaluate.VERSION,
        p.params,
        {n: a.id for n, a in p.inputs.items()},
        provenance.simulator_versions(),
    )  # eval's ids hash the simulator's versions
    tmp = store.root / evaluate.STAGE / f".tmp-{aid}"
    tmp.mkdir(parents=True)
    first = json.dumps(_record(eps[0], True, "main"))
    (tmp / "episodes.jsonl").write_text(first + "\n" + first[:20])  # the kill cut the second line
    (tmp / "episodes.part0.jsonl").write_text(
        "".join(json.dumps(_record(e, False, "part0")) + "\n" for e in (eps[0], eps[2]))
    )
    (tmp / "episodes.part1.jsonl").write_text(
        "".join(json.dumps(_record(e, False, "part1")) + "\n" for e in (eps[1], eps[3], eps[2]))
    )
    art = evaluate.run(store, head, workers=2, **kw)
    assert art.id == aid and art.manifest["resumed"]
    recs = records_of(art)
    assert art.metrics["episodes"] == len(recs) == 4 and art.metrics["episodes_this_run"] == 0
    assert [(r["angle"], r["init"]) for r in recs] == [(e.angle, e.init) for e in eps]  # plan order
    assert [r["actions_sha256"] for r in recs] == ["main", "part1", "part0", "part1"]  # the first record wins
    assert art.metrics["success"]["successes"] == 1 and "duplicate_records_dropped" not in art.metrics
    assert not list(art.path.glob("episodes.part*")) and not (art.path / ".episodes.jsonl.tmp").exists()
    assert store.verify(art) == [] and episode_problems(art) == []
    assert art.metrics["init_states"] == [0, 1] and art.metrics["frontend"]["relation"] == "matched"
    p = art.metrics["profile"]  # summed over the four folded records' phases_s
    check_profile(p, 4)
    assert p["seconds"]["physics"] == pytest.approx(0.2) and p["fraction"]["physics"] == pytest.approx(0.5)
    assert evaluate.profile([{k: v for k, v in r.items() if k != "phases_s"} for r in recs]) is None  # old records


def test_eval_profile_prints_the_breakdown(capsys):
    from savla_cli.cli.evaluate import print_profile

    eps = evaluate.plan([0], [0.0], [0], 2)
    print_profile({"profile": evaluate.profile([_record(e, True) for e in eps])})
    out = capsys.readouterr().out
    assert "wall time of 2 episode(s), 0.2 s" in out and "outside physics: 50.0 %" in out
    assert all(p in out for p in (*PHASES, "other"))
    print_profile({})  # an eval made before the profile existed
    assert "profile: none recorded" in capsys.readouterr().out


def test_the_phase_timer_splits_wall_time_without_double_counting(monkeypatch):
    import time

    from savla_cli.infra.timing import PhaseTimer

    clock = iter([0.0, 1.0, 1.5, 2.0, 2.25, 3.0])  # made; physics 1.0-1.5; rendering 2.0-2.25; split at 3.0
    monkeypatch.setattr(time, "perf_counter", lambda: next(clock))
    t = PhaseTimer()
    with t("physics"):
        pass
    with t("rendering"):
        pass
    split = t.split(PHASES)
    assert list(split) == [*PHASES, "other"]  # every phase, in order, 0 when never entered
    assert split["physics"] == 0.5 and split["rendering"] == 0.25 and split["head"] == 0.0
    assert split["other"] == 2.25  # the rest of the 3 s


def test_verify_reports_duplicate_episode_keys(kit, capsys):
    from evalkit import fake_eval

    store, k = kit
    art = fake_eval(store, k["groot-raw"], tag="dup")
    assert episode_problems(art) == []
    lines = (art.path / "episodes.jsonl").read_text().splitlines()
    (art.path / "episodes.jsonl").write_text("\n".join([*lines, lines[0]]) + "\n")  # an old run's double count
    (problem,) = episode_problems(art)
    assert problem.startswith("duplicate episodes: 1 record(s)") and "0|0|0|0" in problem
    code, out, _ = run_cli(["verify", art.id[:8], "--data-dir", str(store.root)], capsys)
    assert code == 1 and "duplicate episodes" in out and "changed: episodes.jsonl" in out
    from savla_cli.report import stats

    m = stats.summarize([json.loads(x) for x in (art.path / "episodes.jsonl").read_text().splitlines()])
    assert m["episodes"] == len(lines) and m["duplicate_records_dropped"] == 1  # counted once


# ---------------------------------------------------------------------------------- determinism (LIBERO)


@pytest.mark.slow
def test_an_episode_is_the_same_alone_and_after_another(kit):
    """One real LIBERO-Spatial episode (15 steps, tiny head) alone, then after another episode at
    another angle and init state with numpy's and python's global RNGs disturbed: the same
    executed actions and result; and the fixtures (cabinet, stove) stand where they stood."""
    import random

    from savla_cli.canon.homography import PlaneCamera
    from savla_cli.sim import make_env
    from savla_cli.sim.rotation import RotatedScene

    store, k = kit
    head = k["groot-raw"]
    params = {"suite": "libero_spatial", "canon_mode": "none", "n_exec": 4, "max_steps": 15, "wait_steps": 10}
    policy, meta = build_policy(store, head, "none", None)
    target = evaluate.Episode(task=0, angle=30.0, seed=0, init=3)
    other = evaluate.Episode(task=0, angle=-15.0, seed=1, init=7)
    with make_env("libero_spatial", 0, image_size=int(meta["image_size"]), render=True) as env:
        policy.bind_task(env.instruction, PlaneCamera.from_geometry(env.camera_geometry()), env.c_ws)
        names = [env.sim.model.body_id2name(i) for i in range(env.sim.model.nbody)]
        fixtures = [i for i, n in enumerate(names) if n and ("cabinet" in n or "stove" in n)]
        assert fixtures
        alone = run_one(env, policy, target, params, RotatedScene, None)
        RotatedScene(env, target.angle).reset(target.init, seed=scene_seed("libero_spatial", 0, 3))
        pos_alone = np.array(env.sim.data.xpos[fixtures])
        run_one(env, policy, other, params, RotatedScene, None)
        np.random.rand(17)
        random.random()
        after = run_one(env, policy, target, params, RotatedScene, None)
        RotatedScene(env, 0.0).reset(target.init, seed=scene_seed("libero_spatial", 0, 3))
        pos_after = np.array(env.sim.data.xpos[fixtures])  # another angle: the same scene
        np.random.seed(12345)  # unseeded, the reset would place the fixtures elsewhere
        env.reset(target.init)
        pos_unseeded = np.array(env.sim.data.xpos[fixtures])
    assert alone["steps"] == 15 or alone["success"]
    for key in ("actions_sha256", "success", "steps", "queries"):
        assert alone[key] == after[key], key
    for rec in (alone, after):  # timed phases: none negative, together the episode's wall time
        ph = rec["phases_s"]
        assert set(ph) == {*PHASES, "other"} and all(v >= 0 for v in ph.values())
        assert ph["physics"] > 0 and ph["rendering"] > 0 and ph["head"] > 0
        assert abs(sum(ph.values()) - rec["wall_s"]) < 0.05
    check_profile(evaluate.profile([alone, after]), 2)
    assert np.array_equal(pos_alone, pos_after)
    assert not np.array_equal(pos_alone, pos_unseeded)  # the test would see a reset that ignored the seed


# ---------------------------------------------------------------------------------- whole exports


@pytest.mark.slow
def test_a_whole_export_runs_the_same_head_in_another_store(kit, tmp_path, capsys):
    """`savla export --whole` of a head and its canonicalizer, `savla import` into an empty store:
    the same ids, intact files, no features there, and one real episode acts the same in both
    stores. A data artifact is refused, a damaged export is refused before anything is written."""
    from savla_cli.canon.homography import PlaneCamera
    from savla_cli.sim import make_env
    from savla_cli.sim.rotation import RotatedScene
    from savla_cli.infra.store import Store

    store, k = kit
    out = tmp_path / "exports"
    code, _, err = run_cli(
        ["export", "savla-a", "canon-a", "--whole", "--to", str(out), "--data-dir", str(store.root)], capsys
    )
    assert code == 0, err
    assert (out / "savla-a" / "head.safetensors").is_file() and (out / "savla-a" / "checkpoints").is_dir()
    err = one_line_error(["export", "feats-a", "--whole", "--to", str(tmp_path / "no")], store, capsys)
    assert "features artifacts are rebuilt from their plan, not carried" in err
    other = Store(tmp_path / "other")
    code, text, err = run_cli(["import", str(out), "--data-dir", str(other.root)], capsys)
    assert code == 0, err
    assert text.count("imported") == 2
    head, canon = other.resolve("savla-a"), other.resolve("canon-a")
    assert head.id == k["savla-a"].id and canon.id == k["canon-a"].id
    assert other.verify(head) == [] and other.verify(canon) == [] and not other.artifacts("cache-features")
    code, text, _ = run_cli(["import", str(out / "savla-a"), "--data-dir", str(other.root)], capsys)
    assert code == 0 and "present" in text  # an artifact the store holds is verified and kept
    damaged = tmp_path / "damaged"
    shutil.copytree(out / "savla-a", damaged)
    raw = bytearray((damaged / "head.safetensors").read_bytes())
    raw[-1] ^= 0xFF
    (damaged / "head.safetensors").write_bytes(bytes(raw))
    third = Store(tmp_path / "third")
    err = one_line_error(["import", str(damaged)], third, capsys)
    assert "head.safetensors: its size or sha256 differs" in err and not (third.root / "fit-head").exists()
    # the imported head without its features: their manifests came along (inputs/), so eval and
    # report read the same provenance; the same front end, the same episode
    feats, demos = k["feats-a"], store.get(k["feats-a"].inputs["demos"])
    assert (out / "savla-a" / "inputs" / f"{feats.id}.json").is_file()
    assert other.lookup(feats.id).params == feats.params and other.lookup(demos.id).stage == demos.stage
    assert not other.artifacts("cache-features") and not list(other.artifacts("import-demos"))
    meta = json.loads((head.path / "head.json").read_text())
    assert training_frontend(other, head, meta) == training_frontend(store, k["savla-a"], meta)
    for s in (store, other):
        fake_eval(s, s.resolve("savla-a"), canon_mode="learned", canon=s.resolve("canon-a"), name="ev-whole")
        code, text, err = run_cli(["report", "ev-whole", "--name", "rep-whole", "--data-dir", str(s.root)], capsys)
        assert code == 0, err
    # an eval imported alone: its head, canonicalizer and features known only by their manifests
    code, _, err = run_cli(["export", "ev-whole", "--whole", "--to", str(out), "--data-dir", str(store.root)], capsys)
    assert code == 0, err
    alone = Store(tmp_path / "alone")
    code, _, err = run_cli(["import", str(out / "ev-whole"), "--data-dir", str(alone.root)], capsys)
    assert code == 0, err
    assert not alone.artifacts("fit-head") and alone.lookup(head.id).params == head.params
    code, _, err = run_cli(["report", "ev-whole", "--name", "rep-whole", "--data-dir", str(alone.root)], capsys)
    assert code == 0, err
    reports = [s.resolve("rep-whole") for s in (store, other, alone)]
    assert len({r.id for r in reports}) == 1  # the same inputs, the same report: nothing read differs
    assert len({(r.path / "report.md").read_text() for r in reports}) == 1
    p = evaluate.prepare(
        other, head, suite="libero_spatial", tasks=[0], rotations=[0.0], episodes_per_angle=1, n_exec=4
    )
    assert p.frontend["train"]["kind"] == "canonical" and p.frontend["relation"] == "matched"
    assert p.inputs["canon"].id == canon.id
    params = {"suite": "libero_spatial", "canon_mode": "learned", "n_exec": 4, "max_steps": 10, "wait_steps": 10}
    ep = evaluate.Episode(task=0, angle=15.0, seed=0, init=2)
    records = []
    for s, h, c in ((store, k["savla-a"], k["canon-a"]), (other, head, canon)):
        policy, meta = build_policy(s, h, "learned", c)
        with make_env("libero_spatial", 0, image_size=int(meta["image_size"]), render=True) as env:
            policy.bind_task(env.instruction, PlaneCamera.from_geometry(env.camera_geometry()), env.c_ws)
            records.append(run_one(env, policy, ep, params, RotatedScene, None))
    assert records[0]["actions_sha256"] == records[1]["actions_sha256"]
