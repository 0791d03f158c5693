"""The files of a trained head: weights (safetensors), config, normalization, provenance.

    <folder>/head.json            {"head": "savla"|"groot", "config": HeadConfig fields,
                                   "normalizer": ..., "backbone": {"name", "options"},
                                   "features": id, "canon": id or null, "step": int}
    <folder>/head.safetensors     the weights

`fit-head` writes one such folder per saved checkpoint (checkpoints/step_<N>/) and the chosen one
at the artifact's top level; `eval` reads them back. Nothing else about training lives here.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, fields
from pathlib import Path

import torch

from savla_cli.models import HEADS, HeadConfig
from savla_cli.policy.normalize import Normalizer

META = "head.json"
WEIGHTS = "head.safetensors"


def config_from_dict(d: dict) -> HeadConfig:
    names = {f.name for f in fields(HeadConfig)}
    return HeadConfig(**{k: v for k, v in d.items() if k in names})


def save_head(
    folder: Path, head: torch.nn.Module, kind: str, cfg: HeadConfig, normalizer: Normalizer, meta: dict
) -> None:
    """Write head.safetensors and head.json into `folder` (each to a temporary name, then renamed)."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".{WEIGHTS}.tmp-{os.getpid()}"
    save_file({k: v.detach().contiguous().cpu() for k, v in head.state_dict().items()}, str(tmp))
    os.replace(tmp, folder / WEIGHTS)
    doc = {"head": kind, "config": asdict(cfg), "normalizer": normalizer.to_dict(), **meta}
    tmpj = folder / f".{META}.tmp-{os.getpid()}"
    tmpj.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    os.replace(tmpj, folder / META)


def load_head(folder: Path) -> tuple[torch.nn.Module, dict, Normalizer]:
    """(head in eval mode, head.json contents, normalizer) from a folder written by save_head."""
    from safetensors.torch import load_file

    folder = Path(folder)
    meta = json.loads((folder / META).read_text())
    cfg = config_from_dict(meta["config"])
    head = HEADS[meta["head"]](cfg)
    head.load_state_dict(load_file(str(folder / WEIGHTS)))
    head.eval()
    return head, meta, Normalizer.from_dict(meta["normalizer"])
