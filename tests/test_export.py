"""`savla export` and `savla compare`: a store's small results as a folder to commit, and the check
that a store rebuilt elsewhere reproduces them (metrics by value with timings left out, episodes
record by record, every file's hash)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from conftest import cli_result as run_cli
from conftest import ok_cli
from savla_cli.formats.export import diff_json, in_flight_snapshots, is_execution_key
from savla_cli.infra.store import Store


def test_execution_keys_are_timings_rates_and_counts_of_the_run_not_results():
    for k in ("seconds", "seconds_render", "wall_s", "phases_s", "frames_per_s", "demos_per_hour_with_rendering",
              "s_per_10k_frames", "compute_fraction", "episodes_this_run", "resumed_parts", "threads", "workers",
              "throughput_ratio_vs_bench", "profile"):  # fmt: skip
        assert is_execution_key(k), k
    for k in ("successes", "rate", "steps", "mean_steps", "val_err", "final_val_err", "frames", "episodes", "n",
              "attempts", "ci95", "actions_sha256", "theta_abs_err_deg_mean", "gain"):  # fmt: skip
        assert not is_execution_key(k), k
    a = {"success": {"rate": 0.5, "ci95": [0.2, 0.8]}, "seconds": 10.0, "per_task": {"0": {"wall_s": 1}}}
    b = {"success": {"rate": 0.5, "ci95": [0.2, 0.81]}, "seconds": 99.0, "per_task": {"0": {"wall_s": 7}}, "x": 1}
    assert diff_json(a, b) == ["success.ci95[1]: 0.8 != 0.81", "x: only in the store"]
    assert diff_json(a, b, rtol=0.02) == ["x: only in the store"]
    assert diff_json({"k": True}, {"k": 1}) == ["k: True != 1"]  # a flag is not a count


def test_a_rebuilt_import_reproduces_its_export_file_by_file(tmp_path, official_files, capsys):
    one, two = ["--data-dir", str(tmp_path / "one")], ["--data-dir", str(tmp_path / "two")]
    ok_cli(["import-demos", *map(str, official_files), *one, "--name", "demos"], capsys)
    out = ok_cli(["export", "demos", "--to", str(tmp_path / "exp"), *one], capsys)
    folder = tmp_path / "exp" / "demos"
    assert "-> " in out and sorted(p.name for p in folder.iterdir()) == [
        "ARTIFACT",
        "index.json",
        "manifest.json",
        "metrics.json",
    ]
    stage, aid = (folder / "ARTIFACT").read_text().split("/")
    assert stage == "import-demos" and (tmp_path / "one" / stage / aid.strip()).is_dir()
    manifest = json.loads((folder / "manifest.json").read_text())
    assert any(f["path"].endswith(".hdf5") for f in manifest["files"])  # hashed, not copied

    code, out, _ = run_cli(["compare", str(tmp_path / "exp"), *two], capsys)  # nothing rebuilt yet
    assert code == 0 and "missing" in out and "0 same, 0 differs, 1 missing" in out
    ok_cli(["import-demos", *map(str, official_files), *two], capsys)  # the same id, built again
    res = json.loads(ok_cli(["compare", str(folder), "--json", *two], capsys))
    assert [r["status"] for r in res] == ["same"] and res[0]["differences"] == []
    assert (
        res[0]["compared"]["metrics"] is True and res[0]["compared"]["files"] == len(manifest["files"]) - 1
    )  # all but metrics.json


def _eval_like(root, records, seconds):
    """A store artifact with an episodes file and metrics, made by the store's own build."""

    def work(tmp, ctx):
        (tmp / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        (tmp / "weights.bin").write_bytes(b"\0" * 64)  # stays in the store: not an export suffix
        return {"success": {"successes": sum(r["success"] for r in records)}, "seconds": seconds}

    return Store(root).build("eval", version=1, kind="eval", params={"p": 1}, inputs={}, work=work, name="ev")


def test_compare_names_each_changed_episode_and_ignores_timings(tmp_path, capsys):
    rec = [
        {"task": t, "angle": a, "seed": 0, "init": 0, "success": t == 0, "actions_sha256": f"{t}{a}", "wall_s": 1.0}
        for t in (0, 1)
        for a in (-5.0, 5.0)
    ]
    art = _eval_like(tmp_path / "one", rec, seconds=10.0)
    ok_cli(["export", "ev", "--to", str(tmp_path / "exp"), "--data-dir", str(tmp_path / "one")], capsys)
    assert (tmp_path / "exp" / "ev" / "episodes.jsonl").is_file() and not (
        tmp_path / "exp" / "ev" / "weights.bin"
    ).exists()

    same = [dict(r, wall_s=9.9) for r in rec]  # another machine's timings: still the same result
    again = _eval_like(tmp_path / "two", same, seconds=55.0)
    assert again.id == art.id
    code, out, _ = run_cli(["compare", str(tmp_path / "exp"), "--json", "--data-dir", str(tmp_path / "two")], capsys)
    (r,) = json.loads(out)
    assert code == 0 and r["status"] == "same" and r["compared"] == {"metrics": True, "episodes": 4, "files": 1}

    changed = [dict(r, actions_sha256="x") if (r["task"], r["angle"]) == (1, 5.0) else r for r in rec]
    _eval_like(tmp_path / "three", changed, seconds=10.0)
    code, out, _ = run_cli(["compare", str(tmp_path / "exp"), "--json", "--data-dir", str(tmp_path / "three")], capsys)
    (r,) = json.loads(out)
    assert code == 1 and r["status"] == "differs"
    assert "episode {'task': 1, 'angle': 5.0, 'seed': 0, 'init': 0}.actions_sha256: '15.0' != 'x'" in r["differences"]
    assert len(r["differences"]) == 1


def test_compare_says_when_the_export_was_made_on_other_kernels(tmp_path, capsys):
    rec = [{"task": 0, "angle": 0.0, "seed": 0, "init": 0, "success": True, "actions_sha256": "a"}]
    art = _eval_like(tmp_path / "one", rec, seconds=1.0)
    ok_cli(["export", "ev", "--to", str(tmp_path / "exp"), "--data-dir", str(tmp_path / "one")], capsys)
    code, out, _ = run_cli(["compare", str(tmp_path / "exp"), "--json", "--data-dir", str(tmp_path / "one")], capsys)
    assert code == 0 and json.loads(out)[0]["hosts"] == {}  # one host: nothing to say
    path = tmp_path / "exp" / "ev" / "manifest.json"
    m = json.loads(path.read_text())
    here = art.manifest["host"]["blas"]
    m["host"] = {**m["host"], "blas": "SkylakeX" if here != "SkylakeX" else "Haswell"}
    del m["host"]["simd"]  # an older manifest without a key says nothing about it
    path.write_text(json.dumps(m))
    code, out, _ = run_cli(["compare", str(tmp_path / "exp"), "--json", "--data-dir", str(tmp_path / "one")], capsys)
    (r,) = json.loads(out)
    assert code == 0 and r["status"] == "same" and r["hosts"] == {"blas": [m["host"]["blas"], here]}
    code, out, _ = run_cli(["compare", str(tmp_path / "exp"), "--data-dir", str(tmp_path / "one")], capsys)
    assert code == 0 and f"blas {m['host']['blas']} there, {here} here" in " ".join(out.split())


def test_export_replaces_an_older_export_whole(tmp_path, capsys):
    rec = [{"task": 0, "angle": 0.0, "seed": 0, "init": 0, "success": True}]
    _eval_like(tmp_path / "one", rec, seconds=1.0)
    old = tmp_path / "exp" / "ev"
    old.mkdir(parents=True)
    (old / "ARTIFACT").write_text("eval/" + "0" * 20 + "\n")  # an older export, of another build
    (old / "stale.png").write_bytes(b"x")
    ok_cli(["export", "ev", "--to", str(tmp_path / "exp"), "--data-dir", str(tmp_path / "one")], capsys)
    assert not (old / "stale.png").exists() and (old / "ARTIFACT").is_file()
    assert [p.name for p in (tmp_path / "exp").iterdir()] == ["ev"]  # no temporary folder left


def test_export_never_replaces_what_export_did_not_write(tmp_path, capsys):
    """Security class 7: `export NAME --to DIR` replaced DIR/NAME whole whatever it held, and
    `export --in-flight` deleted DIR/in-flight/; a folder export did not write (or a file added to
    one) is refused in one line and left as it was."""
    rec = [{"task": 0, "angle": 0.0, "seed": 0, "init": 0, "success": True}]
    _eval_like(tmp_path / "one", rec, seconds=1.0)
    data = ["--data-dir", str(tmp_path / "one")]
    mine = tmp_path / "exp" / "ev"
    mine.mkdir(parents=True)
    (mine / "thesis.tex").write_text("three years")
    code, _, err = run_cli(["export", "ev", "--to", str(tmp_path / "exp"), *data], capsys)
    assert code == 2 and "is not an export folder (no ARTIFACT line): thesis.tex" in err
    assert len(err.strip().splitlines()) == 1 and (mine / "thesis.tex").read_text() == "three years"
    (mine / "thesis.tex").unlink()
    ok_cli(["export", "ev", "--to", str(tmp_path / "exp"), *data], capsys)
    (mine / "checkpoints").mkdir()
    (mine / "checkpoints" / "mine.bin").write_bytes(b"1")  # added to an export by hand
    code, _, err = run_cli(["export", "ev", "--to", str(tmp_path / "exp"), *data], capsys)
    assert code == 2 and "holds files: checkpoints/mine.bin would be deleted" in err
    assert (mine / "checkpoints" / "mine.bin").is_file()
    flight = tmp_path / "exp2" / "in-flight"
    flight.mkdir(parents=True)
    (flight / "notes.txt").write_text("keep")
    code, _, err = run_cli(["export", "--in-flight", "--to", str(tmp_path / "exp2"), *data], capsys)
    assert code == 2 and "holds what no snapshot wrote (notes.txt)" in err and (flight / "notes.txt").is_file()


def test_a_whole_export_done_again_keeps_the_input_records_it_was_made_from(tmp_path):
    """`inputs/` holds the manifests of what an artifact was made from. Exported again after its
    inputs were rebuilt under the same ids (a lost store: other wall times, another host), it keeps
    the first records; a record that is not its file's manifest is made again from the store."""
    from savla_cli.formats.export import export

    store = Store(tmp_path / "store")
    walls = iter([1.0, 2.0])

    def source():
        def work(tmp: Path, ctx) -> dict:
            (tmp / "data.bin").write_bytes(b"same bytes")
            return {"seconds": next(walls)}

        return store.build("src", version=1, kind="toy", params={}, inputs={}, work=work, force=True)

    def head(tmp: Path, ctx) -> dict:
        (tmp / "head.json").write_text("{}")
        return {}

    src = source()
    art = store.build("toy", version=1, kind="toy", params={}, inputs={"src": src}, work=head)
    dest = tmp_path / "exp" / "toy"
    assert export(art, dest, whole=True, store=store)[-1] == f"inputs/{src.id}.json"
    record = dest / "inputs" / f"{src.id}.json"
    first = record.read_text()
    assert json.loads(first)["wall_s"] == src.manifest["wall_s"]
    again = source()  # the same id, rebuilt
    assert again.id == src.id and store.get(src.id).manifest != json.loads(first)
    export(art, dest, whole=True, store=store)
    assert record.read_text() == first
    record.write_text(json.dumps({"id": "not this one"}))
    export(art, dest, whole=True, store=store)
    assert json.loads(record.read_text()) == store.get(src.id).manifest
    other = tmp_path / "exp" / "other"  # another artifact's folder at that path: nothing of it kept
    shutil.copytree(dest, other)
    (other / "ARTIFACT").write_text(f"toy/{'ab' * 10}\n")
    (other / "inputs" / f"{src.id}.json").write_text(first)
    export(art, other, whole=True, store=store)
    assert json.loads((other / "inputs" / f"{src.id}.json").read_text()) == store.get(src.id).manifest


@pytest.mark.parametrize(
    "args,message",
    [
        (["export", "nope", "--to", "x"], "REF: no artifact named or with id prefix 'nope'"),
        (["compare", "{tmp}"], "EXPORT: no export folder (with an ARTIFACT file) in"),
        (["compare", "{tmp}/no-such"], "EXPORT: {tmp}/no-such is not a folder"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, args, message):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    code, _, err = run_cli([*args, "--data-dir", str(tmp_path / "d")], capsys)
    assert code == 2 and message.replace("{tmp}", str(tmp_path)) in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_import_takes_whole_exports_only_and_never_writes_outside_the_store(tmp_path, capsys):
    """A small export is not an artifact: import refuses it; a whole one round-trips; a manifest
    whose file path leaves the folder, or an ARTIFACT line that is not the manifest's, is refused
    before anything is written."""
    rec = [{"task": 0, "angle": 0.0, "seed": 0, "init": 0, "success": True}]
    art = _eval_like(tmp_path / "one", rec, seconds=1.0)
    small, whole = tmp_path / "small", tmp_path / "whole"
    ok_cli(["export", "ev", "--to", str(small), "--data-dir", str(tmp_path / "one")], capsys)
    ok_cli(["export", "ev", "--whole", "--to", str(whole), "--data-dir", str(tmp_path / "one")], capsys)
    assert (whole / "ev" / "weights.bin").is_file() and not (small / "ev" / "weights.bin").exists()

    def refused(folder, message):
        code, _, err = run_cli(["import", str(folder), "--data-dir", str(tmp_path / "two")], capsys)
        assert code == 2 and message in err, err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert not (tmp_path / "two" / "eval").exists()

    refused(small / "ev", "not a whole export (1 of the artifact's")
    refused(small, "none of the 1 export folders is whole")
    evil = tmp_path / "evil" / "ev"
    shutil.copytree(whole / "ev", evil)
    m = json.loads((evil / "manifest.json").read_text())
    m["files"][0]["path"] = "../../outside.bin"
    (evil / "manifest.json").write_text(json.dumps(m))
    refused(evil, "has a malformed 'files' entry")
    (evil / "manifest.json").write_text((whole / "ev" / "manifest.json").read_text())
    (evil / "ARTIFACT").write_text("eval/" + "0" * 20 + "\n")
    refused(evil, "but manifest.json says eval/")
    good = json.loads((whole / "ev" / "manifest.json").read_text())
    for stage, aid in (("..", "escaped"), ("refs", art.id), ("eval", "../x")):  # agreeing, but not a store path
        (evil / "ARTIFACT").write_text(f"{stage}/{aid}\n")
        (evil / "manifest.json").write_text(json.dumps(dict(good, stage=stage, id=aid)))
        refused(evil, "is not a stage and an artifact id")
    assert not (tmp_path / "escaped").exists() and not (tmp_path / "two").exists()
    out = ok_cli(["import", str(whole), "--data-dir", str(tmp_path / "two")], capsys)
    assert f"eval {art.id[:12]} imported as ev" in out
    two = Store(tmp_path / "two")
    assert two.resolve("ev").id == art.id and two.verify(two.resolve("ev")) == []
    assert "present" in ok_cli(["import", str(whole / "ev"), "--data-dir", str(tmp_path / "two")], capsys)


def _tiny_features(root, official):
    """A store at `root` with the tiny backbone's features of one official demo file: built the same
    way in each store, so with the same id (what a plan rebuilds on another machine)."""
    from conftest import plane_camera
    from evalkit import C_WS
    from stages import cache_features, import_demos

    store = Store(root)
    demos = import_demos.run(store, [official])
    geometry = [{"c_ws": C_WS, "camera": plane_camera(16, C_WS).to_dict()}]
    feats = cache_features.run(
        store, demos, backbone="tiny", geometry=geometry, rows_per_part=8, batch_size=4, progress=False, bench_batches=1
    )
    return store, feats


def test_an_interrupted_training_resumes_in_another_store_from_its_in_flight_snapshot(tmp_path, capsys, monkeypatch):
    """`export --in-flight` carries an unfinished fit-head (its resume state and checkpoints);
    `import` puts it back in a store whose features were rebuilt under the same id, where the same
    command resumes at its last saved step and ends with the uninterrupted run's weights."""
    import torch

    from conftest import make_official_file
    from evalkit import TINY
    from savla_cli.policy.heads_io import load_head
    from stages import fit_head

    (tmp_path / "off").mkdir()
    official = make_official_file(tmp_path / "off" / "a_demo.hdf5", demos=2, steps=6, seed=1)
    tc = fit_head.TrainConfig(steps=12, batch=4, save_every=4, checkpoints=[4])
    train, seen = fit_head.train, []

    def stopped_at_10(*args, **kw):
        def on_step(step, loss):
            seen.append(step)
            if step == 10:  # after the resume state of step 8: steps 9-10 are redone
                raise KeyboardInterrupt

        return train(*args, on_step=on_step, **kw)

    a, feats_a = _tiny_features(tmp_path / "a", official)
    monkeypatch.setattr(fit_head, "train", stopped_at_10)
    with pytest.raises(KeyboardInterrupt):
        fit_head.run(a, feats_a, head="savla", config=TINY, train_config=tc, progress=False)
    exp = tmp_path / "exp"
    out = ok_cli(["export", "--in-flight", "--to", str(exp), "--data-dir", str(tmp_path / "a")], capsys)
    assert "fit-head" in out and "interrupted" in out and "1 unfinished build(s)" in out
    (snap,) = in_flight_snapshots(exp)
    record = json.loads((snap / "SNAPSHOT.json").read_text())
    paths = [f["path"] for f in record["files"]]
    assert paths[0] == "resume.safetensors" and any(p.startswith("checkpoints/step_0000004/") for p in paths)
    assert record["stage"] == "fit-head" and record["live"] is False and record["host"]["blas"]

    b, feats_b = _tiny_features(tmp_path / "b", official)  # "another machine": inputs rebuilt, same ids
    assert feats_b.id == feats_a.id
    code, _, err = run_cli(["import", str(exp), str(tmp_path / "typo"), "--data-dir", str(tmp_path / "b")], capsys)
    assert code == 2 and "typo is not a folder" in err and not (tmp_path / "b" / "fit-head").exists()
    out = ok_cli(["import", str(exp), "--data-dir", str(tmp_path / "b")], capsys)
    assert f"in flight: fit-head {record['id'][:12]} restored (" in out
    seen.clear()
    monkeypatch.setattr(fit_head, "train", lambda *a_, **kw: train(*a_, on_step=lambda s, _: seen.append(s), **kw))
    resumed = fit_head.run(b, feats_b, head="savla", config=TINY, train_config=tc, progress=False)
    assert seen[0] == 9 and resumed.id == record["id"]  # from step 8, not from 0
    monkeypatch.setattr(fit_head, "train", train)
    c, feats_c = _tiny_features(tmp_path / "c", official)
    full = fit_head.run(c, feats_c, head="savla", config=TINY, train_config=tc, progress=False)
    assert full.id == resumed.id
    for ck in (None, "checkpoints/step_0000004"):
        one, _, _ = load_head(resumed.path / ck if ck else resumed.path)
        two, _, _ = load_head(full.path / ck if ck else full.path)
        assert all(torch.equal(p, q) for p, q in zip(one.state_dict().values(), two.state_dict().values()))
    out = ok_cli(["import", str(exp), "--data-dir", str(tmp_path / "b")], capsys)
    assert "finished here already; not restored" in out

    # a store with its own unfinished build of that id keeps it; a damaged snapshot is refused whole
    (tmp_path / "d" / "fit-head" / f".tmp-{record['id']}").mkdir(parents=True)
    out = ok_cli(["import", str(exp), "--data-dir", str(tmp_path / "d")], capsys)
    assert "the store has its own unfinished build; kept it" in out
    with open(snap / "resume.safetensors", "r+b") as f:
        f.seek(100)
        f.write(b"\0\1\2")
    code, _, err = run_cli(["import", str(exp), "--data-dir", str(tmp_path / "e")], capsys)
    assert code == 2 and "resume.safetensors: its size or sha256 differs from SNAPSHOT.json's" in err
    assert len(err.strip().splitlines()) == 1 and not list((tmp_path / "e" / "fit-head").glob(".tmp-*"))
    # nothing left in flight: a new snapshot removes the old one
    out = ok_cli(["export", "--in-flight", "--to", str(exp), "--data-dir", str(tmp_path / "c")], capsys)
    assert "no unfinished build to snapshot" in out and not (exp / "in-flight").exists()
    code, _, err = run_cli(["export", "--to", str(exp), "--data-dir", str(tmp_path / "c")], capsys)
    assert code == 2 and "give --in-flight" in err


def _interrupted(store, stage: str, files: dict[str, str]):
    """An unfinished resumable build of `stage` in `store` holding `files` (path -> text)."""

    def work(tmp, ctx):
        for rel, text in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_text(text)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        store.build(stage, version=1, kind="x", params=dict(files), inputs={}, work=work, resumable=True)
    (tmp,) = [p for p in (store.root / stage).iterdir() if p.name.startswith(".tmp-")]
    return tmp, tmp.name[len(".tmp-") :]


def test_a_snapshot_never_holds_a_resume_state_without_the_checkpoints_before_it(tmp_path, monkeypatch):
    """A training saves checkpoint N, then its resume state at N. Should both land after the
    snapshot listed the folder and before it copied the resume state, the copy still holds the
    checkpoint: the other files are listed again once the resume states are copied."""
    from savla_cli.formats import export as ex

    store = Store(tmp_path / "s")
    tmp, aid = _interrupted(store, "fit-head", {"resume.pt": "step 4", "checkpoints/step_4/w": "4"})
    copy2, landed = shutil.copy2, []

    def training_goes_on(src, dst, **kw):
        if Path(src).name == "resume.pt" and not landed:
            (tmp / "checkpoints" / "step_8").mkdir()
            (tmp / "checkpoints" / "step_8" / "w").write_text("8")
            (tmp / "resume.pt").write_text("step 8")
            landed.append(1)
        return copy2(src, dst, **kw)

    monkeypatch.setattr(ex.shutil, "copy2", training_goes_on)
    (rec,) = ex.snapshot_in_flight(store, tmp_path / "exp")
    snap = tmp_path / "exp" / "in-flight" / f"fit-head-{aid}"
    assert rec["status"] == "copied" and (snap / "resume.pt").read_text() == "step 8"
    assert (snap / "checkpoints" / "step_8" / "w").read_text() == "8"
    names = [f["path"] for f in json.loads((snap / "SNAPSHOT.json").read_text())["files"]]
    assert names[0] == "resume.pt" and "checkpoints/step_4/w" in names

    # landing, a training removes its resume state: the older snapshot, which has one, is kept
    monkeypatch.setattr(ex.shutil, "copy2", copy2)
    (tmp / "resume.pt").unlink()
    (rec,) = ex.snapshot_in_flight(store, tmp_path / "exp")
    assert rec["status"].startswith("holds no resume state now") and (snap / "resume.pt").read_text() == "step 8"
    # a build that saved nothing yet is left out, the others still snapshotted
    for p in sorted(tmp.rglob("*"), reverse=True):
        p.unlink() if p.is_file() else p.rmdir()
    other, other_id = _interrupted(store, "eval", {"episodes.jsonl": '{"task": 0}\n'})
    recs = {r["stage"]: r["status"] for r in ex.snapshot_in_flight(store, tmp_path / "exp")}
    assert recs == {"fit-head": "nothing saved yet; left out", "eval": "copied"}
    assert (tmp_path / "exp" / "in-flight" / f"eval-{other_id}" / "episodes.jsonl").is_file()
    assert (snap / "resume.pt").is_file()  # the older copy of the one left out stays


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda m: m["files"].append({"path": "../x", "size": 1, "sha256": "0" * 64}), "malformed 'files' entry"),
        (lambda m: m.update(stage="collect"), "is not a build savla carries"),
        (lambda m: m.update(id="../../x"), "is not a build savla carries"),
    ],
)
def test_a_snapshot_that_could_write_outside_its_build_is_refused(tmp_path, capsys, change, message):
    from savla_cli.formats import export as ex

    store = Store(tmp_path / "s")
    _interrupted(store, "eval", {"episodes.jsonl": "{}\n"})
    ex.snapshot_in_flight(store, tmp_path / "exp")
    (snap,) = in_flight_snapshots(tmp_path / "exp")
    m = json.loads((snap / "SNAPSHOT.json").read_text())
    change(m)
    (snap / "SNAPSHOT.json").write_text(json.dumps(m))
    code, _, err = run_cli(["import", str(tmp_path / "exp"), "--data-dir", str(tmp_path / "t")], capsys)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "t" / "eval").exists() and not (tmp_path / "x").exists()


def _build(root, p: int, text: str = "w"):
    def work(tmp, ctx):
        (tmp / "weights.bin").write_text(f"{text}{p}")
        return {"p": p}

    return Store(root).build("eval", version=1, kind="eval", params={"p": p}, inputs={}, work=work, name=f"e{p}")


def test_a_relabelled_or_edited_export_is_refused_and_a_forged_store_entry_is_no_cache_hit(tmp_path, capsys):
    """Security class 2: an id is the hash of its stage, format version, params and inputs, and
    import, provenance records, the cache and verify recompute it (savla before this checked only
    the files' sha256: a relabelled export became another recipe's cache hit, verify said intact)."""
    one = tmp_path / "one"
    x, y = _build(one, 1), _build(one, 2)
    whole = tmp_path / "whole"
    ok_cli(["export", "e1", "--whole", "--to", str(whole), "--data-dir", str(one)], capsys)

    def refused(folder, message):
        code, _, err = run_cli(["import", str(folder), "--data-dir", str(tmp_path / "two")], capsys)
        assert code == 2 and message in err, err
        assert len(err.strip().splitlines()) == 1 and not (tmp_path / "two" / "eval").exists()

    forged = tmp_path / "forged" / "e1"
    shutil.copytree(whole / "e1", forged)
    m = json.loads((forged / "manifest.json").read_text())
    (forged / "ARTIFACT").write_text(f"eval/{y.id}\n")  # x's files under y's recipe id
    (forged / "manifest.json").write_text(json.dumps(dict(m, id=y.id)))
    refused(forged, f"says its id is {y.id[:12]} but its stage, format version, params and inputs hash to {x.id[:12]}")
    (forged / "ARTIFACT").write_text(f"eval/{x.id}\n")  # params that lie under the old id
    (forged / "manifest.json").write_text(json.dumps(dict(m, params={"p": 2})))
    refused(forged, f"says its id is {x.id[:12]} but")
    (forged / "manifest.json").write_text(json.dumps(m))
    inputs = forged / "inputs"
    inputs.mkdir(exist_ok=True)
    ym = json.loads((y.path / "manifest.json").read_text())
    (inputs / f"{y.id}.json").write_text(json.dumps(dict(ym, params={"p": 3})))  # a lying provenance record
    refused(forged, f"the provenance manifest of eval/{y.id[:12]} says its id is")
    shutil.rmtree(inputs)
    assert "imported as e1" in ok_cli(["import", str(forged), "--data-dir", str(tmp_path / "two")], capsys)

    # in the store itself: an entry whose manifest was edited (its files intact) is broken for
    # verify, and the recipe it claims is rebuilt rather than returned
    (y.path / "manifest.json").write_text(json.dumps(dict(ym, params={"p": 9})))
    code, out, _ = run_cli(["verify", "--data-dir", str(one)], capsys)
    out = " ".join(out.split())  # the console wraps long lines at its width
    assert code == 1 and f"broken artifact eval/{y.id}" in out and "relabelled or edited" in out
    again = _build(one, 2, text="v")
    assert not again.cached and (again.path / "weights.bin").read_text() == "v2"
    assert ok_cli(["verify", "--data-dir", str(one)], capsys)


def test_a_relabelled_in_flight_snapshot_is_not_restored(tmp_path, capsys):
    """An in-flight snapshot carries its build's recipe (recipe.json): one moved under another
    recipe's id would resume that recipe from foreign weights, so restoring recomputes the id."""
    from savla_cli.formats import export as ex

    store = Store(tmp_path / "a")
    tmp, aid = _interrupted(store, "fit-head", {"resume.safetensors": "s4"})
    assert json.loads((tmp / "recipe.json").read_text())["id"] == aid
    ex.snapshot_in_flight(store, tmp_path / "exp")
    (snap,) = in_flight_snapshots(tmp_path / "exp")
    other = "1" * 20
    moved = snap.parent / f"fit-head-{other}"
    snap.rename(moved)
    record = json.loads((moved / "SNAPSHOT.json").read_text())
    (moved / "SNAPSHOT.json").write_text(json.dumps(dict(record, id=other)))
    code, _, err = run_cli(["import", str(tmp_path / "exp"), "--data-dir", str(tmp_path / "b")], capsys)
    assert code == 2 and f"says its id is {other[:12]}" in err and len(err.strip().splitlines()) == 1
    assert not list((tmp_path / "b").glob("fit-head/.tmp-*"))
    (moved / "recipe.json").unlink()
    record["files"] = [f for f in record["files"] if f["path"] != "recipe.json"]
    (moved / "SNAPSHOT.json").write_text(json.dumps(dict(record, id=other)))
    code, _, err = run_cli(["import", str(tmp_path / "exp"), "--data-dir", str(tmp_path / "b")], capsys)
    assert code == 2 and "recipe.json: missing or unreadable" in err
