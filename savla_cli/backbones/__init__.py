"""Frozen vision-language backbones behind one interface (`base.Backbone`), by name.

    bb = get_backbone("default", store=store)          # DINOv2 layer 8 + MiniLM, offline
    bb = get_backbone("default", store=store, device="cuda", dtype="bfloat16")  # outputs still CPU float32
    cond = bb.encode(third_person, wrist, instruction)  # upright uint8 (B, H, W, 3) images
    C0, mask = cond.tokens(), cond.mask()               # (B, N_c, D0), (B, N_c)
    cond.layout                                         # kinds per token, patch centres

Names: `default` (needs `store` for the converted checkpoint), `eagle` (needs `path=` a local
GR00T N1.5 or savla Eagle checkpoint folder; `eagle_config=` the Eagle architecture folder for
GR00T's published layout), `tiny` (random, for tests). This package knows nothing
of stages or the CLI; the store is used only to cache converted weights.
"""

from __future__ import annotations

from savla_cli.backbones.base import KIND_NAMES, LANGUAGE, THIRD_PERSON, WRIST, Backbone, Condition, TokenLayout
from savla_cli.infra.errors import UserError

NAMES = ("default", "eagle", "tiny")


def get_backbone(name: str, store=None, *, device=None, dtype=None, **kw) -> Backbone:
    """The backbone called `name`, built with keyword options `kw` (see each class), running on
    `device` ("cpu", "cuda", "cuda:N", "auto", a torch.device; None: cpu) with weights in `dtype`
    ("float32", "bfloat16", a torch dtype; None: float32). `encode` returns CPU float32 tensors
    on any device; `kw` (what artifacts record as backbone options) never holds device or dtype."""
    from savla_cli.infra.device import as_device, resolve_dtype

    device = None if device is None else as_device(device)  # bad flags fail before any model is built
    dtype = None if dtype is None else resolve_dtype(dtype)
    if name == "tiny":
        from savla_cli.backbones.tiny import TinyBackbone

        bb = TinyBackbone(**kw)
    elif name == "default":
        from savla_cli.backbones.dinov2 import DefaultBackbone

        if store is None:
            raise ValueError("the default backbone needs store= (it caches its converted weights there)")
        bb = DefaultBackbone(store, **kw)
    elif name == "eagle":
        from savla_cli.backbones.eagle import EagleBackbone

        bb = EagleBackbone(**kw)
    else:
        raise UserError(f"--backbone: unknown backbone '{name}'; choose one of {', '.join(NAMES)}")
    if device is not None or dtype is not None:
        bb.to(device, dtype)
    return bb


__all__ = [
    "NAMES",
    "get_backbone",
    "Backbone",
    "Condition",
    "TokenLayout",
    "THIRD_PERSON",
    "WRIST",
    "LANGUAGE",
    "KIND_NAMES",
]
