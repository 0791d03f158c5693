"""fit-head's batches: rows of a features artifact typed and normalised for one head kind, the
normalizer fitted on them, and the seeded held-out split of demos.
"""

from __future__ import annotations

import hashlib

import numpy as np

from savla_cli.infra.errors import UserError


def _seed(*parts) -> int:
    return int.from_bytes(hashlib.sha256("|".join(map(str, parts)).encode()).digest()[:8], "little") >> 1


class TrainingData:
    """Batches from a features artifact, typed and normalised for one head kind (as tensors)."""

    def __init__(self, reader, kind: str, normalizer, canonical_frame: bool = False):
        from savla_cli.backbones.base import THIRD_PERSON
        from savla_cli.canon.homography import reference_points

        self.r, self.kind, self.norm = reader, kind, normalizer
        self.canonical_frame = canonical_frame  # baseline only: state and actions into Rz(-theta_hat)
        self.tp_index = reader.layout.indices(THIRD_PERSON)
        xi0 = []
        for t in range(len(reader.language)):
            cam = reader.camera(t)
            if cam is None:
                if kind == "savla":
                    raise UserError(
                        "--features: the features have no camera geometry per task, which the SAVLA "
                        "head's reference points need; rebuild them with cache-features from LIBERO demos"
                    )
                xi0.append(np.zeros((len(self.tp_index), 3)))
            else:
                xi0.append(reference_points(cam, reader.layout.patch_centers))
        self.xi0 = np.stack(xi0)  # (T, N_3p, 3)

    def batch(self, rows: np.ndarray, horizon: int, targets: bool = False):
        """Normalised tensors for the head; with `targets` also "a_raw" (B, H, 7) float64, the
        demonstrated chunk in the frame the head is trained in, and "a_mask" (B, H) (False past the
        episode end)."""
        import torch

        from savla_cli.canon.homography import rotate_reference_points
        from savla_cli.geometry.rotations import rz
        from savla_cli.geometry.state_action import (
            rotate_raw_action,
            rotate_raw_state,
            typed_action,
            typed_state,
            untyped_action,
        )
        from savla_cli.policy.closed_loop import condition_vectors

        b = self.r.batch(rows, horizon=horizon)
        th = np.nan_to_num(b["theta_hat"].astype(np.float64), nan=0.0)  # (B,)
        s_vec, s_sca, a_vec, a_sca = b["state_vec"], b["state_sca"], b["action_vec"], b["action_sca"]
        if self.kind == "savla":
            xi = np.empty((len(th),) + self.xi0.shape[1:])  # (B, N_3p, 3): Eq. anchors, as the policy
            for t in np.unique(b["task"]):
                i = b["task"] == t
                xi[i] = rotate_reference_points(self.xi0[t], th[i])
        else:  # the baseline ignores C1
            xi = self.xi0[b["task"]]
            if self.canonical_frame and np.any(th != 0):  # the full canonicalization wrapper, at training
                R = rz(-th)  # (B, 3, 3)
                s_vec, s_sca = typed_state(rotate_raw_state(b["state_raw"], R, b["c_ws"]), b["c_ws"])
                a_vec, a_sca = typed_action(rotate_raw_action(b["action_raw"], R[:, None]))
        c_vec = condition_vectors(b["C0"].shape[1], self.tp_index, xi)
        f = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))  # noqa: E731
        n = self.norm
        out = {
            "a_vec": n.apply("a_vec", f(a_vec)),
            "a_sca": n.apply("a_sca", f(a_sca)),
            "s_vec": n.apply("s_vec", f(s_vec)),
            "s_sca": n.apply("s_sca", f(s_sca)),
            "c_sca": f(b["C0"]),
            "c_vec": f(c_vec),
            "c_mask": torch.from_numpy(b["C0_mask"]),
        }
        if targets:
            out["a_raw"], out["a_mask"] = untyped_action(a_vec, a_sca), b["action_mask"]
        return out


def fit_normalizer(reader, kind: str, episodes: np.ndarray | None = None, action_norm: str | None = None):
    """Statistics over every row of the features (typed, in each row's frame), or over the rows and
    recorded steps of the given episodes only (the training demos when some are held out)."""
    from savla_cli.geometry.state_action import typed_action
    from savla_cli.policy.normalize import Normalizer

    steps, rows = slice(None), slice(None)
    if episodes is not None:
        steps = np.isin(reader.steps["episode"], episodes)
        rows = np.isin(reader.steps["episode"][reader.rows["step"]], episodes)
    a_vec, a_sca = typed_action(reader.steps["action_raw"][steps])
    return Normalizer.fit(
        kind, reader.rows["state_vec"][rows], reader.rows["state_sca"][rows], a_vec, a_sca, action_norm=action_norm
    )


def holdout(reader, frac: float, seed: int) -> dict:
    """The held-out split: per task round(frac x n) of its n demos (halves up; at least 1 when
    n >= 2, at most n - 1; none when n = 1), from one seeded order per task.
    Returns {"demos": [{"task", "file", "demos"}], "train_episodes", "val_episodes", "train_rows",
    "val_rows"} (index arrays into the reader's episodes and rows)."""
    from savla_cli.formats.demos import demo_sort_key

    ep_task, ep_demo = np.asarray(reader.episodes["task"]), list(reader.episodes["demo"])
    held, listing = [], []
    for t in range(len(reader.language)):
        eps = sorted(np.flatnonzero(ep_task == t), key=lambda e: demo_sort_key(ep_demo[e]))
        n = len(eps)
        k = 0 if n < 2 or frac <= 0 else min(n - 1, max(1, int(np.floor(frac * n + 0.5))))
        order = np.random.default_rng(_seed(seed, "val-split", t)).permutation(n)
        pick = sorted((eps[i] for i in order[:k]), key=lambda e: demo_sort_key(ep_demo[e]))
        held += pick
        if pick:
            listing.append(
                {
                    "task": t,
                    "file": str(reader.tasks["file"][t]) if "file" in reader.tasks else "",
                    "demos": [ep_demo[e] for e in pick],
                }
            )
    val_ep = np.asarray(sorted(held), np.int64)
    train_ep = np.setdiff1d(np.arange(len(ep_demo)), val_ep)
    row_ep = reader.steps["episode"][reader.rows["step"]]
    return {
        "demos": listing,
        "train_episodes": train_ep,
        "val_episodes": val_ep,
        "train_rows": np.flatnonzero(~np.isin(row_ep, val_ep)),
        "val_rows": np.flatnonzero(np.isin(row_ep, val_ep)),
    }
