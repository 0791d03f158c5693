"""fit-head's training loop: seeded per step and rank, resumable from its training state, on one
torch thread on CPU, under DDP with torchrun (stages/fit_head.py's docstring).
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from savla_cli.infra import trainstate, ui
from savla_cli.infra.errors import UserError
from savla_cli.infra.threads import one_thread
from savla_cli.train.config import TrainConfig
from savla_cli.train.data import TrainingData, _seed, fit_normalizer, holdout
from savla_cli.train.validation import Validator


RESUME = "resume.safetensors"  # the training state (savla_cli.infra.trainstate: no pickle)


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

    from savla_cli.infra.device import autocast
    from savla_cli.policy.heads_io import save_head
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
        stack.enter_context(one_thread(device))  # one thread, every step (stages/fit_head.py)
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


def _init_distributed(device: str, rank: int, world: int) -> None:
    import torch
    import torch.distributed as dist

    if device.startswith("cuda"):  # nccl's object collectives use the current device
        torch.cuda.set_device(torch.device(device))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
