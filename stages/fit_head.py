"""`fit-head`: train the SAVLA head (or the GR00T-style baseline) by flow matching on cached features.

Recipe (paper Sec. V; GR00T N1.5 per docs/facts.md, "GR00T N1.5 training recipe"): AdamW (betas 0.95, 0.999, weight decay 1e-5),
lr 1e-4, batch 16, 5 % linear warm-up then cosine decay to 0, seeded. The SAVLA head is
conditioned on C0 and the reference points xi(theta_hat) = Rz(theta_hat) xi0 of the features'
canonicalizer (theta_hat = 0 without one); the baseline on C0 and the state of the demo frame,
which is its canonical frame: the paper's full canonicalization wrapper for it acts only at test
time (`savla_cli.policy.closed_loop`).

Determinism and resuming: the batch, the flow noise and dropout of step k are drawn from
generators seeded by (seed, k, rank), so a run resumed from its last saved state reproduces the
uninterrupted run exactly; the resume state also holds the per-step losses of the loss curve's
unfinished window, so the resumed curve is the uninterrupted one too. Checkpoints
(checkpoints/step_<k>/) are complete head folders (`savla_cli.policy.heads_io`); the artifact's top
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
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, BuildContext, Store, write_json_atomic
from savla_cli.infra.options import options_from
from savla_cli.train.loop import NonFiniteLoss, RESUME, _init_distributed, train
from savla_cli.train.validation import PARTS, VAL_METRIC
from savla_cli.train.config import TrainConfig, check_run_args, check_train_config, head_config, resolve_device

STAGE = "fit-head"
VERSION = 1
KIND = "head"


VAL_FIELDS = ("val_frac", "val_every", "val_frames", "val_seed")  # hashed only when val_frac > 0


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
        from savla_cli.infra.device import resolve_dtype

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
        from savla_cli.policy.normalize import default_action_norm

        p = {"head": self.head, "config": asdict(cfg), "train": self.train_params(), "world_size": world}
        if self.state_frame != "observed":
            p["state_frame"] = self.state_frame
        if self.action_norm is not None and self.action_norm != default_action_norm(self.head):
            p["action_norm"] = self.action_norm
        if self.compile:  # other numbers (~1e-7 relative per step), so another artifact
            p["compile"] = True
        from savla_cli.infra.device import hash_dtype

        return hash_dtype(p, self.dtype)

    def dtype_name(self) -> str:
        """The canonical --dtype name ("bf16" -> "bfloat16")."""
        from savla_cli.infra.device import canonical_dtype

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
    from savla_cli.formats.features import FeatureReader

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

    from savla_cli.policy.heads_io import save_head
    from savla_cli.models import HEADS, param_count, param_split
    from savla_cli.policy.normalize import default_action_norm
    from savla_cli.report.plots import plot_losses, plot_train_val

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

        from savla_cli.infra.store import artifact_id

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
