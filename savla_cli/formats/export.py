"""An artifact's small results as a folder to commit (`savla export`), and the check that a rebuilt
artifact reproduces such a folder (`savla compare`).

A store holds gigabytes and lives on one machine; its results must outlive it. An export folder
keeps what a reader cites (metrics, episodes, curves, reports), the artifact's id and its manifest
(parameters, inputs, software, and the hash of every file, large ones included). Rebuilding the
same id elsewhere and comparing tells whether the numbers were reproduced, bit for bit where the
stage is deterministic. Execution facts (wall times, rates, threads, resumes) are not results and
are never compared.

A *whole* export (`savla export --whole`, `savla plan --export-whole`) also keeps every other file
of the artifact (weights, checkpoints, videos), so that `savla import` (or `savla plan
--import-from`) puts the very same artifact, verified file by file against its manifest, into
another store: trained heads, canonicalizers, evals and reports outlive the machine that made
them. Demos, re-renders and features (gigabytes, made again from the plan) are never exported whole.

An *in-flight* snapshot (`savla export --in-flight`, `savla plan --snapshot-every`) carries what a
training or an eval still running (or interrupted) has done so far: the store's `.tmp-<id>` folders
of the resumable stages that are not data (fit-head, fit-canon, eval), with their resume states,
under `EXPORT/in-flight/`. `savla import` (and `plan --import-from`) put them back where the store
has neither the finished artifact nor a build of its own, so the same command, once its inputs are
rebuilt under the same ids, resumes from the snapshot instead of from step 0 on another machine.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from savla_cli.infra import provenance
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import (
    ID_LEN,
    MANIFEST,
    METRICS,
    RECIPE,
    RESERVED_DIRS,
    RESTORING,
    Artifact,
    Store,
    check_manifest,
    file_matches,
    id_mismatch,
    is_artifact_id,
    is_execution_key,
    is_temp_name,
    sha256_file,
    swap_in_folder,
)

ID_FILE = "ARTIFACT"  # one line, "<stage>/<id>"
EPISODES = "episodes.jsonl"
SUFFIXES = (".json", ".jsonl", ".md", ".png", ".csv", ".txt")  # what a reader opens; never weights or HDF5
MAX_BYTES = 4 << 20  # one file; an export is committed to git
INPUTS_DIR = "inputs"  # a whole export's <id>.json: the manifests of what its artifact was made from
WHOLE_MAX_BYTES = 128 << 20  # one whole artifact (a CPU-preset head with its checkpoints: ~32 MiB)
DATA_KINDS = ("demos", "features", "rerender")  # rebuilt by their plan, never exported whole
IN_FLIGHT = "in-flight"  # an export folder's snapshots of builds not yet finished
SNAPSHOT = "SNAPSHOT.json"  # in each snapshot: stage, id, when, where, and every file's size and sha256
# The resumable stages whose unfinished builds are worth carrying: hours of training or episodes.
# The data stages' (collect, rerender, cache-features) are gigabytes, rebuilt instead.
CARRIED_STAGES = ("fit-head", "fit-canon", "eval")
_EPISODE_KEY = ("task", "angle", "seed", "init")


def _atomic_folder(dest: Path, fill) -> None:
    """Fill a temporary sibling of `dest`, then swap it in: a reader never sees half an export."""
    tmp = dest.with_name(f".tmp-{dest.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        fill(tmp)
        swap_in_folder(tmp, dest, dest.with_name(f".old-{dest.name}-{os.getpid()}"))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def foreign_files(dest: Path) -> list[str]:
    """The files under an existing `dest` that no export writes: all of them where it has no
    ARTIFACT line (a folder export never made), else those outside the export's shape (its
    ARTIFACT, manifest, top-level result files, inputs/ records and, for a whole export, the files
    its manifest lists). Empty: `dest` may be replaced."""
    if not dest.exists():
        return []
    if not dest.is_dir() or not (dest / ID_FILE).is_file():
        return [dest.name] if not dest.is_dir() else sorted(p.relative_to(dest).as_posix() for p in dest.rglob("*"))
    listed: set[str] = set()
    with contextlib.suppress(OSError, ValueError, UserError, TypeError, AttributeError):
        listed = {f["path"] for f in check_manifest(_load_json(dest / MANIFEST), str(dest))["files"]}
    out = []
    for p in sorted(dest.rglob("*")):
        rel = p.relative_to(dest).as_posix()
        if p.is_dir() or rel in listed or rel in (ID_FILE, MANIFEST):
            continue
        top = "/" not in rel and p.suffix in SUFFIXES
        record = rel.startswith(f"{INPUTS_DIR}/") and rel.count("/") == 1 and rel.endswith(".json")
        if not (top or record):
            out.append(rel)
    return out


def _refuse_foreign(dest: Path, flag: str = "--to") -> None:
    """A one-line UserError where replacing `dest` would delete what export did not write."""
    found = foreign_files(dest)
    if found:
        what = "is not an export folder (no ARTIFACT line)" if not (dest / ID_FILE).is_file() else "holds files"
        raise UserError(
            f"{flag}: {dest} {what}: {', '.join(found[:3])}{', ...' if len(found) > 3 else ''} would be "
            "deleted; move them or choose another folder"
        )


def exported_files(art: Artifact) -> list[Path]:
    """The artifact's top-level files an export keeps: results a reader opens, each under MAX_BYTES."""
    return [
        p
        for p in sorted(art.path.iterdir())
        if p.is_file() and p.suffix in SUFFIXES and p.stat().st_size <= MAX_BYTES and p.name != ID_FILE
    ]


def artifact_bytes(art: Artifact) -> int:
    """The size of every file the artifact's manifest lists."""
    return sum(int(f.get("size", 0)) for f in art.manifest.get("files", []))


def whole_refusal(art: Artifact, max_bytes: int = WHOLE_MAX_BYTES) -> str | None:
    """Why `art` is not exported whole (a data artifact, or too large), or None."""
    if art.kind in DATA_KINDS:
        return f"{art.kind} artifacts are rebuilt from their plan, not carried"
    size = artifact_bytes(art)
    if size > max_bytes:
        return f"it holds {size / 2**20:.0f} MiB, more than the {max_bytes >> 20} MiB a whole export may"
    return None


def export(
    art: Artifact,
    dest: Path,
    *,
    whole: bool = False,
    max_bytes: int = WHOLE_MAX_BYTES,
    store: Store | None = None,
) -> list[str]:
    """Write `art`'s export folder at `dest` (replacing an older one); returns the file names.
    `whole`: every file of the artifact, checked against its manifest's hashes as it is copied, and
    under `inputs/` the manifests of what it was made from that `store` can look up (the features
    and demos of a head: what eval and report read of them, without their data)."""
    if whole:
        why = whole_refusal(art, max_bytes)
        if why:
            raise UserError(
                f"--whole: {art.stage} {art.id[:12]} is not exported whole: {why}; export its small "
                f"results without --whole"
            )
        listed = art.manifest.get("files", [])
        names = [MANIFEST, *(f["path"] for f in listed)]
    else:
        listed = []
        names = [p.name for p in exported_files(art)]
    chain = store.provenance_chain(art) if whole and store is not None else []
    kept = _kept_inputs(dest, art) if whole else {}
    records = {**{m["id"]: json.dumps(m, indent=2, sort_keys=True) + "\n" for m in chain}, **kept}

    def fill(tmp: Path) -> None:
        (tmp / ID_FILE).write_text(f"{art.stage}/{art.id}\n")
        for aid, text in sorted(records.items()):
            (tmp / INPUTS_DIR).mkdir(exist_ok=True)
            (tmp / INPUTS_DIR / f"{aid}.json").write_text(text)
        for n in names:
            (tmp / n).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(art.path / n, tmp / n)
        for f in listed:  # a damaged store file must not be committed as the artifact
            if not file_matches(tmp / f["path"], f):
                raise UserError(
                    f"{art.path / f['path']}: its sha256 differs from the manifest's; the store's copy is "
                    f"damaged (savla verify {art.id[:12]}); rebuild it with --force"
                )

    _refuse_foreign(dest)  # a user's folder of that name is never replaced
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        _atomic_folder(dest, fill)
    except OSError as e:
        raise UserError(f"--to: cannot write {dest} ({e.strerror or e}); choose a writable folder") from None
    return [ID_FILE, *names, *(f"{INPUTS_DIR}/{aid}.json" for aid in sorted(records))]


def _kept_inputs(dest: Path, art: Artifact) -> dict[str, str]:
    """{id: text} of the `inputs/` records an earlier whole export of `art` at `dest` holds. They
    are the manifests of the inputs it was made from; the store may since hold inputs rebuilt under
    the same ids (a lost store rebuilt: other wall times, another host), which must not overwrite
    them. Records that are not an artifact's manifest of their file's id are not kept."""
    try:
        if (dest / ID_FILE).read_text().strip() != f"{art.stage}/{art.id}":
            return {}
        paths = sorted((dest / INPUTS_DIR).glob("*.json"))
    except OSError:
        return {}
    kept = {}
    for p in paths:
        try:
            text = p.read_text()
            ok = is_artifact_id(p.stem) and json.loads(text).get("id") == p.stem
        except (OSError, ValueError, AttributeError):
            ok = False
        if ok:
            kept[p.stem] = text
    return kept


def read_id(folder: Path) -> tuple[str, str]:
    """(stage, id) of an export folder."""
    try:
        stage, _, aid = (folder / ID_FILE).read_text().strip().partition("/")
    except OSError:
        raise UserError(f"{folder}: no {ID_FILE} file; not an export folder (made by 'savla export')") from None
    if not stage or not aid:
        raise UserError(f"{folder / ID_FILE}: expected one line '<stage>/<id>'")
    return stage, aid


def whole_files(folder: Path) -> tuple[dict, list[str]] | None:
    """(manifest, missing paths) of an export folder; None where it holds no manifest."""
    if not (folder / MANIFEST).is_file():
        return None
    m = check_manifest(_load_json(folder / MANIFEST), str(folder / MANIFEST))  # no path leaves the folder
    missing = [f["path"] for f in m["files"] if not (folder / f["path"]).is_file()]
    return m, missing


def is_whole(folder: Path) -> bool:
    """True where the export folder holds every file of its artifact (`export(..., whole=True)`)."""
    found = whole_files(folder) if (folder / ID_FILE).is_file() else None
    return found is not None and not found[1]


_STAGE_NAME = re.compile(r"^[a-z][a-z0-9-]*$")


def _check_identity(folder: Path, stage: str, aid: str, m: dict) -> None:
    """The export's ARTIFACT line names a stage folder and an id the store can hold, and is the
    manifest's own: nothing an import writes can land outside `<store>/<stage>/<id>`."""
    if not _STAGE_NAME.match(stage) or stage in RESERVED_DIRS or not is_artifact_id(aid):
        raise UserError(f"{folder / ID_FILE}: '{stage}/{aid}' is not a stage and an artifact id; export it again")
    if m.get("id") != aid or m.get("stage") != stage:
        raise UserError(
            f"{folder}: {ID_FILE} says {stage}/{aid} but {MANIFEST} says {m.get('stage')}/{m.get('id')}; "
            f"export it again"
        )


def _store_unwritable(store: Store, e: OSError) -> UserError:
    return UserError(f"--data-dir: cannot write to the store {store.root} ({e.strerror or e})")


def _stage_dir(store: Store, stage: str) -> Path:
    """The store's folder of `stage`, made if missing (an import's or a restore's first write)."""
    sdir = store.root / stage
    try:
        sdir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _store_unwritable(store, e) from None
    return sdir


def import_whole(store: Store, folder: Path, *, name: str | None = None) -> tuple[Artifact, str]:
    """Put a whole export's artifact into `store` under `name` (default: the folder's name), and keep
    the manifests of its inputs (`inputs/`, `Store.record_provenance`); returns (artifact,
    "imported" | "present"). The files are checked against the manifest's sizes and sha256, copied
    into the store's temporary folder for that id and checked there again before the folder is
    renamed into place; an existing copy of the same id is kept once verified intact; the store's
    other artifacts are never touched. Nothing is written, the name included, unless every check passes."""
    stage, aid = read_id(folder)
    found = whole_files(folder)
    if found is None:
        raise UserError(f"{folder}: no {MANIFEST}; only a whole export ('savla export --whole') can be imported")
    m, missing = found
    _check_identity(folder, stage, aid, m)
    if why := id_mismatch(m, aid):  # a relabelled export would be a cache hit for another recipe
        raise UserError(f"{folder / MANIFEST} {why}; not imported: export it again from the store that built it")
    if missing:
        raise UserError(
            f"{folder}: not a whole export ({len(missing)} of the artifact's {len(m['files'])} files missing, "
            f"e.g. {missing[0]}); export it with 'savla export --whole' from a store that holds it"
        )
    name = name or folder.name
    store.check_name(name)
    inputs_dir = folder / INPUTS_DIR
    provenance = [
        check_manifest(_load_json(p), str(p))
        for p in (sorted(inputs_dir.glob("*.json")) if inputs_dir.is_dir() else [])
    ]
    for pm in provenance:  # record_provenance checks each again; here, before anything is written
        if why := id_mismatch(pm, str(pm.get("id"))):
            raise UserError(
                f"the provenance manifest of {pm.get('stage')}/{str(pm.get('id'))[:12]} {why}; export it again"
            )

    def damaged(path: Path) -> UserError:
        return UserError(
            f"{path}: its size or sha256 differs from {MANIFEST}'s; the export is damaged, export it again"
        )

    for f in m["files"]:  # the export is checked before the store is touched, the copies again below
        if not file_matches(folder / f["path"], f):
            raise damaged(folder / f["path"])
    sdir = store.root / stage
    final = sdir / aid
    status = "present"
    if not (final / MANIFEST).is_file():
        _stage_dir(store, stage)
        with store.build_lock(stage, aid) as idle:
            if not idle:
                raise UserError(f"{stage}/{aid[:12]} is being built in {store.root} right now; import it later")
            if not (final / MANIFEST).is_file():  # a build may have finished it meanwhile
                tmp = sdir / f".tmp-{aid}"  # an interrupted build of this id: the finished one supersedes it
                if tmp.exists():
                    shutil.rmtree(tmp)
                try:
                    tmp.mkdir()
                    for f in m["files"]:
                        (tmp / f["path"]).parent.mkdir(parents=True, exist_ok=True)
                        shutil.copy2(folder / f["path"], tmp / f["path"])
                        if not file_matches(tmp / f["path"], f):
                            raise damaged(folder / f["path"])
                    shutil.copy2(folder / MANIFEST, tmp / MANIFEST)  # last: a folder with a manifest is whole
                    os.replace(tmp, final)
                    status = "imported"
                except OSError as e:
                    shutil.rmtree(tmp, ignore_errors=True)
                    raise _store_unwritable(store, e) from None
                except BaseException:
                    shutil.rmtree(tmp, ignore_errors=True)
                    raise
    art = store.get(aid)
    if status == "present":
        problems = store.verify(art)
        if problems:
            raise UserError(
                f"{final}: the store's copy of {stage}/{aid[:12]} is damaged ({problems[0]}); remove it "
                f"(savla gc --broken) and import again"
            )
    for pm in provenance:
        store.record_provenance(pm)
    store.set_ref(name, art)
    return art, status


def export_folders(paths: list[Path]) -> list[Path]:
    """Each path is an export folder or a folder of them (one level down), in name order."""
    found = []
    for p in paths:
        if (p / ID_FILE).is_file():
            found.append(p)
        elif p.is_dir():
            found += sorted(c for c in p.iterdir() if (c / ID_FILE).is_file())
        else:
            raise UserError(f"EXPORT: {p} is not a folder; give an export folder or a folder of them")
    if not found:
        raise UserError(f"EXPORT: no export folder (with an {ID_FILE} file) in {', '.join(map(str, paths))}")
    return found


def _same_number(a: float, b: float, rtol: float) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if math.isnan(a) and math.isnan(b):
        return True
    return a == b or abs(a - b) <= rtol * max(abs(a), abs(b))


def diff_json(a: Any, b: Any, *, rtol: float = 0.0, path: str = "") -> list[str]:
    """Where two JSON values differ, as 'path: a != b' lines; execution keys are skipped."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if is_execution_key(str(k)):
                continue
            p = f"{path}.{k}" if path else str(k)
            if k not in a or k not in b:
                out.append(f"{p}: only in the {'export' if k in a else 'store'}")
            else:
                out += diff_json(a[k], b[k], rtol=rtol, path=p)
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} items != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in diff_json(x, y, rtol=rtol, path=f"{path}[{i}]")]
    numbers = (int, float)
    if isinstance(a, numbers) and isinstance(b, numbers):
        return [] if _same_number(a, b, rtol) else [f"{path}: {a} != {b}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def _episodes(path: Path) -> dict[tuple, dict]:
    rows = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if line.strip():
                try:
                    r = json.loads(line)
                    rows[tuple(r.get(k) for k in _EPISODE_KEY)] = r
                except (json.JSONDecodeError, AttributeError):
                    raise UserError(f"{path}:{n}: not a JSON episode record") from None
    return rows


def diff_episodes(exported: Path, rebuilt: Path) -> tuple[int, list[str]]:
    """(episodes matched, differences) of two episodes.jsonl files, matched on (task, angle, seed,
    init); every recorded field but the timings is compared, `actions_sha256` included."""
    a, b = _episodes(exported), _episodes(rebuilt)
    out = [f"episode {k}: only in the {'export' if k in a else 'store'}" for k in sorted(set(a) ^ set(b), key=str)]
    matched = sorted(set(a) & set(b), key=str)
    for k in matched:
        out += diff_json(a[k], b[k], path=f"episode {dict(zip(_EPISODE_KEY, k))}")
    return len(matched), out


def diff_files(exported: dict, rebuilt: dict) -> tuple[int, list[str]]:
    """(files compared, differences) of two manifests' file lists, by path and sha256; metrics and
    episodes, which record wall times, are compared by value instead."""
    fa = {f["path"]: f["sha256"] for f in exported.get("files", [])}
    fb = {f["path"]: f["sha256"] for f in rebuilt.get("files", [])}
    out = [f"file {p}: only in the {'export' if p in fa else 'store'}" for p in sorted(set(fa) ^ set(fb))]
    common = sorted(set(fa) & set(fb) - {METRICS, EPISODES})  # compared by value, their timings left out
    out += [f"file {p}: content differs (sha256)" for p in common if fa[p] != fb[p]]
    return len(common), out


@dataclass
class Comparison:
    """One export folder against the store artifact of the same id."""

    folder: Path
    stage: str
    id: str
    status: str = "same"  # same | differs | missing (no artifact of that id in the store)
    compared: dict = field(default_factory=dict)  # what was compared: metrics, episodes, files
    differences: list[str] = field(default_factory=list)
    # {key: [export's, store's]} of the hosts' CPU, SIMD and BLAS kernels where they differ: not a
    # difference of results, but where a rollout is expected to come out otherwise
    hosts: dict = field(default_factory=dict)

    def as_json(self) -> dict:
        return {
            "folder": str(self.folder),
            "stage": self.stage,
            "id": self.id,
            "status": self.status,
            "compared": self.compared,
            "differences": self.differences,
            "hosts": self.hosts,
        }


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: cannot be read as JSON ({e}); re-export it with 'savla export'") from None


def compare(store: Store, folder: Path, *, rtol: float = 0.0) -> Comparison:
    """Compare an export folder with the store's artifact of the same id: metrics by value (execution
    keys left out), episodes record by record, and, where the export kept the manifest, every file's
    hash (the large files a store holds included)."""
    stage, aid = read_id(folder)
    c = Comparison(folder, stage, aid)
    if not (store.root / stage / aid / MANIFEST).is_file():
        c.status = "missing"
        return c
    art = store.get(aid)
    if (folder / METRICS).is_file():
        d = diff_json(_load_json(folder / METRICS), art.metrics, rtol=rtol)
        c.compared["metrics"] = True
        c.differences += [f"metrics {x}" for x in d]
    if (folder / EPISODES).is_file() and art.file(EPISODES).is_file():
        n, d = diff_episodes(folder / EPISODES, art.file(EPISODES))
        c.compared["episodes"] = n
        c.differences += d
    if (folder / MANIFEST).is_file():
        exported = _load_json(folder / MANIFEST)
        n, d = diff_files(exported, art.manifest)
        c.compared["files"] = n
        c.differences += d
        c.hosts = provenance.host_differences(exported.get("host"), art.manifest.get("host"))
    if c.differences:
        c.status = "differs"
    return c


# --- builds in flight ---------------------------------------------------------------------------
class _KeepOlder(Exception):
    """The new copy of a build is worse than the snapshot already taken of it; keep that one."""


def _in_flight_builds(store: Store) -> list[tuple[str, str, Path]]:
    """(stage, id, folder) of every unfinished build of the carried stages in `store`."""
    found = []
    for stage in CARRIED_STAGES:
        sdir = store.root / stage
        try:
            entries = sorted(sdir.iterdir()) if sdir.is_dir() else []
        except OSError:
            continue
        for tmp in entries:
            aid = tmp.name[len(".tmp-") :]
            if tmp.name.startswith(".tmp-") and is_artifact_id(aid) and tmp.is_dir():
                if not (sdir / aid / MANIFEST).is_file():  # not finished meanwhile
                    found.append((stage, aid, tmp))
    return found


def _build_files(src: Path) -> list[Path]:
    """The files of a build folder, temporary names left out; a folder that vanishes as it is
    walked (a part folded in, the build landing) is skipped, not an error."""
    out = []
    for dirpath, _, names in os.walk(src):
        out += [Path(dirpath) / n for n in names if not is_temp_name(n)]
    return sorted(out)


def _is_resume(rel: str) -> bool:
    return "/" not in rel and rel.startswith("resume")


def _copy_build(src: Path, dest: Path) -> list[dict]:
    """Copy the build folder `src` into `dest`, its resume states first and then every other file,
    listed afresh after them: a resume state is replaced whole (written to a temporary name, then
    renamed) and every checkpoint up to its step is written before it, so the copy holds every file
    the copied resume state needs; files written later (a newer checkpoint, more episodes) are
    redone on resume. Returns the files' entries; FileNotFoundError where `src` went away."""
    entries: list[dict] = []

    def copy(p: Path) -> None:
        rel = p.relative_to(src).as_posix()
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        try:
            shutil.copy2(p, dest / rel)
        except FileNotFoundError:
            if not src.is_dir():
                raise
            return  # removed as it was copied (a part folded in): what it held is elsewhere or redone
        entries.append({"path": rel, "size": (dest / rel).stat().st_size, "sha256": sha256_file(dest / rel)})

    first = [p for p in _build_files(src) if _is_resume(p.relative_to(src).as_posix())]
    for p in first:
        copy(p)
    for p in _build_files(src):
        if p not in first:
            copy(p)
    if not src.is_dir():
        raise FileNotFoundError(src)
    return entries


def _snapshot_one(src: Path, sub: Path, snap: dict, max_bytes: int) -> dict:
    """Replace the snapshot `sub` of one build by a new copy of `src`; returns files, bytes, status."""
    files = _build_files(src)
    size = 0
    for p in files:
        with contextlib.suppress(FileNotFoundError):
            size += p.stat().st_size
    had = sub / SNAPSHOT
    if size > max_bytes:
        kept = "; kept the older copy" if had.is_file() else ""
        return {"bytes": size, "status": f"left out: {size / 2**20:.0f} MiB, over {max_bytes >> 20} MiB{kept}"}
    if not files:
        return {"status": "nothing saved yet; left out"}
    old_resume = False
    if had.is_file():
        with contextlib.suppress(OSError, ValueError):
            old_resume = any(_is_resume(f.get("path", "")) for f in json.loads(had.read_text()).get("files", []))
    entries: list[dict] = []

    def fill(tmp: Path) -> None:
        entries.extend(_copy_build(src, tmp))
        if old_resume and not any(_is_resume(e["path"]) for e in entries):
            raise _KeepOlder  # a training removes its resume state as it lands: the older copy resumes
        (tmp / SNAPSHOT).write_text(json.dumps(dict(snap, files=entries), indent=2, sort_keys=True) + "\n")

    try:
        _atomic_folder(sub, fill)
    except _KeepOlder:
        return {"status": "holds no resume state now (it is landing); kept the older copy"}
    return {"files": len(entries), "bytes": sum(e["size"] for e in entries), "status": "copied"}


def _foreign_in_flight(root: Path) -> list[str]:
    """Entries of an in-flight/ folder that no snapshot writer made: anything but snapshot
    folders (with SNAPSHOT.json) and the writer's own lock and temporary names."""
    if not root.exists():
        return []
    if not root.is_dir():
        return [root.name]
    out = []
    for p in sorted(root.iterdir()):
        ours = p.name == ".lock" or p.name.startswith((".tmp-", ".old-")) or (p.is_dir() and (p / SNAPSHOT).is_file())
        if not ours:
            out.append(p.name)
    return out


@contextlib.contextmanager
def _export_lock(folder: Path):
    """One snapshot writer at a time in an export folder's in-flight/."""
    with open(folder / ".lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def _snapshot_id(name: str) -> tuple[str, str]:
    """(stage, id) from a snapshot folder's name, `<stage>-<id>`."""
    return name[: -ID_LEN - 1], name[-ID_LEN:]


def snapshot_in_flight(store: Store, dest: Path, *, max_bytes: int = WHOLE_MAX_BYTES) -> list[dict]:
    """Snapshot every unfinished fit-head, fit-canon and eval build in `store` (running or
    interrupted) into `dest/in-flight/<stage>-<id>/`, each with a SNAPSHOT.json listing its files'
    sizes and sha256, and each replaced whole and on its own. A build holding more than `max_bytes`,
    or one changing as it was copied, keeps its older snapshot; the snapshot of a build this store
    has finished is removed (its artifact is exported instead); snapshots of builds this store knows
    nothing of (another machine's, not yet imported) are kept. Returns one record per build: stage,
    id, live (a process was building it), files, bytes, status ("copied", or why not)."""
    root = dest / IN_FLIGHT
    records = []
    foreign = _foreign_in_flight(root)
    if foreign:
        raise UserError(
            f"--to: {root} holds what no snapshot wrote ({', '.join(foreign[:3])}); it would be deleted: "
            "move it or choose another folder"
        )
    try:
        root.mkdir(parents=True, exist_ok=True)
        with _export_lock(root):
            builds = _in_flight_builds(store)
            for stage, aid, src in builds:
                rec = {"stage": stage, "id": aid, "files": 0, "bytes": 0}
                with store.build_lock(stage, aid) as idle:
                    rec["live"] = not idle
                    snap = {"stage": stage, "id": aid, "taken": _now(), "live": not idle, "host": provenance.host()}
                    try:
                        rec.update(_snapshot_one(src, root / f"{stage}-{aid}", snap, max_bytes))
                    except FileNotFoundError:
                        rec["status"] = "changed or finished as it was copied; left out"
                records.append(rec)
            current = {f"{stage}-{aid}" for stage, aid, _ in builds}
            for old in in_flight_snapshots(dest):
                stage, aid = _snapshot_id(old.name)
                if old.name not in current and (store.root / stage / aid / MANIFEST).is_file():
                    shutil.rmtree(old)
                    records.append({"stage": stage, "id": aid, "live": False, "files": 0, "bytes": 0,
                                    "status": "finished in this store; its snapshot removed"})  # fmt: skip
        if not in_flight_snapshots(dest):  # only the lock is left: the folder goes, nothing else
            (root / ".lock").unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                root.rmdir()
    except OSError as e:
        raise UserError(f"--to: cannot write {root} ({e.strerror or e}); choose a writable folder") from None
    return records


def _now() -> str:
    import datetime as dt

    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def in_flight_snapshots(folder: Path) -> list[Path]:
    """The snapshot folders of an export folder's in-flight/ (or of `folder` itself where it is an
    in-flight/ folder or one snapshot), in name order."""
    if (folder / SNAPSHOT).is_file():
        return [folder]
    d = folder if folder.name == IN_FLIGHT else folder / IN_FLIGHT
    try:
        subs = sorted(d.iterdir()) if d.is_dir() else []
    except OSError:
        return []
    return [p for p in subs if p.is_dir() and not p.name.startswith(".") and (p / SNAPSHOT).is_file()]


def _read_snapshot(snap_dir: Path) -> dict:
    where = snap_dir / SNAPSHOT
    try:
        snap = check_manifest(json.loads(where.read_text()), str(where))
    except (OSError, ValueError) as e:
        raise UserError(f"{where}: cannot be read ({e}); take the snapshot again") from None
    stage, aid = snap.get("stage"), snap.get("id")
    if stage not in CARRIED_STAGES or not is_artifact_id(aid):
        raise UserError(f"{where}: '{stage}/{aid}' is not a build savla carries; take the snapshot again")
    return snap


def _same_file(path: Path, entry: dict) -> bool:
    try:
        return file_matches(path, entry)
    except OSError:
        return False


def _check_recipe(snap_dir: Path, stage: str, aid: str) -> None:
    """The snapshot's RECIPE (written by `Store.build` as the build began) is what its id hashes:
    a snapshot relabelled with another recipe's id would resume that recipe from foreign weights."""
    where = snap_dir / RECIPE
    try:
        recipe = json.loads(where.read_text())
    except (OSError, ValueError, RecursionError):
        raise UserError(
            f"{where}: missing or unreadable (a snapshot of savla before recipes were carried, or damaged); "
            "take the snapshot again"
        ) from None
    why = (
        id_mismatch(recipe, aid) if isinstance(recipe, dict) and recipe.get("stage") == stage else "names another stage"
    )
    if why:
        raise UserError(f"{where} {why}; not restored: take the snapshot again from the store that built it")


def restore_in_flight(store: Store, snap_dir: Path) -> tuple[str, str, str]:
    """Put one in-flight snapshot back as the store's unfinished build of its id, where the store
    has neither the finished artifact nor a build of its own; returns (stage, id, status). Only
    then is every file checked against SNAPSHOT.json's sizes and sha256, copied under a temporary
    name, checked again there and the folder renamed into place whole."""
    snap = _read_snapshot(snap_dir)
    stage, aid = snap["stage"], snap["id"]
    sdir = store.root / stage
    if (sdir / aid / MANIFEST).is_file():
        return stage, aid, "finished here already; not restored"
    _stage_dir(store, stage)
    with store.build_lock(stage, aid) as idle:
        if not idle:
            return stage, aid, "being built here right now; kept the store's"
        if (sdir / aid / MANIFEST).is_file():
            return stage, aid, "finished here already; not restored"
        if (sdir / f".tmp-{aid}").exists():
            return stage, aid, "the store has its own unfinished build; kept it"

        def damaged(path: Path) -> UserError:
            return UserError(
                f"{path}: its size or sha256 differs from {SNAPSHOT}'s; the snapshot is damaged, take it again"
            )

        for f in snap["files"]:
            if not _same_file(snap_dir / f["path"], f):
                raise damaged(snap_dir / f["path"])
        _check_recipe(snap_dir, stage, aid)
        staged = sdir / f".tmp-{aid}{RESTORING}"
        shutil.rmtree(staged, ignore_errors=True)
        try:
            staged.mkdir()
            for f in snap["files"]:
                (staged / f["path"]).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(snap_dir / f["path"], staged / f["path"])
                if not _same_file(staged / f["path"], f):  # changed since it was checked
                    raise damaged(snap_dir / f["path"])
            os.replace(staged, sdir / f".tmp-{aid}")
        except OSError as e:
            shutil.rmtree(staged, ignore_errors=True)
            raise _store_unwritable(store, e) from None
        except BaseException:
            shutil.rmtree(staged, ignore_errors=True)
            raise
    return stage, aid, f"restored ({len(snap['files'])} files, taken {snap.get('taken', '?')})"
