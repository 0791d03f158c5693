"""fit-head's open-loop validation: the error of sampled action chunks on a fixed, seeded set of
held-out rows (stages/fit_head.py's docstring, "Validation").
"""

from __future__ import annotations

import numpy as np

from savla_cli.train.config import TrainConfig
from savla_cli.train.data import TrainingData, _seed


class Validator:
    """The open-loop error of sampled chunks on a fixed set of held-out rows (stages/fit_head.py)."""

    CHUNK = 64  # rows per sampling batch

    def __init__(self, data: TrainingData, split: dict, tc: TrainConfig, head_cfg, device: str):
        import torch

        rows = split["val_rows"]
        rng = np.random.default_rng(_seed(tc.val_seed, "val-rows"))
        if len(rows) > tc.val_frames:
            rows = np.sort(rng.choice(rows, size=tc.val_frames, replace=False))
        self.rows = rows
        self.b = data.batch(rows, head_cfg.horizon, targets=True)
        g = torch.Generator().manual_seed(_seed(tc.val_seed, "val-noise"))
        H = head_cfg.horizon
        self.noise = (torch.randn(len(rows), H, 2, 3, generator=g), torch.randn(len(rows), H, 1, generator=g))
        self.norm, self.device, self.steps = data.norm, device, head_cfg.steps
        mask = self.b["a_mask"][..., None]  # (V, H, 1)
        self.n = float(mask.sum() * 7)
        self.mask = mask
        tr = data.r.rows["action_raw"][split["train_rows"]].astype(np.float64)  # (N_train, 7), each row's frame
        self.mean_action = tr.mean(0) if len(tr) else np.zeros(7)
        tgt = self.b["a_raw"]
        self.zero_err = self._err(np.zeros_like(tgt))
        self.mean_err = self._err(np.broadcast_to(self.mean_action, tgt.shape))
        self.zero_parts = self._parts(np.zeros_like(tgt))

    def _err(self, pred: np.ndarray) -> float:
        return float((np.abs(pred - self.b["a_raw"]) * self.mask).sum() / self.n)

    def _parts(self, pred: np.ndarray) -> dict:
        """The same error per part of the action: translation (3 numbers), rotation (3), gripper
        (1). The 7-number mean is dominated by the gripper's +-1, so a head can match another's mean
        while its translation, what closed-loop success needs most, is no better than zeros."""
        per = (np.abs(pred - self.b["a_raw"]) * self.mask).sum((0, 1)) / float(self.mask.sum())  # (7,)
        return {part: float(per[sl].mean()) for part, sl in PARTS.items()}

    def __call__(self, head, step: int) -> dict:
        import torch

        from savla_cli.geometry.state_action import untyped_action

        was_training = head.training
        head.eval()
        preds = []
        with torch.no_grad():
            for i in range(0, len(self.rows), self.CHUNK):
                sl = slice(i, i + self.CHUNK)
                d = lambda k: self.b[k][sl].to(self.device)  # noqa: E731
                nv, ns = self.noise[0][sl].to(self.device), self.noise[1][sl].to(self.device)
                a_vec, a_sca = head.sample(
                    d("s_vec"), d("s_sca"), d("c_sca"), d("c_vec"), d("c_mask"), noise=(nv, ns), steps=self.steps
                )
                a_vec = self.norm.invert("a_vec", a_vec.double().cpu()).numpy()
                a_sca = self.norm.invert("a_sca", a_sca.double().cpu()).numpy()
                preds.append(untyped_action(a_vec, a_sca))
        head.train(was_training)
        pred = np.concatenate(preds)
        return {
            "step": step,
            "val_err": self._err(pred),
            "zero_err": self.zero_err,
            "mean_err": self.mean_err,
            **{f"val_err_{k}": v for k, v in self._parts(pred).items()},
            **{f"zero_err_{k}": v for k, v in self.zero_parts.items()},
        }


VAL_METRIC = (
    "mean absolute error of the denormalised sampled chunk vs the demonstrated one, over the 7 raw "
    "action numbers and the chunk's steps inside the episode (LIBERO action units)"
)


PARTS = {"xyz": slice(0, 3), "rot": slice(3, 6), "grip": slice(6, 7)}  # the raw action's 7 numbers
