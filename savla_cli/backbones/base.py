"""The one interface every frozen backbone implements, and the token layout it declares.

A backbone maps (third-person image, wrist image, instruction) to the scalar condition C0 of
the paper (N_c x D0 tokens with a padding mask) and says which token is what. It never trains:
weights are frozen, modules are in eval mode, and every call runs under `torch.inference_mode`.

Device and precision (`Backbone.to(device, dtype)`, or `get_backbone(..., device=, dtype=)`): the
networks run on `device` with their weights in `dtype` (float32 or bfloat16), but `encode` and
`task_tokens` always RETURN CPU float32 tensors, as callers store them. The default, CPU float32,
is today's code path bit for bit. A bfloat16 backbone makes other features (~1e-2 relative), so
`params` then carries "dtype": "bfloat16" (float32 adds nothing: artifact ids are unchanged).

Conventions (the project's, see `savla_cli/sim/env.py`): images go in UPRIGHT (row 0 = top),
uint8 (B, H, W, 3) RGB; pixel coordinates are (u, v) = (column, row) of that input image with
pixel centres at INTEGER coordinates (OpenCV), so a patch covering pixels 0..13 has centre 6.5.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch

# Token kinds (TokenLayout.kinds): C1 pairs each THIRD_PERSON token with a reference point,
# the others get the zero vector (paper Eq. vector-condition).
THIRD_PERSON, WRIST, LANGUAGE = 0, 1, 2
KIND_NAMES = {THIRD_PERSON: "third_person", WRIST: "wrist", LANGUAGE: "language"}


@dataclass(frozen=True)
class TokenLayout:
    """What each of the N_c condition tokens is; tokens are ordered [frame tokens | task tokens].

    kinds:         (N_c,) int8, THIRD_PERSON / WRIST / LANGUAGE per token.
    patch_centers: (N_3p, 2) float64, (u, v) of the centre of the image region of the i-th
                   THIRD_PERSON token, in pixels of the INPUT third-person image (integer pixel
                   centres); back-projecting these gives the reference points xi_i^0.
    patch_size:    (2,) float64, (width, height) of that region in input pixels.
    image_size:    (H, W) of the input third-person image the centres refer to.
    n_frame:       tokens computed per frame (images, and for `eagle` also the text);
                   the remaining N_c - n_frame are per-instruction (task) tokens.
    """

    kinds: np.ndarray
    patch_centers: np.ndarray
    patch_size: np.ndarray
    image_size: tuple[int, int]
    n_frame: int

    @property
    def n_tokens(self) -> int:
        return int(len(self.kinds))

    @property
    def n_task(self) -> int:
        return self.n_tokens - self.n_frame

    def indices(self, kind: int) -> np.ndarray:
        """Positions (in the N_c sequence) of the tokens of one kind, in order."""
        return np.flatnonzero(self.kinds == kind)

    def check(self) -> None:
        n3p = int((self.kinds == THIRD_PERSON).sum())
        assert self.patch_centers.shape == (n3p, 2), (self.patch_centers.shape, n3p)
        assert 0 <= self.n_frame <= self.n_tokens


@dataclass
class Condition:
    """Backbone output for a batch of B frames of ONE task (one instruction).

    frame_tokens (B, n_frame, D0) float32, frame_mask (B, n_frame) bool (True = real token);
    task_tokens (n_task, D0) float32, task_mask (n_task,) bool: shared by the whole batch.
    `tokens()` / `mask()` give the full C0 (B, N_c, D0) and its mask.
    """

    frame_tokens: torch.Tensor
    frame_mask: torch.Tensor
    task_tokens: torch.Tensor
    task_mask: torch.Tensor
    layout: TokenLayout

    def tokens(self) -> torch.Tensor:
        B = self.frame_tokens.shape[0]
        task = self.task_tokens.unsqueeze(0).expand(B, -1, -1)
        return torch.cat([self.frame_tokens, task], 1)  # (B, N_c, D0)

    def mask(self) -> torch.Tensor:
        B = self.frame_mask.shape[0]
        return torch.cat([self.frame_mask, self.task_mask.unsqueeze(0).expand(B, -1)], 1)  # (B, N_c)


def grid_patch_centers(
    rows: int, cols: int, in_hw: tuple[int, int], model_hw: tuple[int, int], patch: int
) -> tuple[np.ndarray, np.ndarray]:
    """Centres (rows*cols, 2) in input pixels of a row-major patch grid over an image resized
    from `in_hw` to `model_hw` (a resize maps centre conventions as u_in + .5 = (u_m + .5) W/W_m),
    and the patch extent (2,) in input pixels."""
    (H, W), (Hm, Wm) = in_hw, model_hw
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    um = c.ravel() * patch + (patch - 1) / 2.0  # centre in model pixels, integer-centre convention
    vm = r.ravel() * patch + (patch - 1) / 2.0
    u = (um + 0.5) * W / Wm - 0.5
    v = (vm + 0.5) * H / Hm - 0.5
    return np.stack([u, v], -1), np.array([patch * W / Wm, patch * H / Hm])


class Backbone(ABC):
    """A frozen encoder of (third-person image, wrist image, instruction).

    Subclasses set `name`, `dim` (D0) and `params` (a JSON-able dict that, with `name`,
    identifies the features it makes) and implement `layout`, `_encode_frames` and
    `_encode_task`. Use `encode` (or `__call__`): it caches the task tokens per instruction,
    so an instruction is encoded once, not per frame.
    """

    name: str
    dim: int
    params: dict
    device: torch.device = torch.device("cpu")  # where the networks run (`to`)
    dtype: torch.dtype = torch.float32  # their weights' dtype (`to`); outputs are float32 whatever it is

    def __init__(self) -> None:
        self._task_cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        self._lock = threading.Lock()

    def to(self, device=None, dtype=None) -> Backbone:
        """Run on `device` ("cpu", "cuda", "cuda:N", "auto" or a torch.device) with weights in
        `dtype` ("float32", "bfloat16" or a torch dtype); None keeps the current one. Returns self.
        Outputs stay CPU float32. Subclasses move their networks in `_move`. Casting to bfloat16
        rounds the weights: for float32 again, build a fresh backbone."""
        from savla_cli.infra.device import as_device, dtype_name, resolve_dtype

        dev = self.device if device is None else as_device(device)
        dt = self.dtype if dtype is None else resolve_dtype(dtype)
        with self._lock:
            if dt != self.dtype:
                self._task_cache.clear()  # other weights, other task tokens
            self.device, self.dtype = dev, dt
            params = {k: v for k, v in self.params.items() if k != "dtype"}
            if dt != torch.float32:
                params["dtype"] = dtype_name(dt)
            self.params = params
            self._move()
        return self

    def _move(self) -> None:
        """Put the networks built so far on (self.device, self.dtype); lazily built ones use `_place`."""
        return None  # a backbone without networks has nothing to move

    def _place(self, module: torch.nn.Module) -> torch.nn.Module:
        """`module` on this backbone's device, its floating-point PARAMETERS in its dtype (values
        untouched on CPU float32). Floating-point buffers keep their own dtype: a rotary
        embedding's inv_freq rounded to bfloat16 would shift every position's phase."""
        keep = {n: b for n, b in module.named_buffers() if b.is_floating_point()}
        module.to(device=self.device, dtype=self.dtype)
        for n, b in keep.items():
            owner, _, leaf = n.rpartition(".")
            sub = module.get_submodule(owner) if owner else module
            sub._buffers[leaf] = b.to(self.device)
        return module

    @abstractmethod
    def layout(self, image_hw: tuple[int, int]) -> TokenLayout:
        """The layout for third-person input images of size (H, W)."""

    @abstractmethod
    def _encode_frames(
        self, third_person: torch.Tensor, wrist: torch.Tensor, instruction: str
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 (B, H, W, 3) x 2 on self.device -> frame tokens (B, n_frame, D0), mask (B, n_frame),
        on any device in any float dtype (`encode` returns them as CPU float32)."""

    @abstractmethod
    def _encode_task(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        """instruction -> task tokens (n_task, D0), mask (n_task,) bool (returned as CPU float32)."""

    def frozen(self, *modules: torch.nn.Module) -> None:
        for m in modules:
            m.eval()
            m.requires_grad_(False)

    def task_tokens(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        with self._lock:
            if instruction not in self._task_cache:
                with torch.inference_mode():
                    tt, tm = self._encode_task(instruction)
                    self._task_cache[instruction] = _cpu_float(tt), tm.cpu()
            return self._task_cache[instruction]

    def encode(self, third_person, wrist, instruction: str) -> Condition:
        """Encode B frames of one task in one batched forward pass on `self.device`. Images:
        upright uint8 (B, H, W, 3) arrays or tensors (a single (H, W, 3) image is treated as B = 1);
        both cameras must share B. The Condition's tensors are CPU float32 (masks bool)."""
        tp, wr = _as_batch(third_person), _as_batch(wrist)
        if tp.shape[0] != wr.shape[0]:
            raise ValueError(f"third-person batch {tp.shape[0]} != wrist batch {wr.shape[0]}")
        with torch.inference_mode():
            # uint8 crosses to the device (a quarter of float32's bytes); a no-op on CPU
            ft, fm = self._encode_frames(tp.to(self.device), wr.to(self.device), instruction)
            ft, fm = _cpu_float(ft), fm.cpu()
        tt, tm = self.task_tokens(instruction)
        return Condition(ft, fm, tt, tm, self.layout(tuple(tp.shape[1:3])))

    __call__ = encode


def quiet_transformers() -> None:
    """Silence transformers' load reports and progress bars (expected, e.g. an unused pooler)."""
    from transformers.utils import logging

    logging.set_verbosity_error()
    logging.disable_progress_bar()


def _cpu_float(t: torch.Tensor) -> torch.Tensor:
    """t as CPU float32: t itself when it already is (CPU float32 stays bit-identical)."""
    return t.to(device="cpu", dtype=torch.float32)


def _as_batch(x) -> torch.Tensor:
    t = torch.as_tensor(np.ascontiguousarray(x) if isinstance(x, np.ndarray) else x)
    if t.ndim == 3:
        t = t.unsqueeze(0)
    if t.ndim != 4 or t.shape[-1] != 3 or t.dtype != torch.uint8:
        raise ValueError(f"images must be uint8 (B, H, W, 3) upright RGB, got {tuple(t.shape)} {t.dtype}")
    return t


def to_model_input(images: torch.Tensor, size: tuple[int, int], mean, std) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> normalised float32 (B, 3, h, w) on the images' device: bilinear resize
    (antialiased when shrinking, half-pixel centres, so `grid_patch_centers` holds), then
    (x/255 - mean) / std."""
    x = images.permute(0, 3, 1, 2).float().div_(255.0)
    if tuple(x.shape[-2:]) != tuple(size):
        x = torch.nn.functional.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
    m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - m) / s
