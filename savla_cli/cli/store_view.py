"""How the CLI shows store artifacts: the rows of `savla ls`, human-readable sizes and ages.

Presentation only; the store itself (`savla_cli.infra.store`) knows nothing of it.
"""

from __future__ import annotations

import datetime as _dt

from savla_cli.infra.store import Artifact, Store


def human_size(n: float) -> str:
    """`n` bytes as `512 B`, `1.5 KB`, ... up to GB."""
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def age(created: str | None) -> str:
    """Time since the ISO timestamp `created` as `3d`, `5h`, `12m` or `40s`; `?` when unreadable."""
    try:
        t = _dt.datetime.fromisoformat(created)
    except (TypeError, ValueError):
        return "?"
    s = (_dt.datetime.now(_dt.timezone.utc) - t).total_seconds()
    for unit, sec in (("d", 86400), ("h", 3600), ("m", 60)):
        if s >= sec:
            return f"{s / sec:.0f}{unit}"
    return f"{s:.0f}s"


def size_of(art: Artifact) -> int:
    """Total bytes of an artifact's files, as its manifest lists them."""
    return sum(f["size"] for f in art.manifest.get("files", []))


def describe(store: Store, art: Artifact) -> dict:
    """One row of `savla ls`."""
    keys = {k: v for k, v in art.params.items() if not isinstance(v, (list, dict))}
    summary = ", ".join(f"{k}={v}" for k, v in list(keys.items())[:5])
    return {
        "stage": art.stage,
        "kind": art.kind,
        "id": art.id,
        "names": store.names_of(art.id),
        "created": art.manifest.get("created"),
        "age": age(art.manifest.get("created")),
        "size": size_of(art),
        "size_h": human_size(size_of(art)),
        "params": summary,
        "inputs": art.inputs,
    }
