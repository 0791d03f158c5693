"""Normalization of typed states and actions, per head.

SAVLA head (equivariant): a vector channel may only be divided by one scalar (its RMS component
over the data), never shifted or scaled per axis, or a rotation would no longer commute with the
normalization; scalar channels are min-max scaled to [-1, 1]. The GR00T-style baseline gets
GR00T's per-dimension min-max to [-1, 1] of every number (docs/facts.md, "GR00T N1.5 LIBERO data config").
`action_norm` picks the rule for the action vectors (dp, omega) on its own: "rms" (SAVLA's, the
default for the SAVLA head) or "minmax" (the baseline's default); the baseline may take "rms" so
both heads regress the same targets. The gripper action is min-max scaled in both.
Statistics come from the training data only and travel with the head.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

_EPS = 1e-6


def _minmax(x: np.ndarray, axis) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = x.min(axis=axis), x.max(axis=axis)
    span = np.where(hi - lo < _EPS, 1.0, hi - lo)  # a constant feature is only shifted
    return lo, span


ACTION_NORMS = ("minmax", "rms")


def default_action_norm(kind: str) -> str:
    """The action-vector rule a head kind gets unless told otherwise: rms for savla, minmax else."""
    return "rms" if kind == "savla" else "minmax"


@dataclass
class Normalizer:
    """Affine maps x -> (x - shift) / scale per typed track, with the inverse for actions.

    Arrays are stored with the track's trailing shape: s_vec (4, 3), s_sca (2,), a_vec (2, 3),
    a_sca (1,). For the SAVLA head the vector shifts are zero and each channel's scale is one
    number repeated over its 3 axes; scalar tracks map [min, max] to [-1, 1] for both heads.
    """

    kind: str
    shift: dict[str, np.ndarray]
    scale: dict[str, np.ndarray]

    TRACKS = ("s_vec", "s_sca", "a_vec", "a_sca")

    @classmethod
    def fit(
        cls,
        kind: str,
        s_vec: np.ndarray,
        s_sca: np.ndarray,
        a_vec: np.ndarray,
        a_sca: np.ndarray,
        action_norm: str | None = None,
    ) -> Normalizer:
        """Statistics over N frames: s_vec (N, 4, 3), s_sca (N, 2), a_vec (N, 2, 3), a_sca (N, 1).
        action_norm: "rms" or "minmax" for a_vec; None = the head's default (default_action_norm)."""
        action_norm = action_norm or default_action_norm(kind)
        if action_norm not in ACTION_NORMS:
            raise ValueError(f"action_norm must be one of {ACTION_NORMS}, not {action_norm!r}")
        if kind == "savla" and action_norm != "rms":
            raise ValueError(
                "the SAVLA head's action vectors take RMS scaling only (min-max per axis "
                "does not commute with rotations)"
            )
        data = {"s_vec": s_vec, "s_sca": s_sca, "a_vec": a_vec, "a_sca": a_sca}
        shift, scale = {}, {}
        for k, x in data.items():
            x = np.asarray(x, np.float64)
            rms_rule = kind == "savla" if k == "s_vec" else (k == "a_vec" and action_norm == "rms")
            if rms_rule:
                rms = np.sqrt((x**2).mean(axis=(0, 2)))  # (C,) RMS component per channel
                rms = np.where(rms < _EPS, 1.0, rms)
                shift[k] = np.zeros(x.shape[1:])
                scale[k] = np.repeat(rms[:, None], 3, axis=1)
            else:
                lo, span = _minmax(x, axis=0)
                shift[k] = lo + span / 2  # centre of [min, max]
                scale[k] = span / 2  # half-range: [min, max] -> [-1, 1]
        return cls(kind, shift, scale)

    def apply(self, track: str, x):
        sh, sc = self._as(track, x)
        return (x - sh) / sc

    def invert(self, track: str, x):
        sh, sc = self._as(track, x)
        return x * sc + sh

    def _as(self, track: str, x):
        sh, sc = self.shift[track], self.scale[track]
        if isinstance(x, torch.Tensor):
            return (
                torch.as_tensor(sh, dtype=x.dtype, device=x.device),
                torch.as_tensor(sc, dtype=x.dtype, device=x.device),
            )
        return sh, sc

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "shift": {k: v.tolist() for k, v in self.shift.items()},
            "scale": {k: v.tolist() for k, v in self.scale.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(
            d["kind"],
            {k: np.asarray(v) for k, v in d["shift"].items()},
            {k: np.asarray(v) for k, v in d["scale"].items()},
        )
