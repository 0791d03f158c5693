"""An eval's episode records: worker part files folded into episodes.jsonl, duplicate keys found,
and the phase profile summed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from savla_cli.report import stats
from savla_cli.infra.store import Artifact
from savla_cli.infra.timing import breakdown


def profile(records: list[dict]) -> dict | None:
    """metrics.json's `profile`: the episodes' `phases_s` summed (records from before the profile
    existed have none and are left out), shares per phase and the share outside physics."""
    b = breakdown([r.get("phases_s") for r in records])
    if b is not None:
        b["episodes"] = b.pop("runs")
        b["non_physics_fraction"] = 1.0 - b["fraction"].get("physics", 0.0)
    return b


PART_GLOB = "episodes.part*.jsonl"


def fold_parts(tmp: Path, order: dict[str, int]) -> list[dict]:
    """Fold the worker part files of this or an interrupted run into episodes.jsonl: the records
    of planned episodes, each episode key once (the first record kept), in plan order, written
    under a temporary name and renamed; then the parts are deleted. Returns the records. A line
    cut by an interruption is dropped (that episode reruns)."""
    out = tmp / "episodes.jsonl"
    parts = sorted(tmp.glob(PART_GLOB))
    records = (_read_jsonl(out) if out.exists() else []) + [r for p in parts for r in _read_jsonl(p)]
    records, _ = stats.unique_episodes(r for r in records if stats.episode_key(r) in order)
    records.sort(key=lambda r: order[stats.episode_key(r)])
    staged = tmp / ".episodes.jsonl.tmp"
    staged.write_text("".join(json.dumps(r) + "\n" for r in records))
    os.replace(staged, out)
    for p in parts:
        p.unlink()
    return records


def episode_problems(art: Artifact) -> list[str]:
    """Problems of an eval artifact's episodes.jsonl that re-hashing cannot see: episode keys
    recorded more than once (each would be counted twice)."""
    path = art.path / "episodes.jsonl"
    if not path.is_file():
        return []
    counts: dict[str, int] = {}
    for r in _read_jsonl(path):
        k = stats.episode_key(r)
        counts[k] = counts.get(k, 0) + 1
    dup = {k: c for k, c in counts.items() if c > 1}
    if not dup:
        return []
    first = next(iter(dup))
    return [
        f"duplicate episodes: {sum(dup.values()) - len(dup)} record(s) of episodes.jsonl repeat an earlier "
        f"episode key (first: task|angle|seed|init = {first})"
    ]


def _read_jsonl(path: Path) -> list[dict]:
    out = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by an interruption: the episode reruns
    return out
