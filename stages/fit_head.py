"""`fit-head`: train the SAVLA head (or the GR00T-style baseline) by flow matching on cached features.

Recipe (paper Sec. V; GR00T N1.5 per docs/facts.md, "GR00T N1.5 training recipe"): AdamW (betas 0.95, 0.999, weight decay 1e-5),
lr 1e-4, batch 16, 5 % linear warm-up then cosine decay to 0, seeded. The SAVLA head is
conditioned on C0 and the reference points xi(theta_hat) = Rz(theta_hat) xi0 of the features'
canonicalizer (theta_hat = 0 without one); the baseline on C0 and the state of the demo frame,
which is its canonical frame: the paper's full canonicalization wrapper for it acts only at test
time (`savla_cli.policy`).

Determinism and resuming: the batch, the flow noise and dropout of step k are drawn from
generators seeded by (seed, k, rank), so a run resumed from its last saved state reproduces the
uninterrupted run exactly; the resume state also holds the per-step losses of the loss curve's
unfinished window, so the resumed curve is the uninterrupted one too. Checkpoints
(checkpoints/step_<k>/) are complete head folders (`savla_cli.heads_io`); the artifact's top
level holds the last one. With torchrun (WORLD_SIZE > 1)
the ranks train one DistributedDataParallel model (gloo on CPU, nccl on GPU) and rank 0 writes.

Thread count: on CPU the whole training loop runs on one torch thread (`one_thread`), so the
weights are the same bits whatever `torch.set_num_threads` says, and a busy machine does not
collapse it: measured beside one busy process, a step at 2 threads (set back and forth around the
forward and backward pass, the optimizer at 2) ran ~10x slower than at 1 (`bench/contention.py`). With more
threads, oneDNN / MKL split reductions across them and round differently: in the backward pass the
weight gradients of LayerNorm (a sum over batch x tokens) and of linear maps over many rows (e.g.
the SAVLA head's cond_V, the baseline's VL encoder norms); in the forward pass, at the paper's and
the CPU presets' widths, linear maps with a long inner dimension and few rows (the baseline's state
encoder 1024 -> width on 16 rows, the SAVLA FFN's down projection). The heads at CPU sizes gain
little from a second thread, and GPU training is unaffected.

Validation (`val_frac` > 0): a seeded share of each task's demos is held out (every row of those
demos, augmented copies included; at least one demo per task that has two or more, never all of
them) and the normalizer is fitted on the training demos alone. Every `val_every` steps, at step 0
and at the end, the head samples action chunks (K Euler steps from fixed seeded noise, eval mode)
for a fixed seeded set of up to `val_frames` held-out rows; the open-loop error is the mean
absolute difference between the denormalised predicted chunk and the demonstrated one, over the
7 raw action numbers and the chunk's steps inside the episode, in LIBERO's action units (the
controller's [-1, 1] space, in the frame the head is trained in). For scale, the same error of a
zero predictor (no motion, gripper 0) and of the training rows' mean action. The curve is part of
the resume state, so a resumed run reproduces it; validation never touches the training RNGs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from savla_cli import trainstate, ui
from savla_cli.errors import UserError
from savla_cli.store import Artifact, BuildContext, Store, write_json_atomic
from savla_cli.threads import one_thread
from savla_cli.options import options_from

STAGE = "fit-head"
VERSION = 1
KIND = "head"
RESUME = "resume.safetensors"  # the training state (savla_cli.trainstate: no pickle)


@dataclass
class TrainConfig:
    """Optimisation settings; defaults are the paper's (Sec. V) and GR00T N1.5's (docs/facts.md,
    "GR00T N1.5 training recipe")."""

    steps: int = 20000  # Sec. V screens 20K / 40K / 80K steps
    batch: int = 16  # Sec. V
    lr: float = 1e-4  # Sec. V
    weight_decay: float = 1e-5  # GR00T N1.5
    betas: tuple[float, float] = (0.95, 0.999)  # GR00T N1.5
    warmup: float = 0.05  # GR00T N1.5: 5 % linear warm-up, then cosine decay
    seed: int = 0
    checkpoints: list[int] = field(default_factory=list)  # extra steps to keep a checkpoint at
    log_every: int = 10  # steps per point of the loss curve
    save_every: int = 500  # steps between resume states
    # Validation (module docstring); 0 = none, as the paper (the CLI defaults to 0.1).
    val_frac: float = 0.0  # share of each task's demos held out
    val_every: int = 250  # steps between validation points
    val_frames: int = 256  # held-out rows scored per point (fixed, seeded)
    val_seed: int = 0  # seed of the held-out split, its rows and noise (not --seed: heads of other seeds share it)

    def lr_at(self, step: int) -> float:
        warm = max(1, int(round(self.warmup * self.steps)))
        if step < warm:
            return self.lr * (step + 1) / warm
        progress = (step - warm) / max(1, self.steps - warm)
        return self.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _seed(*parts) -> int:
    return int.from_bytes(hashlib.sha256("|".join(map(str, parts)).encode()).digest()[:8], "little") >> 1


class TrainingData:
    """Batches from a features artifact, typed and normalised for one head kind (as tensors)."""

    def __init__(self, reader, kind: str, normalizer, canonical_frame: bool = False):
        from savla_cli.backbones.base import THIRD_PERSON
        from savla_cli.canon.geometry import reference_points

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

        from savla_cli.canon.geometry import rotate_reference_points
        from savla_cli.geometry import (
            rotate_raw_action,
            rotate_raw_state,
            rz,
            typed_action,
            typed_state,
            untyped_action,
        )
        from savla_cli.policy import condition_vectors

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
    from savla_cli.geometry import typed_action
    from savla_cli.normalize import Normalizer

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
    from savla_cli.demos import demo_sort_key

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


class Validator:
    """The open-loop error of sampled chunks on a fixed set of held-out rows (module docstring)."""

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

        from savla_cli.geometry import untyped_action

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
MAX_HORIZON = 256  # longest action chunk fit-head accepts (the paper's is 16)
DEVICE_HELP = "cpu, cuda or cuda:<index>"  # savla_cli.device.DEVICE_HELP


def resolve_device(device: str | None) -> str:
    """The torch device to train on, as a string: the given one after checking it exists, or (None)
    cuda if available, else cpu (`savla_cli.device.resolve_device` with default "auto")."""
    from savla_cli.device import resolve_device as resolve

    return str(resolve(device, default="auto"))


def check_train_config(tc: TrainConfig) -> None:
    """One-line errors for settings no run can train with (before any work)."""
    finite = lambda x: isinstance(x, (int, float)) and math.isfinite(x)  # noqa: E731
    if tc.steps < 1:
        raise UserError(f"--steps: {tc.steps} must be at least 1")
    if tc.batch < 1:
        raise UserError(f"--batch: {tc.batch} must be at least 1")
    if not finite(tc.lr) or tc.lr <= 0:
        raise UserError(f"--lr: {tc.lr} must be a finite number above 0 (the paper's is 1e-4)")
    if not finite(tc.warmup) or not 0 <= tc.warmup < 1:
        raise UserError(f"--warmup: {tc.warmup} must be a fraction of the steps in [0, 1) (GR00T: 0.05)")
    if not finite(tc.weight_decay) or tc.weight_decay < 0:
        raise UserError(f"--weight-decay: {tc.weight_decay} must be a finite number of at least 0 (GR00T: 1e-5)")
    if not finite(tc.val_frac) or not 0 <= tc.val_frac < 1:
        raise UserError(
            f"--val-frac: {tc.val_frac} must be a fraction of each task's demos in [0, 1) (0 = no validation)"
        )
    if tc.val_every < 1:
        raise UserError(f"--val-every: {tc.val_every} must be at least 1 step")
    if tc.val_frames < 1:
        raise UserError(f"--val-frames: {tc.val_frames} must be at least 1")
    bad = [c for c in tc.checkpoints if not 1 <= c <= tc.steps]
    if bad:
        raise UserError(f"--checkpoints: {bad} outside 1-{tc.steps} (--steps)")


def check_head_config(cfg) -> None:
    """One-line errors for head sizes that cannot be built (before any work)."""
    for flag, v in (("--depth", cfg.depth), ("--c0", cfg.c0), ("--c1", cfg.c1), ("--heads", cfg.heads)):
        if v < 1:
            raise UserError(f"{flag}: {v} must be at least 1")
    if cfg.c0 % cfg.heads or cfg.c1 % cfg.heads:
        raise UserError(
            f"--heads {cfg.heads} must divide both --c0 ({cfg.c0}) and --c1 ({cfg.c1}): "
            f"the attention heads split both tracks"
        )
    if not 1 <= cfg.horizon <= MAX_HORIZON:
        raise UserError(f"--horizon: {cfg.horizon} must be 1-{MAX_HORIZON} action steps (the paper's is 16)")
    if cfg.groot_vl_layers < 0:
        raise UserError(f"--vl-layers: {cfg.groot_vl_layers} must be at least 0 (GR00T N1.5: 1)")
    if not (
        isinstance(cfg.groot_dropout, (int, float)) and math.isfinite(cfg.groot_dropout) and 0 <= cfg.groot_dropout < 1
    ):
        raise UserError(f"--dropout: {cfg.groot_dropout} must be a probability in [0, 1) (GR00T N1.5: 0.2)")
    if cfg.groot_heads < 1 or cfg.groot_head_dim < 1:
        raise UserError("the baseline's groot_heads and groot_head_dim must be at least 1")


class NonFiniteLoss(UserError):
    """The training loss became NaN or inf."""


def train(
    reader,
    kind: str,
    head_cfg,
    tc: TrainConfig,
    out: Path | None,
    *,
    resume: bool = True,
    device: str = "cpu",
    rank: int = 0,
    world: int = 1,
    progress: bool = True,
    on_step=None,
    canonical_frame: bool = False,
    action_norm: str | None = None,
    dtype: str = "float32",
    compile: bool = False,
) -> dict:
    """The training loop; rank 0 writes checkpoints and the resume state into `out`.
    `on_step(step, loss)` is called after every step (and may raise to interrupt). Raises
    NonFiniteLoss (a UserError) when the loss becomes NaN or inf. dtype "bfloat16" autocasts the
    loss's forward pass (weights, gradients and optimizer state stay float32; validation samples in
    float32); "float32" is the plain code path. compile: the loss's forward pass runs through
    `torch.compile` (inductor fuses the pointwise operations and copies; one process only;
    validation stays eager). Its losses agree with eager ones to ~1e-7 relative, not bit for bit."""
    import torch

    from savla_cli.device import autocast
    from savla_cli.heads_io import save_head
    from savla_cli.models import HEADS
    from savla_cli.models.flow import flow_matching_loss

    split = holdout(reader, tc.val_frac, tc.val_seed) if tc.val_frac > 0 else None
    held = split is not None and len(split["val_rows"]) > 0
    norm = fit_normalizer(reader, kind, split["train_episodes"] if held else None, action_norm)
    data = TrainingData(reader, kind, norm, canonical_frame)
    torch.manual_seed(tc.seed)  # identical initial weights on every rank
    head = HEADS[kind](head_cfg).to(device)
    opt = torch.optim.AdamW(head.parameters(), lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay)
    # "window": the per-step losses since the last loss-curve point (resumed with the state)
    state = {"step": 0, "losses": [], "window": [], "data_s": 0.0, "compute_s": 0.0}
    if split is not None:
        state["val_curve"] = []
    if split is not None and not held and rank == 0:
        ui.log("fit-head: no task has 2 or more demos, so none is held out: training on all, no validation")
    validate = Validator(data, split, tc, head_cfg, device) if held and rank == 0 else None
    train_rows = split["train_rows"] if held else None
    resume_path = out / RESUME if out is not None else None
    saved = None
    if resume and resume_path is not None and resume_path.exists():
        saved = trainstate.load(resume_path)  # on the CPU; load_state_dict puts each tensor where it belongs
    if world > 1:  # rank 0 alone owns the resume state: hand it to every rank
        import torch.distributed as dist

        box = [saved]
        dist.broadcast_object_list(box, src=0)
        saved = box[0]
    if saved is not None:
        head.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        state = saved["state"]
        state.setdefault("window", [])  # a resume state from before the window was saved
        if rank == 0:
            ui.log(f"resuming fit-head at step {state['step']} of {tc.steps}")
    model = head
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(head, device_ids=[device] if device.startswith("cuda") else None)
    net = _loss_net(model, head, compile)  # what the loss calls: the head, compiled, or through DDP
    meta_common = {"features": None, "train": asdict(tc)}
    keep = sorted(set(tc.checkpoints) | {tc.steps})

    def save_resume():
        if rank == 0 and out is not None:
            trainstate.save(resume_path, {"model": head.state_dict(), "opt": opt.state_dict(), "state": state})

    head.train()
    t_last, s_last = time.perf_counter(), state["step"]
    with contextlib.ExitStack() as stack:  # the bar closes on every path, an exception's included
        stack.enter_context(one_thread(device))  # one thread, every step (module docstring)
        bar = stack.enter_context(ui.progress("fit-head")) if progress and rank == 0 else None
        tid = bar.add_task("steps", total=tc.steps, completed=state["step"], info="") if bar else None
        if validate is not None and not state["val_curve"]:
            state["val_curve"].append(validate(head, 0))
        while state["step"] < tc.steps:
            k = state["step"]
            t0 = time.perf_counter()
            rng = np.random.default_rng(_seed(tc.seed, "batch", k, rank))
            rows = (
                reader.sample(tc.batch, rng)
                if train_rows is None
                else train_rows[rng.integers(0, len(train_rows), size=tc.batch)]
            )
            b = data.batch(rows, head_cfg.horizon)
            b = {n: v.to(device) for n, v in b.items()}
            t1 = time.perf_counter()
            for g in opt.param_groups:
                g["lr"] = tc.lr_at(k)
            torch.manual_seed(_seed(tc.seed, "dropout", k, rank))
            gen = torch.Generator(device=device).manual_seed(_seed(tc.seed, "noise", k, rank))
            with autocast(device, dtype):  # a no-op for float32
                loss = flow_matching_loss(
                    net, b["a_vec"], b["a_sca"], b["s_vec"], b["s_sca"], b["c_sca"], b["c_vec"], b["c_mask"], gen
                )
            loss = loss.float()
            value = float(loss.detach())
            if not math.isfinite(value):
                raise NonFiniteLoss(
                    f"fit-head: the training loss became {value} at step {k + 1} of "
                    f"{tc.steps} (lr {tc.lr_at(k):.3g}); nothing was stored: lower --lr, or "
                    f"check the features for NaN or inf"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            state["data_s"] += t1 - t0
            state["compute_s"] += t2 - t1
            state["window"].append(value)
            state["step"] = k + 1
            if state["step"] % tc.log_every == 0 or state["step"] == tc.steps:
                state["losses"].append([state["step"], float(np.mean(state["window"]))])
                state["window"] = []
            if validate is not None and (state["step"] % tc.val_every == 0 or state["step"] == tc.steps):
                state["val_curve"].append(validate(head, state["step"]))
            if bar is not None and (state["step"] % 5 == 0 or state["step"] == tc.steps):
                now = time.perf_counter()
                rate = (state["step"] - s_last) / max(now - t_last, 1e-9)
                bar.update(
                    tid,
                    completed=state["step"],
                    info=f"loss {state['losses'][-1][1] if state['losses'] else float(loss.detach()):.4f}  {rate:.1f} steps/s",
                )
            if rank == 0 and out is not None:
                if state["step"] in keep:
                    save_head(
                        out / "checkpoints" / f"step_{state['step']:07d}",
                        head,
                        kind,
                        head_cfg,
                        norm,
                        dict(meta_common, step=state["step"]),
                    )
                if state["step"] % tc.save_every == 0 or state["step"] in keep:
                    save_resume()
            if on_step is not None:
                on_step(state["step"], state["window"][-1] if state["window"] else state["losses"][-1][1])
    return {
        "head": head,
        "normalizer": norm,
        "state": state,
        "split": split if held else None,
        "val_rows": int(len(validate.rows)) if validate is not None else 0,
    }


def _loss_net(model, head, compile: bool):
    """The module the flow-matching loss calls (it reads `.cfg` and calls it): the head itself
    (`head.loss` is that loss on the head), the head through `torch.compile` (its attributes are
    the head's; it compiles at its first step), or the DDP wrapper, so its gradient hooks
    all-reduce."""
    import torch

    if compile:
        return torch.compile(head, dynamic=False)
    if model is head:
        return head

    class _Through:
        cfg = head.cfg

        def __call__(self, *args):
            return model(*args)

    return _Through()


def head_config(reader, overrides: dict, match_budget: bool | str = False):
    """HeadConfig with the paper's defaults, cond_dim from the features (`reader`, or an int), and
    the given overrides; with `match_budget` the baseline's head width is chosen from SAVLA's
    parameter count at this cond_dim: True or "total" matches the totals, as the paper does
    (100.8 M vs 103.3 M), "trunk" gives the baseline's DiT at least SAVLA's trunk
    (`models.budget_matched`)."""
    from savla_cli.heads_io import config_from_dict
    from savla_cli.models import HeadConfig, budget_matched

    d = asdict(HeadConfig())
    d.update({k: v for k, v in overrides.items() if v is not None})
    d["cond_dim"] = reader if isinstance(reader, int) else reader.dim
    cfg = config_from_dict(d)
    check_head_config(cfg)
    if not match_budget:
        return cfg
    return budget_matched(cfg, "total" if match_budget is True else match_budget)


VAL_FIELDS = ("val_frac", "val_every", "val_frames", "val_seed")  # hashed only when val_frac > 0


def check_run_args(head: str, state_frame: str, action_norm: str | None, match_budget) -> None:
    from savla_cli.models import HEADS, MATCH_SCOPES
    from savla_cli.normalize import ACTION_NORMS

    if head not in HEADS:
        raise UserError(f"--head: '{head}' must be one of {', '.join(HEADS)}")
    if state_frame not in ("observed", "canonical"):
        raise UserError(f"--state-frame: '{state_frame}' must be observed or canonical")
    if state_frame == "canonical" and head != "groot":
        raise UserError(
            "--state-frame canonical is for the groot head; the SAVLA head is equivariant and "
            "takes the state in the observed frame with the rotated reference points"
        )
    if action_norm is not None and action_norm not in ACTION_NORMS:
        raise UserError(f"--action-norm: '{action_norm}' must be one of {', '.join(ACTION_NORMS)}")
    if head == "savla" and action_norm not in (None, "rms"):
        raise UserError(
            "--action-norm minmax is for the groot head: per-axis min-max scaling of the SAVLA "
            "head's action vectors would break its equivariance; use rms (its default)"
        )
    if match_budget not in (True, False) and match_budget not in MATCH_SCOPES:
        raise UserError(f"--match-scope: '{match_budget}' must be one of {', '.join(MATCH_SCOPES)}")


@dataclass(frozen=True)
class Options:
    """fit-head's knobs, checked on construction (before any features are read): a bad value
    raises the one-line UserError naming its flag. `config`: HeadConfig overrides (a preset of
    cli.head.PRESETS; its "match_scope" is the scope `match_budget=True` then uses); `train_config`:
    the optimisation (None: TrainConfig()); `match_budget`: see head_config; `state_frame`
    (baseline only): "observed" trains on each row's state and actions as recorded or augmented,
    "canonical" first rotates them by Rz(-theta_hat_row), the frame the full canonicalization
    wrapper gives the baseline at test time (rows whose front end was the canonicalizer, e.g.
    consistent-training features); `action_norm`: "rms" or "minmax" for the action vectors (None =
    the head's default, `normalize`). `device` and `progress` are execution knobs, not hashed;
    `dtype` ("float32" or "bfloat16": autocast of the training forward pass) is hashed only when
    not float32, and `compile` (torch.compile of that pass) only when on, so existing ids stay as
    they were."""

    head: str = "savla"
    config: dict | None = None
    train_config: TrainConfig | None = None
    match_budget: bool | str = True
    state_frame: str = "observed"
    action_norm: str | None = None
    device: str | None = None  # cpu, cuda, cuda:<index>, auto (`resolve_device`; None: cuda if available). Not hashed
    progress: bool = True  # not hashed
    dtype: str = "float32"  # float32 or bfloat16; hashed only when not float32
    compile: bool = False  # torch.compile the training forward pass; hashed only when on

    def __post_init__(self):
        from savla_cli.device import resolve_dtype

        resolve_device(self.device)
        resolve_dtype(self.dtype)
        if self.compile and int(os.environ.get("WORLD_SIZE", "1")) > 1:
            raise UserError("--compile: works in one process; run without torchrun, or without --compile")
        if self.train_config is None:
            object.__setattr__(self, "train_config", TrainConfig())
        check_run_args(self.head, self.state_frame, self.action_norm, self.budget())
        check_train_config(self.train_config)
        head_config(0, self.overrides())  # sizes checked before the features are read (cond_dim comes from them)

    def overrides(self) -> dict:
        """The HeadConfig overrides (the preset's match_scope left out)."""
        return {k: v for k, v in (self.config or {}).items() if k != "match_scope"}

    def budget(self) -> bool | str:
        """match_budget, a preset's scope in place of True."""
        scope = (self.config or {}).get("match_scope")
        return scope if self.match_budget is True and scope is not None else self.match_budget

    def head_config(self, cond_dim: int):
        """The HeadConfig trained at the features' width `cond_dim`."""
        return head_config(cond_dim, self.overrides(), match_budget=self.budget())

    def train_params(self) -> dict:
        """The hashed TrainConfig: checkpoints sorted and deduplicated; without validation
        (val_frac 0) the parameters (and id) of a run from before validation existed."""
        tc = self.train_config
        d = asdict(tc)
        d["checkpoints"] = sorted(set(tc.checkpoints))
        if tc.val_frac == 0:
            for k in VAL_FIELDS:
                d.pop(k)
        return d

    def params(self, cfg, world: int = 1) -> dict:
        """The artifact's hashed params, given the HeadConfig (`head_config(features' width)`) and the
        torchrun world size. state_frame and action_norm only when not the default, so ids stay as
        they were."""
        from savla_cli.normalize import default_action_norm

        p = {"head": self.head, "config": asdict(cfg), "train": self.train_params(), "world_size": world}
        if self.state_frame != "observed":
            p["state_frame"] = self.state_frame
        if self.action_norm is not None and self.action_norm != default_action_norm(self.head):
            p["action_norm"] = self.action_norm
        if self.compile:  # other numbers (~1e-7 relative per step), so another artifact
            p["compile"] = True
        from savla_cli.device import hash_dtype

        return hash_dtype(p, self.dtype)

    def dtype_name(self) -> str:
        """The canonical --dtype name ("bf16" -> "bfloat16")."""
        from savla_cli.device import canonical_dtype

        return canonical_dtype(self.dtype)


def run(
    store: Store,
    features: Artifact,
    options: Options | None = None,
    *,
    name: str | None = None,
    force: bool = False,
    **knobs,
) -> Artifact:
    """Train (or find) a head on a features artifact. The knobs are `Options` (given whole, or as
    keyword arguments: run(store, feats, head="groot", config=PRESETS["cpu"], train_config=tc)).
    Under torchrun the ranks other than 0 train alongside rank 0 and return None. The features
    reader is closed when it returns or raises."""
    from savla_cli.features import FeatureReader

    opts = options_from(Options, options, knobs, "fit_head.run")
    device = resolve_device(opts.device)
    if device == "cuda" and int(os.environ.get("WORLD_SIZE", "1")) > 1:  # torchrun: one GPU per local rank
        device = resolve_device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
    with contextlib.closing(FeatureReader(features.path, preload=_fits_in_memory(features))) as reader:
        return _run(store, features, opts, reader, device, name=name, force=force)


def _run(
    store: Store, features: Artifact, opts: Options, reader, device: str, *, name: str | None, force: bool
) -> Artifact | None:
    import torch

    from savla_cli.heads_io import save_head
    from savla_cli.models import HEADS, param_count, param_split
    from savla_cli.normalize import default_action_norm
    from savla_cli.plots import plot_losses, plot_train_val

    head, tc, state_frame, action_norm, progress = (
        opts.head,
        opts.train_config,
        opts.state_frame,
        opts.action_norm,
        opts.progress,
    )
    cfg = opts.head_config(reader.dim)
    dtype = opts.dtype_name()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    tc_dict = opts.train_params()
    params = opts.params(cfg, world)
    backbone = {"name": reader.backbone, "options": reader.backbone_options}
    canon_id = reader.attrs.get("canon") or None
    if world > 1:
        import torch.distributed as dist

        from savla_cli.store import artifact_id

        _init_distributed(device, rank, world)
        aid = artifact_id(STAGE, VERSION, params, {"features": features.id})
        box = [(store.root / STAGE / aid / "manifest.json").is_file() and not force]
        dist.broadcast_object_list(box, src=0)  # rank 0's view of the store decides for all
        if box[0]:
            return store.get(aid) if rank == 0 else None
        if rank != 0:  # the other ranks train alongside rank 0, which alone owns the artifact
            train(
                reader,
                head,
                cfg,
                tc,
                None,
                device=device,
                rank=rank,
                world=world,
                progress=False,
                canonical_frame=state_frame == "canonical",
                action_norm=action_norm,
                dtype=dtype,
            )
            return None

    def work(tmp: Path, ctx: BuildContext) -> dict:
        import shutil

        t0 = time.perf_counter()
        try:
            res = train(
                reader,
                head,
                cfg,
                tc,
                tmp,
                resume=ctx.resumed,
                device=device,
                rank=rank,
                world=world,
                progress=progress,
                canonical_frame=state_frame == "canonical",
                action_norm=action_norm,
                dtype=dtype,
                compile=opts.compile,
            )
        except NonFiniteLoss:  # a resume would only diverge again: leave nothing of this build behind
            for p in tmp.iterdir():
                shutil.rmtree(p) if p.is_dir() else p.unlink()
            raise
        wall = time.perf_counter() - t0
        meta = {
            "features": features.id,
            "canon": canon_id,
            "backbone": backbone,
            "image_size": int(reader.layout.image_size[0]),
            "train": tc_dict,
            "step": tc.steps,
        }
        if res["split"] is not None:
            meta["val_demos"] = res["split"]["demos"]
        save_head(tmp, res["head"], head, cfg, res["normalizer"], meta)
        for ck in sorted((tmp / "checkpoints").glob("step_*")):  # checkpoints carry the same provenance
            m = json.loads((ck / "head.json").read_text())
            m.update({k: v for k, v in meta.items() if k != "step"})
            write_json_atomic(ck / "head.json", m)  # whole or not at all: a kill here must leave it readable
        (tmp / RESUME).unlink(missing_ok=True)
        st = res["state"]
        steps, losses = zip(*st["losses"]) if st["losses"] else ((), ())
        plot_losses(tmp / "loss.png", {f"{head} head": (list(steps), list(losses))}, "flow-matching loss")
        busy = st["compute_s"] / max(st["compute_s"] + st["data_s"], 1e-9)
        extra = {}
        if "val_curve" in st:  # validation was asked for (val_frac > 0)
            split = res["split"]
            extra = {
                "val_curve": st["val_curve"],
                "final_val_err": st["val_curve"][-1]["val_err"] if st["val_curve"] else None,
                "final_val_err_parts": (
                    {k: st["val_curve"][-1][f"val_err_{k}"] for k in PARTS}
                    if st["val_curve"] and "val_err_xyz" in st["val_curve"][-1]
                    else None
                ),
                "val": {
                    "frac": tc.val_frac,
                    "every": tc.val_every,
                    "seed": tc.val_seed,
                    "frames": res["val_rows"],
                    "metric": VAL_METRIC,
                    "demos": split["demos"] if split else [],
                    "train_demos": (int(len(split["train_episodes"])) if split else len(reader.episodes["demo"])),
                    "val_demos": int(len(split["val_episodes"])) if split else 0,
                },
            }
            if st["val_curve"]:
                plot_train_val(tmp / "curves.png", (list(steps), list(losses)), st["val_curve"], f"{head} head")
        return {
            "head": head,
            "params": param_count(HEADS[head], cfg),
            "param_split": param_split(HEADS[head], cfg),
            "action_norm": action_norm or default_action_norm(head),
            **extra,
            "steps": tc.steps,
            "final_loss": losses[-1] if losses else None,
            "loss_curve": st["losses"],
            "compute_fraction": busy,
            "data_s": round(st["data_s"], 3),
            "compute_s": round(st["compute_s"], 3),
            "steps_per_s": tc.steps / max(st["compute_s"] + st["data_s"], 1e-9),
            "wall_s_this_run": round(wall, 2),
            "device": device,
            "dtype": dtype,
            "compiled": opts.compile,
            "world_size": world,
            "threads": 1 if device == "cpu" else torch.get_num_threads(),
            "checkpoints": sorted(p.name for p in (tmp / "checkpoints").glob("step_*")),
        }

    return store.build(
        STAGE,
        version=VERSION,
        kind=KIND,
        params=params,
        inputs={"features": features},
        work=work,
        name=name,
        force=force,
        resumable=True,
    )


def _fits_in_memory(features: Artifact, budget: float = 4e9) -> bool:
    size = sum(f["size"] for f in features.manifest.get("files", []) if f["path"].startswith("tokens/"))
    return size * 4 < budget  # float16 on disk, gzip'd: allow for decompression and float32 copies


def _init_distributed(device: str, rank: int, world: int) -> None:
    import torch
    import torch.distributed as dist

    if device.startswith("cuda"):  # nccl's object collectives use the current device
        torch.cuda.set_device(torch.device(device))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
