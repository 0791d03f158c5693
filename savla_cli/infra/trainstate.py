"""Training states (a resume point) saved and loaded without pickle.

A resume state travels: `savla export --in-flight` copies it, `savla import` and `plan
--import-from` put it back, and the next `fit-head` or `fit-canon` reads it. A pickle (`torch.save`)
runs whatever code its author put in it when it is loaded, so a state here is one safetensors file:
the tensors under generated keys, and the rest of the tree (dicts, lists, tuples, numbers, strings,
None) as JSON in the file's metadata. Loading parses JSON and reads raw tensor bytes; nothing in
the file can make this module run code. A file that is not such a state is a one-line UserError.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from savla_cli.infra.errors import UserError

FORMAT = "savla-trainstate-1"
_TENSOR, _TUPLE, _ITEMS = "$tensor", "$tuple", "$items"  # tags of the JSON tree
MAX_DEPTH = 64  # a training state is a few levels deep; deeper is not a state savla wrote


def _encode(obj: Any, tensors: dict, depth: int) -> Any:
    import torch

    if depth > MAX_DEPTH:
        raise ValueError(f"nested deeper than {MAX_DEPTH} levels")
    if isinstance(obj, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = obj.detach().to("cpu").contiguous().clone()  # clone: safetensors refuses shared storage
        return {_TENSOR: key}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, tuple):
        return {_TUPLE: [_encode(v, tensors, depth + 1) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v, tensors, depth + 1) for v in obj]
    if isinstance(obj, dict):
        if all(isinstance(k, str) and not k.startswith("$") for k in obj):
            return {k: _encode(v, tensors, depth + 1) for k, v in obj.items()}
        # non-string keys (an optimizer's per-parameter state is keyed by int): keep them as they are
        return {_ITEMS: [[_encode(k, tensors, depth + 1), _encode(v, tensors, depth + 1)] for k, v in obj.items()]}
    raise TypeError(f"a training state cannot hold a {type(obj).__name__}")


def _decode(obj: Any, tensors: dict, depth: int) -> Any:
    if depth > MAX_DEPTH:
        raise ValueError(f"nested deeper than {MAX_DEPTH} levels")
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, list):
        return [_decode(v, tensors, depth + 1) for v in obj]
    if not isinstance(obj, dict):
        raise ValueError(f"holds a JSON {type(obj).__name__}")
    if len(obj) == 1 and _TENSOR in obj:
        key = obj[_TENSOR]
        if not isinstance(key, str) or key not in tensors:
            raise ValueError(f"names a tensor '{key}' the file does not hold")
        return tensors[key]
    if len(obj) == 1 and _TUPLE in obj and isinstance(obj[_TUPLE], list):
        return tuple(_decode(v, tensors, depth + 1) for v in obj[_TUPLE])
    if len(obj) == 1 and _ITEMS in obj and isinstance(obj[_ITEMS], list):
        out = {}
        for pair in obj[_ITEMS]:
            if not (isinstance(pair, list) and len(pair) == 2):
                raise ValueError("has a malformed key-value pair")
            key = _decode(pair[0], tensors, depth + 1)
            if not isinstance(key, (int, str)):
                raise ValueError("has a key that is neither a number nor a string")
            out[key] = _decode(pair[1], tensors, depth + 1)
        return out
    if any(k.startswith("$") for k in obj):
        raise ValueError(f"has an unknown tag among {sorted(obj)[:3]}")
    return {k: _decode(v, tensors, depth + 1) for k, v in obj.items()}


def save(path: Path, tree: Any) -> None:
    """Write `tree` (tensors, dicts, lists, tuples, numbers, strings, None) to `path`: to a
    temporary name beside it, then renamed into place, so an interrupted save keeps the last state."""
    from safetensors.torch import save_file

    path = Path(path)
    tensors: dict = {}
    skeleton = json.dumps(_encode(tree, tensors, 0), allow_nan=True, separators=(",", ":"))
    tmp = path.with_name(f".{path.name}.tmp")
    save_file(tensors, str(tmp), metadata={"format": FORMAT, "tree": skeleton})
    os.replace(tmp, path)


def load(path: Path, device: str = "cpu") -> Any:
    """The tree `save` wrote to `path`, tensors on `device`; a UserError naming the file where it is
    not one (a pickle from an older savla included: those are never unpickled)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)

    def bad(why: str) -> UserError:
        return UserError(
            f"{path}: {why}; not a training state written by savla (delete the file to start the build over)"
        )

    try:
        with open(path, "rb") as f:
            head = f.read(8)
        meta = _metadata(path)
    except OSError as e:
        raise bad(f"cannot be read ({e.strerror or e})") from None
    except (SafetensorError, ValueError) as e:
        if head[:2] == b"\x80\x02" or head[:2] == b"PK":  # a pickle or torch's zip of pickles
            raise bad("is a pickle (savla before trainstate), which is never loaded: pickles can run code") from None
        raise bad(f"is not a safetensors file ({e})") from None
    if meta.get("format") != FORMAT or "tree" not in meta:
        raise bad(f"holds no '{FORMAT}' tree")
    try:
        tensors = load_file(str(path), device=device)
        return _decode(json.loads(meta["tree"]), tensors, 0)
    except (SafetensorError, ValueError, RecursionError) as e:
        raise bad(f"is malformed ({e})") from None


def _metadata(path: Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return f.metadata() or {}
