"""An artifact's small results as a folder to commit (`savla export`), and the check that a rebuilt
artifact reproduces such a folder (`savla compare`).

A store holds gigabytes and lives on one machine; its results must outlive it. An export folder
keeps what a reader cites (metrics, episodes, curves, reports), the artifact's id and its manifest
(parameters, inputs, software, and the hash of every file, large ones included). Rebuilding the
same id elsewhere and comparing tells whether the numbers were reproduced, bit for bit where the
stage is deterministic. Execution facts (wall times, rates, threads, resumes) are not results and
are never compared.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from savla_cli.errors import UserError
from savla_cli.store import MANIFEST, METRICS, Artifact, Store, swap_in_folder

ID_FILE = "ARTIFACT"  # one line, "<stage>/<id>"
EPISODES = "episodes.jsonl"
SUFFIXES = (".json", ".jsonl", ".md", ".png", ".csv", ".txt")  # what a reader opens; never weights or HDF5
MAX_BYTES = 4 << 20  # one file; an export is committed to git

# Metric keys that describe how a run went, not what it found: wall times and their shares, rates,
# thread and worker counts, what a resumed run redid. Matched against the last key of a path.
_EXECUTION = re.compile(
    r"^(seconds.*|.*_s|.*_per_s|.*per_hour.*|.*per_10k.*|.*fraction|.*_this_run|resumed.*|threads|workers"
    r"|throughput_ratio.*|raw_bench.*|profile|phases_s|wall_s)$"
)
_EPISODE_KEY = ("task", "angle", "seed", "init")


def is_execution_key(key: str) -> bool:
    """True for a metric that depends on the machine or the run's history, not on the result."""
    return bool(_EXECUTION.match(key))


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


def exported_files(art: Artifact) -> list[Path]:
    """The artifact's top-level files an export keeps: results a reader opens, each under MAX_BYTES."""
    return [
        p
        for p in sorted(art.path.iterdir())
        if p.is_file() and p.suffix in SUFFIXES and p.stat().st_size <= MAX_BYTES and p.name != ID_FILE
    ]


def export(art: Artifact, dest: Path) -> list[str]:
    """Write `art`'s export folder at `dest` (replacing an older one); returns the file names."""
    names = [p.name for p in exported_files(art)]

    def fill(tmp: Path) -> None:
        (tmp / ID_FILE).write_text(f"{art.stage}/{art.id}\n")
        for n in names:
            shutil.copy2(art.path / n, tmp / n)

    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        _atomic_folder(dest, fill)
    except OSError as e:
        raise UserError(f"--to: cannot write {dest} ({e.strerror or e}); choose a writable folder") from None
    return [ID_FILE, *names]


def read_id(folder: Path) -> tuple[str, str]:
    """(stage, id) of an export folder."""
    try:
        stage, _, aid = (folder / ID_FILE).read_text().strip().partition("/")
    except OSError:
        raise UserError(f"{folder}: no {ID_FILE} file; not an export folder (made by 'savla export')") from None
    if not stage or not aid:
        raise UserError(f"{folder / ID_FILE}: expected one line '<stage>/<id>'")
    return stage, aid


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

    def as_json(self) -> dict:
        return {
            "folder": str(self.folder),
            "stage": self.stage,
            "id": self.id,
            "status": self.status,
            "compared": self.compared,
            "differences": self.differences,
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
        n, d = diff_files(_load_json(folder / MANIFEST), art.manifest)
        c.compared["files"] = n
        c.differences += d
    if c.differences:
        c.status = "differs"
    return c
