"""The artifact store: ids, cache hits, atomic builds, locking, refs, verification, gc."""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path

import pytest

from conftest import cli_result, ok_cli
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import MANIFEST, Store, artifact_id


def _writer(text: str, calls: list | None = None):
    def work(tmp: Path, ctx) -> dict:
        if calls is not None:
            calls.append(ctx.id)
        (tmp / "out.txt").write_text(text)
        return {"chars": len(text)}

    return work


def test_same_inputs_same_id_and_cache_hit(store):
    calls: list = []
    a = store.build("toy", version=1, kind="toy", params={"x": 1}, inputs={}, work=_writer("hi", calls))
    b = store.build("toy", version=1, kind="toy", params={"x": 1}, inputs={}, work=_writer("hi", calls))
    assert a.id == b.id and not a.cached and b.cached
    assert len(calls) == 1
    m = json.loads((a.path / MANIFEST).read_text())
    assert m["params"] == {"x": 1} and m["stage"] == "toy" and m["files"][0]["path"] in ("metrics.json", "out.txt")
    assert {f["path"] for f in m["files"]} == {"metrics.json", "out.txt"}
    assert a.metrics == {"chars": 2}
    c = store.build("toy", version=1, kind="toy", params={"x": 1}, inputs={}, work=_writer("hi", calls), force=True)
    assert c.id == a.id and not c.cached and len(calls) == 2


def test_changed_parameter_version_or_input_gives_new_id(store):
    a = store.build("toy", version=1, kind="toy", params={"x": 1}, inputs={}, work=_writer("a"))
    assert artifact_id("toy", 1, {"x": 2}, {}) != a.id
    assert artifact_id("toy", 2, {"x": 1}, {}) != a.id
    b = store.build("toy", version=1, kind="toy", params={"x": 2}, inputs={}, work=_writer("b"))
    c = store.build("use", version=1, kind="use", params={}, inputs={"src": a}, work=_writer("c"))
    d = store.build("use", version=1, kind="use", params={}, inputs={"src": b}, work=_writer("c"))
    assert len({a.id, b.id, c.id, d.id}) == 4
    assert c.inputs == {"src": a.id}
    # parameter order does not matter: ids hash canonical JSON
    assert artifact_id("t", 1, {"a": 1, "b": 2}, {}) == artifact_id("t", 1, {"b": 2, "a": 1}, {})


def test_exception_leaves_no_complete_looking_artifact(store):
    def work(tmp: Path, ctx):
        (tmp / "half.txt").write_text("half")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        store.build("toy", version=1, kind="toy", params={}, inputs={}, work=work)
    assert store.artifacts() == []
    assert not any(p.name.startswith(".tmp-") for p in (store.root / "toy").iterdir())


def test_resumable_build_gets_its_folder_back(store):
    def fail(tmp: Path, ctx):
        (tmp / "part1").write_text("done")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        store.build("toy", version=1, kind="toy", params={}, inputs={}, work=fail, resumable=True)
    assert store.artifacts() == []
    assert len(store.leftovers()) == 1
    seen = {}

    def finish(tmp: Path, ctx):
        seen["resumed"], seen["part1"] = ctx.resumed, (tmp / "part1").exists()
        (tmp / "part2").write_text("done")

    art = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=finish, resumable=True)
    assert seen == {"resumed": True, "part1": True}
    assert art.manifest["resumed"] is True and store.leftovers() == []


def _slow_build(root: str, out: str) -> None:
    def work(tmp: Path, ctx):
        with open(out, "a") as f:
            f.write("work\n")
        for i in range(5):
            (tmp / f"f{i}").write_text(str(i))
            time.sleep(0.1)
        return {}

    art = Store(root).build("toy", version=1, kind="toy", params={"p": 1}, inputs={}, work=work)
    with open(out, "a") as f:
        f.write(f"done {art.id} {art.cached}\n")


def test_concurrent_builds_of_one_id_end_with_one_intact_artifact(tmp_path):
    root, log = str(tmp_path / "data"), str(tmp_path / "log.txt")
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_slow_build, args=(root, log)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    lines = Path(log).read_text().split("\n")
    assert lines.count("work") == 1  # the second process waited and found the result
    done = [line.split() for line in lines if line.startswith("done")]
    assert len(done) == 2 and done[0][1] == done[1][1]
    assert sorted(d[2] for d in done) == ["False", "True"]
    store = Store(root)
    (art,) = store.artifacts()
    assert store.verify(art) == []


def test_refs_full_ids_and_prefixes_resolve_and_ambiguity_is_reported(store):
    arts = [
        store.build("toy", version=1, kind="toy", params={"i": i}, inputs={}, work=_writer(str(i))) for i in range(40)
    ]
    named = store.build("toy", version=1, kind="toy", params={"i": 0}, inputs={}, work=_writer("0"), name="zero")
    assert named.cached and store.resolve("zero").id == arts[0].id
    assert store.resolve(arts[3].id).id == arts[3].id
    a = arts[5]
    unique = next(n for n in range(6, 21) if sum(x.id.startswith(a.id[:n]) for x in arts) == 1)
    assert store.resolve(a.id[:unique]).id == a.id
    # prefixes shorter than 6 hex characters are refused, even when they are unambiguous
    for short in (a.id[:1], a.id[:5]):
        with pytest.raises(UserError, match="needs at least 6 hex characters \\(names resolve first\\)"):
            store.resolve(short, flag="--demos")
    # a name that looks like a short prefix still resolves as the name
    store.set_ref(a.id[:1], arts[7])
    assert store.resolve(a.id[:1]).id == arts[7].id
    # a 6-character prefix two ids share is ambiguous: two real recipes whose ids share one (a
    # birthday search over the ids' 24-bit prefixes; a copy under a crafted id is broken instead)
    from savla_cli.infra.store import artifact_id

    seen: dict[str, int] = {}
    for i in range(100, 1_000_000):
        p6 = artifact_id("toy", 1, {"i": i}, {})[:6]
        if p6 in seen:
            break
        seen[p6] = i
    for j in (seen[p6], i):
        store.build("toy", version=1, kind="toy", params={"i": j}, inputs={}, work=_writer(str(j)))
    with pytest.raises(UserError, match="ambiguous"):
        store.resolve(p6, flag="--demos")
    with pytest.raises(UserError, match="no artifact named"):
        store.resolve("nosuchthing", flag="--demos")
    with pytest.raises(UserError, match="is a toy artifact"):
        store.resolve("zero", kind="demos", flag="--demos")
    with pytest.raises(UserError, match="--name"):
        store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("x"), name="a/b")


def test_verify_catches_modified_missing_and_unlisted_files(store):
    art = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("hello"))
    assert store.verify(art) == []
    (art.path / "out.txt").write_text("HELLO")
    assert store.verify(art) == ["changed: out.txt"]
    (art.path / "out.txt").unlink()
    (art.path / "extra").write_text("x")
    assert store.verify(art) == ["missing: out.txt", "unlisted: extra"]


def test_gc_finds_leftovers_and_unreferenced(store):
    a = store.build("toy", version=1, kind="toy", params={"a": 1}, inputs={}, work=_writer("a"))
    b = store.build("use", version=1, kind="use", params={}, inputs={"src": a}, work=_writer("b"), name="keep")
    c = store.build("toy", version=1, kind="toy", params={"c": 1}, inputs={}, work=_writer("c"))
    (store.root / "toy" / ".tmp-deadbeef").mkdir()
    assert [p.name for p in store.leftovers()] == [".tmp-deadbeef"]
    assert [x.id for x in store.unreferenced()] == [c.id]  # a is b's input, b is named
    assert b.id in store.refs().values()


# --- interrupted attempts, --force swaps, broken entries, unusable stores -------------------------


def test_resumed_build_drops_the_interrupted_attempts_temp_files(store):
    def killed(tmp: Path, ctx):
        (tmp / "tasks").mkdir()
        (tmp / "tasks" / ".a_demo.hdf5.tmp-4242").write_text("half")  # the writer was killed here
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        store.build("toy", version=1, kind="toy", params={}, inputs={}, work=killed, resumable=True)

    def rerun(tmp: Path, ctx):
        assert ctx.resumed
        (tmp / "tasks" / "a_demo.hdf5").write_text("whole")

    art = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=rerun, resumable=True)
    assert {f["path"] for f in art.manifest["files"]} == {"metrics.json", "tasks/a_demo.hdf5"}
    assert not (art.path / "tasks" / ".a_demo.hdf5.tmp-4242").exists() and store.verify(art) == []


def test_a_build_resumed_on_other_kernels_lists_where_it_began(tmp_path, monkeypatch):
    """A resumable build begun under one BLAS kernel set and finished under another (a machine
    lost mid-build, or OPENBLAS_CORETYPE changed) says so: a warning, and `hosts_before`."""
    from savla_cli.infra import provenance

    said: list[str] = []
    store = Store(tmp_path, warn=said.append)
    here = provenance.host()

    def killed(tmp: Path, ctx):
        (tmp / "part-0").write_text("made elsewhere")
        raise KeyboardInterrupt

    def begun_on(host: dict, version: int):
        """The build killed under `host`, then finished here."""
        monkeypatch.setattr(provenance, "host", lambda: host)
        with pytest.raises(KeyboardInterrupt):
            store.build("toy", version=version, kind="toy", params={}, inputs={}, work=killed, resumable=True)
        monkeypatch.setattr(provenance, "host", lambda: here)
        return store.build(
            "toy", version=version, kind="toy", params={}, inputs={}, work=lambda t, c: None, resumable=True
        )

    elsewhere = {**here, "blas": "SkylakeX" if here.get("blas") != "SkylakeX" else "Haswell"}
    art = begun_on(elsewhere, 1)
    assert art.manifest["hosts_before"] == [json.loads(json.dumps(elsewhere))]
    assert art.manifest["host"] == here and len(said) == 1 and "hosts_before" in said[0]
    assert {f["path"] for f in art.manifest["files"]} == {"metrics.json", "part-0"}  # the record is no file of it
    # begun and finished on one host: nothing to say
    same = begun_on(here, 2)
    assert same.manifest["resumed"] and "hosts_before" not in same.manifest and len(said) == 1
    # another VM of the same CPU and kernels (another kernel build in `platform`): nothing either
    vm = begun_on({**here, "platform": "Linux-another-build"}, 3)
    assert vm.manifest["resumed"] and "hosts_before" not in vm.manifest and len(said) == 1


def test_a_build_resumed_on_inputs_rebuilt_with_other_files_says_so(tmp_path):
    """An input's id names its recipe: rebuilt after a lost store (as another draw) it keeps the id
    but not its files. A resumable build begun on the first and finished on the second warns and
    lists it under inputs_changed; resumed on the same files it says nothing."""
    said: list[str] = []
    store = Store(tmp_path, warn=said.append)
    rebuilds = iter(range(1, 100))

    def timed(text: str):  # each rebuild records another wall time, which is no part of its result
        def work(tmp: Path, ctx) -> dict:
            (tmp / "out.txt").write_text(text)
            return {"chars": len(text), "seconds": float(next(rebuilds)), "per_task": [{"rate_per_s": 1.0 / 3}]}

        return work

    def source(text: str):
        return store.build("src", version=1, kind="toy", params={}, inputs={}, work=timed(text), force=True)

    def killed(tmp: Path, ctx):
        (tmp / "part-0").write_text("from the first draw")
        raise KeyboardInterrupt

    def resumed_on(version: int, first: str, then: str):
        with pytest.raises(KeyboardInterrupt):
            store.build("toy", version=version, kind="toy", params={}, inputs={"src": source(first)}, work=killed,
                        resumable=True)  # fmt: skip
        again = source(then)
        return store.build(
            "toy", version=version, kind="toy", params={}, inputs={"src": again}, work=lambda t, c: None, resumable=True
        )

    art = resumed_on(1, "draw one", "draw two")
    assert art.manifest["inputs_changed"] == ["src"] and len(said) == 1 and "inputs_changed" in said[0]
    assert {f["path"] for f in art.manifest["files"]} == {"metrics.json", "part-0"}  # its record is no file of it
    same = resumed_on(2, "draw one", "draw one")
    assert same.manifest["resumed"] and "inputs_changed" not in same.manifest and len(said) == 1


def test_a_first_form_inputs_record_is_compared_in_its_form_and_then_upgraded(tmp_path):
    """A build begun by an older savla kept one hash of each input's manifest file list; resumed,
    it is compared in that form (it cannot tell timings from results) and rewritten in the new
    form when it matches, so a later resume elsewhere compares results only."""
    from savla_cli.infra.store import INPUTS_SEEN, INPUTS_SEEN_VERSION, _file_list_digest, input_digest

    said: list[str] = []
    store = Store(tmp_path, warn=said.append)
    src = store.build("src", version=1, kind="toy", params={}, inputs={}, work=_writer("one"))

    def killed(tmp: Path, ctx):
        raise KeyboardInterrupt

    def first_form_kept(version: int, digest: str) -> tuple:
        with pytest.raises(KeyboardInterrupt):
            store.build("toy", version=version, kind="toy", params={}, inputs={"src": src}, work=killed, resumable=True)
        (folder,) = [p for p in (store.root / "toy").iterdir() if p.name.startswith(".tmp-")]
        (folder / INPUTS_SEEN).write_text(json.dumps({"src": digest}))  # as an older savla wrote it
        seen = {}

        def look(t: Path, ctx):
            seen.update(json.loads((t / INPUTS_SEEN).read_text()))

        art = store.build("toy", version=version, kind="toy", params={}, inputs={"src": src}, work=look, resumable=True)
        return art, seen

    art, seen = first_form_kept(1, _file_list_digest(src))
    assert "inputs_changed" not in art.manifest and said == []
    assert seen == {"v": INPUTS_SEEN_VERSION, "inputs": {"src": input_digest(src)}}
    art, seen = first_form_kept(2, "0" * 64)  # another draw's file list: flagged, the old record kept
    assert art.manifest["inputs_changed"] == ["src"] and len(said) == 1 and seen == {"src": "0" * 64}


def test_gc_leaves_an_in_flight_restore_alone_while_it_holds_its_lock(store):
    from savla_cli.infra.store import RESTORING

    aid = "cd" * 10
    (store.root / "eval").mkdir(parents=True)
    staged = store.root / "eval" / f".tmp-{aid}{RESTORING}"
    staged.mkdir()
    with store.build_lock("eval", aid) as idle:  # as restore_in_flight holds it while it copies
        assert idle and store.leftovers() == []
    assert store.leftovers() == [staged]  # an interrupted restore is a leftover like any other


def test_verify_flags_temporary_files_listed_or_not(store):
    from savla_cli.infra.store import is_temp_name

    assert all(map(is_temp_name, [".a_demo.hdf5.tmp-12", ".resume.pt.tmp", ".loss.tmp.png", ".episodes.jsonl.tmp"]))
    assert not any(map(is_temp_name, ["a.tmp", "tmp", ".hidden", "metrics.json", ".a.tmpfile"]))
    art = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("x"))
    (art.path / ".out.txt.tmp-7").write_text("half")
    assert store.verify(art) == ["temporary: .out.txt.tmp-7"]
    # an old artifact that listed one in its manifest is flagged too
    m = json.loads((art.path / MANIFEST).read_text())
    m["files"].append({"path": ".out.txt.tmp-7", "size": 4, "sha256": "0" * 64})
    (art.path / MANIFEST).write_text(json.dumps(m))
    (problem,) = store.verify(store.get(art.id))
    assert problem.startswith("temporary: .out.txt.tmp-7")


def _crash_between_swap_renames(store, art) -> Path:
    """What a --force build leaves when killed between its two renames: only `.old-<id>-<pid>`."""
    old = art.path.parent / f".old-{art.id}-999"
    art.path.rename(old)
    return old


def test_gc_restores_a_swapped_out_copy_whose_artifact_is_missing(tmp_path, capsys):

    store = Store(tmp_path / "data")
    art = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("keep me"), name="k")
    old = _crash_between_swap_renames(store, art)
    assert store.old_copies() == [(old, "orphan")] and store.leftovers() == []
    out = ok_cli(["gc", "--yes", "--data-dir", str(store.root)], capsys)
    assert "restored" in out and not old.exists()
    assert (art.path / "out.txt").read_text() == "keep me" and store.verify(store.resolve("k")) == []


def test_gc_removes_a_swapped_out_copy_only_beside_an_artifact_that_verifies(tmp_path, capsys):

    store = Store(tmp_path / "data")
    art = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("v1"))
    old = art.path.parent / f".old-{art.id}-999"
    import shutil

    shutil.copytree(art.path, old)
    (art.path / "out.txt").write_text("tampered")  # the artifact in place does not verify: keep the copy
    assert store.old_copies() == [(old, "unverified")]
    out = ok_cli(["gc", "--yes", "--data-dir", str(store.root)], capsys)
    assert old.exists() and "kept" in out
    (art.path / "out.txt").write_text("v1")
    assert store.old_copies() == [(old, "superseded")]
    out = ok_cli(["gc", "--yes", "--data-dir", str(store.root)], capsys)
    assert not old.exists() and "removed 1 item(s)" in out and store.verify(art) == []


CORRUPTIONS = {
    "manifest not json": (MANIFEST, "{not json"),
    "manifest a list": (MANIFEST, "[1, 2]"),
    "manifest bad files": (MANIFEST, '{"files": [{"path": 3}]}'),
    "manifest not utf-8": (MANIFEST, b"\xff\xfe\x00"),
    "manifest empty": (MANIFEST, ""),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_one_corrupt_manifest_spoils_only_itself(tmp_path, capsys, case):
    store = Store(tmp_path / "data")
    good = store.build("toy", version=1, kind="toy", params={"i": 1}, inputs={}, work=_writer("g"), name="good")
    bad = store.build("toy", version=1, kind="toy", params={"i": 2}, inputs={}, work=_writer("b"), name="bad")
    rel, content = CORRUPTIONS[case]
    p = bad.path / rel
    p.write_bytes(content) if isinstance(content, bytes) else p.write_text(content)
    dd = ["--data-dir", str(store.root)]

    code, out, err = cli_result(["ls", "--json", *dd], capsys)
    assert code == 0 and [r["id"] for r in json.loads(out)] == [good.id]
    assert err.count("\n") == 1 and "warning: skipping broken artifact" in err and str(bad.path) in err
    code, out, err = cli_result(["show", good.id[:8], *dd], capsys)  # a prefix lookup still works
    assert code == 0 and json.loads(out)["manifest"]["params"] == {"i": 1}
    code, out, err = cli_result(["show", "bad", *dd], capsys)
    assert code == 2 and err.count("\n") == 1 and "broken" in err and "Traceback" not in err
    code, out, err = cli_result(["verify", bad.id[:8], *dd], capsys)
    assert code == 1 and "broken artifact" in out
    code, out, err = cli_result(["verify", *dd], capsys)  # the whole store
    assert code == 1 and "broken artifact" in out and "1 artifact(s) checked, 1 with problems" in out
    assert cli_result(["verify", "good", *dd], capsys)[0] == 0
    code, out, err = cli_result(["gc", "--unreferenced", "--yes", *dd], capsys)
    assert code == 0 and bad.path.exists() and "kept broken" in out
    code, out, err = cli_result(["gc", "--broken", "--yes", *dd], capsys)
    assert code == 0 and not bad.path.exists() and good.path.exists()
    # a rebuild of the broken one's id works again (and is no cache hit of the corrupt copy)
    again = store.build("toy", version=1, kind="toy", params={"i": 2}, inputs={}, work=_writer("b"))
    assert not again.cached and store.verify(again) == []


def test_a_broken_artifact_is_rebuilt_not_returned_as_a_cache_hit(store):
    art = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("x"))
    (art.path / MANIFEST).write_text("{")
    again = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("x"))
    assert not again.cached and again.id == art.id and store.verify(again) == []


@pytest.mark.parametrize("content", ["{bad", '{"id": 5}', '{"id": "../../etc"}', "[]"])
def test_a_corrupt_ref_spoils_only_its_name(tmp_path, capsys, content):
    store = Store(tmp_path / "data")
    a = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("a"), name="a")
    (store.root / "refs" / "x").write_text(content)
    dd = ["--data-dir", str(store.root)]
    code, out, err = cli_result(["ls", *dd], capsys)
    assert code == 0 and "refs/x" in err and err.count("\n") == 1
    assert cli_result(["show", a.id[:8], *dd], capsys)[0] == 0
    code, _, err = cli_result(["show", "x", *dd], capsys)
    assert code == 2 and "the name 'x' cannot be used" in err and err.count("\n") == 1
    assert cli_result(["verify", "x", *dd], capsys)[0] == 1
    code, out, err = cli_result(["gc", "--unreferenced", "--yes", *dd], capsys)
    assert code == 0 and "nothing unreferenced removed" in err  # x may have named anything
    code, out, err = cli_result(["gc", "--broken", "--yes", *dd], capsys)
    assert code == 0 and not (store.root / "refs" / "x").exists() and a.path.exists()


def test_corrupt_metrics_gives_one_line_and_verify_catches_it(tmp_path, capsys):
    store = Store(tmp_path / "data")
    art = store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("a"), name="a")
    (art.path / "metrics.json").write_text("{oops")
    dd = ["--data-dir", str(store.root)]
    code, _, err = cli_result(["show", "a", *dd], capsys)
    assert code == 2 and "metrics.json is not valid JSON" in err and err.count("\n") == 1
    code, out, _ = cli_result(["verify", "a", *dd], capsys)
    assert code == 1 and "changed: metrics.json" in out
    assert cli_result(["ls", *dd], capsys)[0] == 0


def test_data_dir_that_is_a_file_or_unwritable_gives_one_line(tmp_path, capsys, monkeypatch, official_files):
    f = tmp_path / "afile"
    f.write_text("x")
    for cmd in (["ls"], ["verify"], ["gc", "--yes"], ["import-demos", str(official_files[0])]):
        code, _, err = cli_result([*cmd, "--data-dir", str(f)], capsys)
        assert code == 2 and "is a file, not a folder" in err and err.count("\n") == 1, (cmd, err)
    code, _, err = cli_result(["import-demos", str(official_files[0]), "--data-dir", str(f / "sub")], capsys)
    assert code == 2 and "cannot write to the store" in err and err.count("\n") == 1, err

    real_mkdir = Path.mkdir

    def denied(self, *a, **k):  # what a read-only store does (the tests may run as root, who may write anywhere)
        if str(self).startswith(str(tmp_path / "ro")):
            raise PermissionError(13, "Permission denied", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", denied)
    code, _, err = cli_result(["import-demos", str(official_files[0]), "--data-dir", str(tmp_path / "ro")], capsys)
    assert code == 2 and "cannot write to the store" in err and "Permission denied" in err, err
    assert err.count("\n") == 1


@pytest.mark.parametrize(
    "name, why",
    [
        ("two\nlines", "a newline"),
        ("tab\there", "a control character"),
        ("é" * 90, "180 bytes in UTF-8"),
        ("a" * 20, "hex characters read as an artifact id"),
        ("deadbeef", "hex characters read as an artifact id"),
        ("..", "a name is no path"),
        ("a\\b", "a name is no path"),
    ],
)
def test_names_are_one_printable_line_bounded_in_bytes_and_never_an_id(store, name, why):
    """Security class 5: a name with a newline forged rows in `ls`, a 90-character multibyte one
    passed the check and failed in the file system, and one equal to an artifact's id shadowed it."""
    with pytest.raises(UserError, match="is not a valid name") as e:
        store.build("toy", version=1, kind="toy", params={}, inputs={}, work=_writer("x"), name=name)
    assert why in str(e.value) and "\n" not in str(e.value)
    assert not (store.root / "toy").exists()  # refused before any work
    store.check_name("deadbeef-run2")  # hex with a word is a name
