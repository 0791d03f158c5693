"""The content-hashed artifact store through which stages pass their outputs.

Layout under the store root (`data/` by default, `--data-dir` or `SAVLA_DATA` to move it):

    <stage>/<id>/manifest.json   what made it: stage, parameters, input ids, version, files
    <stage>/<id>/metrics.json    the stage's headline numbers
    <stage>/.tmp-<id>/           a build in progress (or an interrupted resumable one)
    <stage>/.lock-<id>           the lock two builders of one id share
    <stage>/.old-<id>-<pid>      the copy a --force build swaps out (gone once the swap is done)
    refs/<name>                  a name given with --name, pointing at an id
    provenance/<id>.json         the manifest of an artifact the store does not hold: an input of an
                                 imported one (`savla import`), read by `lookup` for what made it

An id is a hash of the stage name, its format version, the canonical JSON of its parameters
and the ids of its input artifacts, so equal work gets an equal id and a rerun is a cache hit;
for the stages whose output depends on the simulator also of the simulator's package versions
(`simulator_dependent`). Every manifest records the software it was made with
(`savla_cli.infra.provenance`).
A build writes into `.tmp-<id>` and is renamed into place only when complete: nothing that
has a manifest in `<stage>/<id>/` is ever half-written; temporary files a stage leaves in its
folder (`.<name>.tmp-<pid>` and the like, `is_temp_name`) are dropped before the manifest is made.
One unreadable manifest, metrics file or ref spoils only itself: listings skip it with a warning,
`broken()` reports it. This module knows nothing of any particular stage, nor of how the CLI
shows artifacts (`savla_cli.cli.store_view` formats the rows of `savla ls`).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Callable, Iterator

from savla_cli import __version__
from savla_cli.infra import provenance
from savla_cli.infra.errors import UserError

ID_LEN = 20  # hex characters of sha256 kept in an id (80 bits)
MIN_PREFIX = 6  # hex characters an id prefix needs (a name always resolves first)
MAX_NAME_BYTES = 100  # a name's UTF-8 bytes (a refs/ file name; the file system allows 255)
_HEX = re.compile(r"^[0-9a-f]+$")
MANIFEST = "manifest.json"
METRICS = "metrics.json"
REFS = "refs"
PROVENANCE = "provenance"
PLANS = "plans"  # the plan runner's state and logs (`savla_cli.plans.runner`)
HOSTS = ".hosts.jsonl"  # in a resumable build's temporary folder: the host of each attempt
INPUTS_SEEN = ".inputs.json"  # ... and the digests of its inputs when it began (`input_digest`)
RECIPE = "recipe.json"  # ... and what its id hashes (`recipe_id`): an in-flight snapshot carries it
INPUTS_SEEN_VERSION = 2  # its form: {"v": 2, "inputs": {name: digest}}; the first form was {name: digest}
RESTORING = ".restoring"  # `.tmp-<id>.restoring`: an in-flight snapshot being put back (savla import)
RESERVED_DIRS = (REFS, PROVENANCE, PLANS)  # the store's own folders: never a stage
_SKIP_DIRS = {REFS, PROVENANCE}
# Metric keys that describe how a run went, not what it found: wall times and their shares, rates,
# thread and worker counts, what a resumed run redid. Matched against the last key of a path.
_EXECUTION = re.compile(
    r"^(seconds.*|.*_s|.*_per_s|.*per_hour.*|.*per_10k.*|.*fraction|.*_this_run|resumed.*|threads|workers"
    r"|throughput_ratio.*|raw_bench.*|profile|phases_s|wall_s)$"
)
_TEMP_NAME = re.compile(r"^\.[^/]*\.tmp(-\d+)?(\.[A-Za-z0-9]+)?$")
_OLD_NAME = re.compile(rf"^\.old-([0-9a-f]{{{ID_LEN}}})-\d+$")
_ID = re.compile(rf"^[0-9a-f]{{{ID_LEN}}}$")


def is_execution_key(key: str) -> bool:
    """True for a metric that depends on the machine or the run's history, not on the result."""
    return bool(_EXECUTION.match(key))


def without_execution(value: Any) -> Any:
    """`value` (parsed JSON) with every execution key (`is_execution_key`) left out, at any depth."""
    if isinstance(value, dict):
        return {k: without_execution(v) for k, v in value.items() if not is_execution_key(str(k))}
    if isinstance(value, list):
        return [without_execution(v) for v in value]
    return value


def _file_list_digest(art: Artifact) -> str:
    """The first form of an `INPUTS_SEEN` digest: one hash of the manifest's file list."""
    return hashlib.sha256(canonical_json(art.manifest.get("files", [])).encode()).hexdigest()


def input_digest(art: Artifact) -> str:
    """One hash of what `art` holds as a result: each file's path with its sha256, but its JSON
    files (metrics, progress, indexes) and JSON-lines files (episodes) by value, their execution
    keys left out (`without_execution`), so two builds that differ only in wall times, rates or
    thread counts hash alike."""
    parts = []
    for f in sorted(art.manifest.get("files", []), key=lambda f: f.get("path", "")):
        rel = str(f.get("path", ""))
        value: Any = f.get("sha256")
        if rel.endswith((".json", ".jsonl")):
            try:
                text = (art.path / rel).read_text()
                if rel.endswith(".json"):
                    value = {"json": without_execution(json.loads(text))}
                else:
                    value = {"jsonl": [without_execution(json.loads(x)) for x in text.splitlines() if x.strip()]}
            except (OSError, ValueError):
                pass  # unreadable: its listed hash stands for it
        parts.append([rel, value])
    return hashlib.sha256(canonical_json(parts).encode()).hexdigest()


def is_temp_name(name: str) -> bool:
    """True for the names savla gives files while it writes them (`.x.tmp-123`, `.x.tmp`,
    `.x.tmp.png`): hidden, with `.tmp` before an optional pid and suffix. None belongs in an artifact."""
    return bool(_TEMP_NAME.match(name))


def drop_temp_files(folder: Path) -> list[str]:
    """Remove every temporary file (`is_temp_name`) under `folder`, e.g. the half-written file of
    an interrupted attempt of a resumable build; returns their relative paths."""
    folder = Path(folder)
    gone = []
    for p in sorted(folder.rglob(".*")):
        if p.is_file() and is_temp_name(p.name):
            p.unlink(missing_ok=True)
            gone.append(p.relative_to(folder).as_posix())
    return gone


class _Corrupt(Exception):
    """A store file that cannot be read as what it should be (the message says why)."""


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except UnicodeDecodeError:
        raise _Corrupt("is not UTF-8 text") from None
    except ValueError:
        raise _Corrupt("is not valid JSON") from None
    except OSError as e:
        raise _Corrupt(f"cannot be read ({e.strerror or e})") from None


def is_artifact_id(text: Any) -> bool:
    """True for a full artifact id (`ID_LEN` lowercase hex characters)."""
    return isinstance(text, str) and bool(_ID.match(text))


def file_matches(path: Path, entry: dict) -> bool:
    """True where the file at `path` has the size and sha256 its manifest entry records."""
    return path.is_file() and path.stat().st_size == entry["size"] and sha256_file(path) == entry["sha256"]


def check_manifest(m: Any, where: str) -> dict:
    """`m` as a manifest (a JSON object with params, inputs and a file list whose paths stay inside
    the artifact's folder), or a one-line UserError naming `where`."""
    try:
        return _check_manifest(m)
    except _Corrupt as e:
        raise UserError(f"{where} {e}; not a manifest written by savla") from None


def _check_manifest(m: Any) -> dict:
    if not isinstance(m, dict):
        raise _Corrupt("is not a JSON object")
    for key, typ in (("params", dict), ("inputs", dict), ("files", list)):
        if key in m and not isinstance(m[key], typ):
            raise _Corrupt(f"has a '{key}' that is not a JSON {'object' if typ is dict else 'list'}")
    if "files" not in m:
        raise _Corrupt("lists no files")
    for f in m["files"]:
        if (
            not (
                isinstance(f, dict)
                and isinstance(f.get("path"), str)
                and isinstance(f.get("size"), int)
                and isinstance(f.get("sha256"), str)
            )
            or f["path"].startswith("/")
            or ".." in f["path"].split("/")
        ):
            raise _Corrupt("has a malformed 'files' entry")
    if not all(isinstance(v, str) for v in m.get("inputs", {}).values()):
        raise _Corrupt("has an input id that is not a string")
    return m


@dataclass(frozen=True)
class Broken:
    """A store entry that cannot be read: an artifact folder whose manifest is corrupt, or a ref."""

    path: Path  # the artifact folder or the ref file
    what: str  # "artifact <stage>/<id>" or "name <name>"
    reason: str  # e.g. "manifest.json is not valid JSON"

    def line(self) -> str:
        return f"broken {self.what} ({self.path}): {self.reason}"


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the form that ids are hashed from."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def artifact_id(stage: str, version: int, params: dict, inputs: dict[str, str], simulator: dict | None = None) -> str:
    """The id of the artifact that `stage` at format `version` makes from these params and inputs,
    and, for a stage whose output depends on the simulator, from the simulator's versions
    (`savla_cli.infra.provenance.simulator_versions`; left out of the payload when None, so the ids of
    other stages are what they always were)."""
    body = {"stage": stage, "version": version, "params": params, "inputs": inputs}
    if simulator is not None:
        body["simulator"] = simulator
    payload = canonical_json(body)
    return hashlib.sha256(payload.encode()).hexdigest()[:ID_LEN]


def recipe_id(m: dict) -> str | None:
    """The id that a manifest's (or an in-flight build's `RECIPE`'s) stage, format version, params,
    inputs and simulator versions hash to, as `artifact_id` made it; None where a field is missing
    or cannot be hashed. An id that is not this hash was relabelled or its recipe edited."""
    try:
        sim = m.get("simulator")
        return artifact_id(m["stage"], m["format_version"], m["params"], m["inputs"], sim)
    except (KeyError, TypeError, ValueError, AttributeError):
        return None


def id_mismatch(m: dict, aid: str) -> str | None:
    """Why `aid` is not the id of what manifest `m` says made it, or None where it is."""
    got = recipe_id(m)
    if got == aid:
        return None
    what = f"hash to {got[:12]}" if got else "are incomplete"
    return f"says its id is {aid[:12]} but its stage, format version, params and inputs {what} (relabelled or edited)"


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to a temporary name beside `path`, then rename it into place."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


def swap_in_folder(tmp: Path, final: Path, old: Path) -> None:
    """Put the whole folder `tmp` at `final`. An existing `final` is first renamed to `old` and
    removed once `tmp` is in place, so `final` is never half of either."""
    if final.exists():
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


_GIT: dict[str, str | None] = {}


def git_commit() -> str | None:
    """The commit of the savla checkout, with '+dirty' if it has changes; None outside git."""
    if "commit" not in _GIT:
        here = Path(__file__).resolve().parent
        try:
            sha = subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5, check=True
            ).stdout.strip()
            dirty = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=here,
                capture_output=True,
                text=True,
                timeout=5,
            ).stdout.strip()
            _GIT["commit"] = sha + ("+dirty" if dirty else "")
        except (OSError, subprocess.SubprocessError):
            _GIT["commit"] = None
    return _GIT["commit"]


@dataclass(frozen=True)
class Artifact:
    """A complete artifact in the store."""

    stage: str
    id: str
    path: Path
    manifest: dict = field(repr=False)
    cached: bool = False  # True when `Store.build` found it instead of making it

    @property
    def kind(self) -> str:
        return self.manifest.get("kind", self.stage)

    @property
    def params(self) -> dict:
        return self.manifest.get("params", {})

    @property
    def inputs(self) -> dict[str, str]:
        return self.manifest.get("inputs", {})

    @property
    def metrics(self) -> dict:
        p = self.path / METRICS
        if not p.exists():
            return {}
        try:
            m = _read_json(p)
            if not isinstance(m, dict):
                raise _Corrupt("is not a JSON object")
        except _Corrupt as e:
            raise UserError(
                f"{p} {e}: the artifact is broken; run 'savla verify {self.id[:12]}', then rebuild it with --force"
            ) from None
        return m

    def file(self, rel: str) -> Path:
        return self.path / rel


@dataclass
class BuildContext:
    """What a stage's work function gets besides its temporary folder."""

    store: Store
    stage: str
    id: str
    resumed: bool  # True when an interrupted build's folder was handed back


class Store:
    """A folder of content-hashed artifacts; see the module docstring for the layout."""

    def __init__(
        self,
        root: Path | str | None = None,
        log: Callable[[str], None] | None = None,
        warn: Callable[[str], None] | None = None,
    ):
        root = root if root is not None else os.environ.get("SAVLA_DATA") or "data"
        self.root = Path(root).expanduser().resolve()
        if self.root.exists() and not self.root.is_dir():
            raise UserError(
                f"--data-dir: {self.root} is a file, not a folder; point --data-dir (or SAVLA_DATA) "
                f"at the store's folder (a new one is made where none exists)"
            )
        self.log = log or (lambda msg: None)
        self.warn = warn or self.log  # one line per broken entry, once per Store
        self._warned: set[Path] = set()

    # ---------------------------------------------------------------- reading

    def _read_error(self, e: OSError, path: Path) -> UserError:
        return UserError(
            f"--data-dir: cannot read {path} ({e.strerror or e}); check the store's permissions "
            f"or point --data-dir at another store"
        )

    def _listdir(self, d: Path) -> list[Path]:
        try:
            return sorted(d.iterdir())
        except OSError as e:
            raise self._read_error(e, d) from None

    def _stage_dirs(self) -> Iterator[Path]:
        if not self.root.is_dir():
            return
        for d in self._listdir(self.root):
            if d.is_dir() and not d.name.startswith(".") and d.name not in _SKIP_DIRS:
                yield d

    def _warn_broken(self, b: Broken) -> None:
        if b.path not in self._warned:
            self._warned.add(b.path)
            self.warn(f"skipping {b.line()}; 'savla verify' lists broken entries, 'savla gc --broken' removes them")

    def _scan(self, stage: str | None = None) -> tuple[list[Artifact], list[Broken]]:
        arts, broken = [], []
        for sd in self._stage_dirs():
            if stage is not None and sd.name != stage:
                continue
            for d in self._listdir(sd):
                if d.is_dir() and not d.name.startswith(".") and (d / MANIFEST).is_file():
                    try:
                        arts.append(self._load(sd.name, d))
                    except _Corrupt as e:
                        broken.append(Broken(d, f"artifact {sd.name}/{d.name}", f"{MANIFEST} {e}"))
        return arts, broken

    def artifacts(self, stage: str | None = None) -> list[Artifact]:
        """Every complete artifact (one with a readable manifest), optionally of one stage; a
        broken one is skipped with a warning (see `broken`)."""
        arts, broken = self._scan(stage)
        for b in broken:
            self._warn_broken(b)
        return arts

    def broken(self) -> list[Broken]:
        """Artifacts whose manifest cannot be read and refs that cannot be read, without warnings."""
        return self._scan()[1] + self._ref_scan()[1]

    def _load(self, stage: str, path: Path, cached: bool = False) -> Artifact:
        manifest = _check_manifest(_read_json(path / MANIFEST))
        if manifest.get("stage") != stage or manifest.get("id") != path.name:
            raise _Corrupt(f"names {manifest.get('stage')}/{manifest.get('id')}, not the folder {stage}/{path.name}")
        if why := id_mismatch(manifest, path.name):  # a forged id would make a wrong cache hit
            raise _Corrupt(why)
        return Artifact(stage=stage, id=path.name, path=path, manifest=manifest, cached=cached)

    def _ref_scan(self) -> tuple[dict[str, str], list[Broken]]:
        d = self.root / REFS
        if not d.is_dir():
            return {}, []
        good, bad = {}, []
        for p in self._listdir(d):
            if not p.is_file() or p.name.startswith("."):
                continue
            try:
                ref = _read_json(p)
                if not (isinstance(ref, dict) and isinstance(ref.get("id"), str) and _ID.match(ref["id"])):
                    raise _Corrupt("holds no artifact id")
                good[p.name] = ref["id"]
            except _Corrupt as e:
                bad.append(Broken(p, f"name {p.name}", f"{REFS}/{p.name} {e}"))
        return good, bad

    def refs(self) -> dict[str, str]:
        """Names given with --name, mapped to artifact ids (an unreadable one skipped with a warning)."""
        good, bad = self._ref_scan()
        for b in bad:
            self._warn_broken(b)
        return good

    def names_of(self, artifact_id_: str) -> list[str]:
        return [n for n, i in self.refs().items() if i == artifact_id_]

    def get(self, artifact_id_: str) -> Artifact:
        """The artifact with exactly this id (an input recorded in a manifest)."""
        for sd in self._stage_dirs():
            d = sd / artifact_id_
            if (d / MANIFEST).is_file():
                try:
                    return self._load(sd.name, d)
                except _Corrupt as e:
                    raise UserError(
                        f"{d / MANIFEST} {e}: artifact {artifact_id_} is broken; rebuild it with "
                        f"--force or remove it with 'savla gc --broken'"
                    ) from None
        raise UserError(
            f"artifact {artifact_id_} is missing from the store {self.root}; "
            f"rebuild it or point --data-dir at the store that has it"
        )

    def lookup(self, artifact_id_: str) -> Artifact:
        """The artifact with this id, or, where the store holds only its manifest (the input of an
        imported artifact, `record_provenance`), that manifest as an Artifact without files (`path`
        is the manifest's own file): for what made it (stage, params, inputs), never for its data."""
        if not is_artifact_id(artifact_id_):
            raise UserError(f"artifact id '{artifact_id_}' is not a {ID_LEN}-hex id")
        try:
            return self.get(artifact_id_)
        except UserError:
            p = self.root / PROVENANCE / f"{artifact_id_}.json"
            if not p.is_file():
                raise
        try:
            m = _check_manifest(_read_json(p))
        except _Corrupt as e:
            raise UserError(f"{p} {e}: remove it and import again") from None
        return Artifact(stage=str(m.get("stage")), id=artifact_id_, path=p, manifest=m)

    def record_provenance(self, manifest: dict) -> bool:
        """Keep the manifest of an artifact the store does not hold (see `lookup`); False where the
        store holds the artifact itself or the manifest was kept already."""
        try:
            m = _check_manifest(manifest)
        except _Corrupt as e:
            raise UserError(f"a provenance manifest {e}; export it again") from None
        aid = m.get("id")
        if not is_artifact_id(aid) or not isinstance(m.get("stage"), str):
            raise UserError(f"a provenance manifest without a valid id and stage ({aid!r}); export it again")
        if why := id_mismatch(m, aid):
            raise UserError(f"the provenance manifest of {m['stage']}/{aid[:12]} {why}; export it again")
        p = self.root / PROVENANCE / f"{aid}.json"
        if p.is_file() or (self.root / m["stage"] / aid / MANIFEST).is_file():
            return False
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(p, m)
        except OSError as e:
            raise self._write_error(e) from None
        return True

    def provenance_chain(self, art: Artifact) -> list[dict]:
        """The manifests of every input of `art`, and of theirs, that the store can look up."""
        out, seen, todo = [], set(), list(art.inputs.values())
        while todo:
            aid = todo.pop()
            if aid in seen:
                continue
            seen.add(aid)
            try:
                a = self.lookup(aid)
            except UserError:
                continue
            out.append(a.manifest)
            todo += list(a.inputs.values())
        return out

    def resolve(self, ref: str, *, kind: str | tuple[str, ...] | None = None, flag: str = "REF") -> Artifact:
        """An artifact by name, full id or unambiguous id prefix of at least `MIN_PREFIX` hex
        characters, checked to be of `kind`. A name is looked up first."""
        ref = (ref or "").strip()
        if not ref:
            raise UserError(f"{flag}: empty artifact reference; give a name, an id or an id prefix")
        refs, bad_refs = self._ref_scan()
        bad = next((b for b in bad_refs if b.path.name == ref), None)
        if bad is not None:
            raise UserError(
                f"{flag}: the name '{ref}' cannot be used: {bad.path} {bad.reason.split(' ', 1)[1]}; "
                f"give the artifact's id, or set the name again with --name"
            )
        if ref in refs:
            art = self.get(refs[ref])
        else:
            hexdigits = all(c in "0123456789abcdef" for c in ref.lower())
            if hexdigits and len(ref) < MIN_PREFIX:
                raise UserError(
                    f"{flag}: '{ref}' is not a name, and an id prefix needs at least {MIN_PREFIX} hex "
                    f"characters (names resolve first); run 'savla ls' for names and ids"
                )
            arts, broken = self._scan()
            matches = [a for a in arts if a.id.startswith(ref.lower())]
            broken_hits = [b for b in broken if b.path.name.startswith(ref.lower())]
            if broken_hits:
                b = broken_hits[0]
                raise UserError(
                    f"{flag}: '{ref}' matches {b.what}, which is broken ({b.path}/{b.reason}); "
                    f"rebuild it with --force or remove it with 'savla gc --broken'"
                )
            for b in broken:
                self._warn_broken(b)
            if not matches:
                raise UserError(
                    f"{flag}: no artifact named or with id prefix '{ref}' in {self.root}; "
                    f"run 'savla ls' to see what there is"
                )
            if len(matches) > 1:
                cands = ", ".join(f"{a.stage}/{a.id[:12]}" for a in matches[:8])
                more = f" and {len(matches) - 8} more" if len(matches) > 8 else ""
                raise UserError(f"{flag}: id prefix '{ref}' is ambiguous: {cands}{more}; give more characters")
            art = matches[0]
        kinds = (kind,) if isinstance(kind, str) else kind
        if kinds and art.kind not in kinds:
            raise UserError(
                f"{flag}: '{ref}' is a {art.kind} artifact (stage {art.stage}), "
                f"but a {' or '.join(kinds)} artifact is needed"
            )
        return art

    # ---------------------------------------------------------------- writing

    @staticmethod
    def check_name(name: str) -> None:
        """A name is one printable line, a file name inside refs/ (no '/' or '\\', no leading '.'),
        at most MAX_NAME_BYTES in UTF-8 (the file system's limit, not the character count), and
        never a hex string an id or id prefix could be: names resolve first, so such a name would
        shadow an artifact (security class 5)."""
        shown = name.encode("unicode_escape").decode("ascii") if isinstance(name, str) else repr(name)
        why = None
        if not isinstance(name, str) or not name:
            why = "it is empty"
        elif not name.isprintable() or name != name.strip():
            why = "it holds a newline, a control character or leading or trailing spaces"
        elif "/" in name or "\\" in name or name.startswith("."):
            why = "a name is no path: no '/' or '\\', no leading '.'"
        elif len(name.encode("utf-8")) > MAX_NAME_BYTES:
            why = f"it is {len(name.encode('utf-8'))} bytes in UTF-8, more than {MAX_NAME_BYTES}"
        elif len(name) >= MIN_PREFIX and _HEX.match(name):
            why = f"{len(name)} hex characters read as an artifact id or id prefix; add a letter beyond a-f"
        if why:
            raise UserError(f"--name: '{shown}' is not a valid name ({why})")

    def _write_error(self, e: OSError) -> UserError:
        where = e.filename or self.root
        return UserError(
            f"--data-dir: cannot write to the store {self.root} ({e.strerror or e}: {where}); "
            f"make it writable or point --data-dir (or SAVLA_DATA) at a writable folder"
        )

    def set_ref(self, name: str, art: Artifact) -> None:
        self.check_name(name)
        d = self.root / REFS
        try:
            d.mkdir(parents=True, exist_ok=True)
            write_json_atomic(d / name, {"id": art.id, "stage": art.stage})
        except OSError as e:
            raise self._write_error(e) from None

    def _cached(self, stage: str, final: Path) -> Artifact | None:
        """The finished artifact at `final`, or None (none there, or a broken one, which is rebuilt)."""
        if not (final / MANIFEST).is_file():
            return None
        try:
            return self._load(stage, final, cached=True)
        except _Corrupt as e:
            self.warn(f"{final / MANIFEST} {e}: the artifact is broken; rebuilding it")
            return None

    def build(
        self,
        stage: str,
        *,
        version: int,
        kind: str,
        params: dict,
        inputs: dict[str, Artifact],
        work: Callable[[Path, BuildContext], dict | None],
        name: str | None = None,
        force: bool = False,
        resumable: bool = False,
        simulator_dependent: bool = False,
    ) -> Artifact:
        """Return the artifact for (stage, version, params, inputs), making it with `work` if needed.
        With `simulator_dependent` the id also hashes the simulator's versions, so an artifact made
        with another MuJoCo, robosuite or LIBERO package is a cache miss.

        `work(tmp_dir, ctx)` writes the artifact's files into `tmp_dir` and returns its metrics.
        Two processes building one id serialize on a lock; the second finds the first's result.
        With `resumable`, an interrupted build's folder is handed back (`ctx.resumed`) so the
        stage can skip what it finished; otherwise a failed build's folder is removed. Temporary
        files left in the folder (an interrupted attempt's half-written file) are dropped before
        the manifest lists the files. An artifact whose manifest cannot be read is rebuilt.
        """
        input_ids = {k: a.id for k, a in sorted(inputs.items())}
        canonical_json(params)  # fail early on parameters that cannot be hashed
        simulator = provenance.simulator_versions() if simulator_dependent else None
        aid = artifact_id(stage, version, params, input_ids, simulator)
        sdir = self.root / stage
        final = sdir / aid
        if name:
            self.check_name(name)  # before any work
        if not force and (hit := self._cached(stage, final)) is not None:
            return self._finish(hit, name)
        try:
            sdir.mkdir(parents=True, exist_ok=True)
            lock = open(sdir / f".lock-{aid}", "a+")
        except OSError as e:
            raise self._write_error(e) from None
        with lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                self.log(f"{stage} {aid[:12]} is being built by another process; waiting for it")
                fcntl.flock(lock, fcntl.LOCK_EX)
            if not force and (hit := self._cached(stage, final)) is not None:
                return self._finish(hit, name)
            tmp = sdir / f".tmp-{aid}"
            resumed = tmp.is_dir() and resumable and not force
            if tmp.exists() and not resumed:
                shutil.rmtree(tmp)
            tmp.mkdir(exist_ok=True)
            host = provenance.host()
            changed: list[str] = []
            if resumable:  # each attempt's host, so a build finished elsewhere says where it began
                recipe = {"stage": stage, "id": aid, "format_version": version, "params": params, "inputs": input_ids}
                write_json_atomic(tmp / RECIPE, {**recipe, **({"simulator": simulator} if simulator else {})})
                with open(tmp / HOSTS, "a") as f:
                    f.write(json.dumps(host, sort_keys=True) + "\n")
                changed = self._inputs_changed(tmp, inputs)
                if changed:
                    self.warn(
                        f"warning: {stage} {aid[:12]} resumes on input(s) {', '.join(changed)} whose files differ "
                        "from those it began on (rebuilt, not reproduced): its parts come from both; the "
                        "manifest lists them under inputs_changed"
                    )
            started = time.time()
            try:
                metrics = work(tmp, BuildContext(self, stage, aid, resumed)) or {}
            except BaseException:
                if not resumable:
                    shutil.rmtree(tmp, ignore_errors=True)
                raise
            wall = time.time() - started
            dropped = drop_temp_files(tmp)
            if dropped:
                self.log(
                    f"{stage} {aid[:12]}: dropped {len(dropped)} temporary file(s) of an interrupted attempt "
                    f"({', '.join(dropped[:3])}{', ...' if len(dropped) > 3 else ''})"
                )
            before = self._other_hosts(tmp, host) if resumable else []
            if before:
                self.warn(
                    f"warning: {stage} {aid[:12]} was begun on another CPU or BLAS kernel set "
                    f"({', '.join(str(h.get('blas')) for h in before)}; now {host.get('blas')}): its parts may "
                    "differ in the last bits; the manifest lists them under hosts_before"
                )
            write_json_atomic(tmp / METRICS, metrics)
            manifest = {
                "stage": stage,
                "kind": kind,
                "id": aid,
                "format_version": version,
                "params": params,
                "inputs": input_ids,
                "savla_version": __version__,
                "git_commit": git_commit(),
                "software": provenance.software_versions(),
                **({"simulator": simulator} if simulator is not None else {}),
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "wall_s": round(wall, 3),
                "resumed": resumed,
                "host": host,
                **({"hosts_before": before} if before else {}),
                **({"inputs_changed": changed} if changed else {}),
                "files": self._file_list(tmp),
            }
            write_json_atomic(tmp / MANIFEST, manifest)
            # --force: the old artifact is swapped out only once the new one is whole; a crash
            # between the two renames leaves only the old copy, which gc restores
            swap_in_folder(tmp, final, sdir / f".old-{aid}-{os.getpid()}")
        return self._finish(self._load(stage, final), name)

    def _finish(self, art: Artifact, name: str | None) -> Artifact:
        if name:
            self.set_ref(name, art)
        return art

    @staticmethod
    def _inputs_changed(tmp: Path, inputs: dict[str, Artifact]) -> list[str]:
        """The inputs whose files differ from those the build's first attempt had: an id names a
        recipe, so an input rebuilt elsewhere (a lost store, a restored in-flight snapshot) has the
        same id but may be another draw. Compared as results (`input_digest`): a rebuild that only
        took other wall times is the same input. The first attempt's digests are kept in the
        temporary folder (`INPUTS_SEEN`); `_other_hosts` removes them. A record of the first form
        (one hash of each input's manifest file list, timings included) is compared in that form,
        and replaced by the current form when it matches."""
        path = tmp / INPUTS_SEEN
        try:
            first = json.loads(path.read_text())
        except (OSError, ValueError):
            first = None
        now = {k: input_digest(a) for k, a in inputs.items()}
        record = {"v": INPUTS_SEEN_VERSION, "inputs": now}
        if not isinstance(first, dict):
            write_json_atomic(path, record)
            return []
        if first.get("v") == INPUTS_SEEN_VERSION and isinstance(first.get("inputs"), dict):
            seen = first["inputs"]
            return sorted(k for k, v in now.items() if k in seen and seen[k] != v)
        old = {k: _file_list_digest(a) for k, a in inputs.items()}  # the first form
        changed = sorted(k for k, v in old.items() if k in first and first[k] != v)
        if not changed:
            write_json_atomic(path, record)
        return changed

    @staticmethod
    def _other_hosts(tmp: Path, host: dict) -> list[dict]:
        """The hosts of earlier attempts of this build whose CPU, SIMD target or BLAS kernels
        differ from `host` (`provenance.NUMERIC_HOST`); removes the attempts' record, which is no
        file of the artifact."""
        path = tmp / HOSTS
        try:
            seen = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        except (OSError, ValueError):
            seen = []
        path.unlink(missing_ok=True)
        (tmp / INPUTS_SEEN).unlink(missing_ok=True)  # no files of the artifact either
        (tmp / RECIPE).unlink(missing_ok=True)
        out: list[dict] = []
        for h in seen:
            if provenance.host_differences(h, host) and h not in out:
                out.append(h)
        return out

    @staticmethod
    def _file_list(folder: Path) -> list[dict]:
        files = []
        for p in sorted(folder.rglob("*")):
            if p.is_file() and p.name != MANIFEST:
                files.append(
                    {"path": p.relative_to(folder).as_posix(), "size": p.stat().st_size, "sha256": sha256_file(p)}
                )
        return files

    # ---------------------------------------------------------------- upkeep

    def verify(self, art: Artifact) -> list[str]:
        """Problems found by re-hashing the artifact's files against its manifest (empty: intact).
        A temporary file (`is_temp_name`) is a problem even where the manifest lists it."""
        problems = []
        listed = set()
        for f in art.manifest.get("files", []):
            listed.add(f["path"])
            p = art.path / f["path"]
            if is_temp_name(p.name):
                problems.append(f"temporary: {f['path']} (left by an interrupted write; rebuild with --force)")
            elif not p.is_file():
                problems.append(f"missing: {f['path']}")
            elif not file_matches(p, f):
                problems.append(f"changed: {f['path']}")
        for p in sorted(art.path.rglob("*")):
            rel = p.relative_to(art.path).as_posix()
            if p.is_file() and rel != MANIFEST and rel not in listed:
                problems.append(f"temporary: {rel}" if is_temp_name(p.name) else f"unlisted: {rel}")
        return problems

    def build_lock(self, stage: str, aid: str) -> contextlib.AbstractContextManager[bool]:
        """The build lock of `stage`/`aid`, held while the block runs (yields True), or not held
        because a live build holds it (yields False); for writers other than `build` (an import)."""
        return self._idle_lock(self.root / stage, aid)

    @contextlib.contextmanager
    def _idle_lock(self, stage_dir: Path, aid: str) -> Iterator[bool]:
        """Hold the build lock of `aid` while the block runs if no process holds it; yields False
        (and holds nothing) when a live build does."""
        try:
            lock = open(stage_dir / f".lock-{aid}", "a+")
        except OSError as e:
            raise self._write_error(e) from None
        with lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                yield False
                return
            yield True

    def leftovers(self) -> list[Path]:
        """Temporary folders of builds that no process holds a lock on."""
        out = []
        for sd in self._stage_dirs():
            for p in self._listdir(sd):
                if p.name.startswith(".tmp-"):  # `.tmp-<id>.restoring` shares the lock of `<id>`
                    with self._idle_lock(sd, p.name[5:].removesuffix(RESTORING)) as idle:
                        if idle:
                            out.append(p)
        return out

    def old_copies(self) -> list[tuple[Path, str]]:
        """(folder, state) of each copy a --force build swapped out and no live build holds:
        'orphan' when the artifact's own folder is missing (a crash between the swap's two renames
        left only this copy), 'superseded' when the artifact exists and verifies, 'unverified' when
        it exists but does not (or cannot be read)."""
        out = []
        for sd in self._stage_dirs():
            for p in self._listdir(sd):
                m = _OLD_NAME.match(p.name)
                if not m or not p.is_dir():
                    continue
                with self._idle_lock(sd, m.group(1)) as idle:
                    if not idle:
                        continue
                    final = sd / m.group(1)
                    if not (final / MANIFEST).is_file():
                        out.append((p, "orphan"))
                        continue
                    try:
                        ok = self.verify(self._load(sd.name, final)) == []
                    except _Corrupt:
                        ok = False
                    out.append((p, "superseded" if ok else "unverified"))
        return out

    def restore_old(self, old: Path) -> Path | None:
        """Move an orphaned swapped-out copy back into place; its path there, or None if a build
        holds its lock or its folder has reappeared meanwhile."""
        m = _OLD_NAME.match(old.name)
        if not m:
            raise ValueError(f"{old} is not a swapped-out copy")
        final = old.parent / m.group(1)
        with self._idle_lock(old.parent, m.group(1)) as idle:
            if not idle or final.exists():
                return None
            try:
                os.replace(old, final)
            except OSError as e:
                raise self._write_error(e) from None
        return final

    def unreferenced(self) -> list[Artifact]:
        """Artifacts that no ref names and no other artifact lists as an input."""
        arts = self.artifacts()
        used = set(self.refs().values())
        for a in arts:
            used.update(a.inputs.values())
        return [a for a in arts if a.id not in used]

    def remove(self, path: Path) -> None:
        try:
            if path.is_file() or path.is_symlink():
                path.unlink(missing_ok=True)
                return
            shutil.rmtree(path)
        except FileNotFoundError:
            pass
        except OSError as e:
            raise self._write_error(e) from None
        lock = path.parent / f".lock-{path.name.removeprefix('.tmp-')}"
        if lock.exists() and not path.name.startswith(".old-") and not path.name.endswith(RESTORING):
            lock.unlink(missing_ok=True)
