"""`fit-head`: train the SAVLA head (or the GR00T-style baseline) by flow matching on cached features.

Recipe (paper Sec. V, GR00T N1.5 per ANCHORS.md): AdamW (betas 0.95, 0.999, weight decay 1e-5),
lr 1e-4, batch 16, 5 % linear warm-up then cosine decay to 0, seeded. The SAVLA head is
conditioned on C0 and the reference points xi(theta_hat) = Rz(theta_hat) xi0 of the features'
canonicalizer (theta_hat = 0 without one); the baseline on C0 and the state of the demo frame,
which is its canonical frame: the paper's full canonicalization wrapper for it acts only at test
time (`savla_cli.policy`).

Determinism and resuming: the batch, the flow noise and dropout of step k are drawn from
generators seeded by (seed, k, rank), so a run resumed from its last saved state reproduces the
uninterrupted run exactly. Checkpoints (checkpoints/step_<k>/) are complete head folders
(`savla_cli.heads_io`); the artifact's top level holds the last one. With torchrun (WORLD_SIZE > 1)
the ranks train one DistributedDataParallel model (gloo on CPU, nccl on GPU) and rank 0 writes.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from savla_cli import ui
from savla_cli.errors import UserError
from savla_cli.store import Artifact, BuildContext, Store

STAGE = "fit-head"
VERSION = 1
KIND = "head"
RESUME = "resume.pt"


@dataclass
class TrainConfig:
    """Optimisation settings; defaults are the paper's (Sec. V) and GR00T N1.5's (ANCHORS.md)."""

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
                    raise UserError("--features: the features have no camera geometry per task, which the SAVLA "
                                    "head's reference points need; rebuild them with cache-features from LIBERO demos")
                xi0.append(np.zeros((len(self.tp_index), 3)))
            else:
                xi0.append(reference_points(cam, reader.layout.patch_centers))
        self.xi0 = np.stack(xi0)  # (T, N_3p, 3)

    def batch(self, rows: np.ndarray, horizon: int):
        import torch

        from savla_cli.geometry import rotate_raw_action, rotate_raw_state, rz, typed_action, typed_state
        from savla_cli.policy import condition_vectors

        b = self.r.batch(rows, horizon=horizon)
        th = np.nan_to_num(b["theta_hat"].astype(np.float64), nan=0.0)  # (B,)
        s_vec, s_sca, a_vec, a_sca = b["state_vec"], b["state_sca"], b["action_vec"], b["action_sca"]
        if self.kind == "savla":
            xi = np.einsum("bij,bnj->bni", rz(th), self.xi0[b["task"]])  # Eq. anchors, (B, N_3p, 3)
        else:  # the baseline ignores C1
            xi = self.xi0[b["task"]]
            if self.canonical_frame and np.any(th != 0):  # the full canonicalization wrapper, at training
                R = rz(-th)  # (B, 3, 3)
                s_vec, s_sca = typed_state(rotate_raw_state(b["state_raw"], R, b["c_ws"]), b["c_ws"])
                a_vec, a_sca = typed_action(rotate_raw_action(b["action_raw"], R[:, None]))
        c_vec = condition_vectors(b["C0"].shape[1], self.tp_index, xi)
        f = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))  # noqa: E731
        n = self.norm
        return {"a_vec": n.apply("a_vec", f(a_vec)), "a_sca": n.apply("a_sca", f(a_sca)),
                "s_vec": n.apply("s_vec", f(s_vec)), "s_sca": n.apply("s_sca", f(s_sca)),
                "c_sca": f(b["C0"]), "c_vec": f(c_vec), "c_mask": torch.from_numpy(b["C0_mask"])}


def fit_normalizer(reader, kind: str):
    """Statistics over every row of the features (typed, in each row's frame)."""
    from savla_cli.geometry import typed_action
    from savla_cli.normalize import Normalizer

    a_vec, a_sca = typed_action(reader.steps["action_raw"])
    return Normalizer.fit(kind, reader.rows["state_vec"], reader.rows["state_sca"], a_vec, a_sca)


def train(reader, kind: str, head_cfg, tc: TrainConfig, out: Path | None, *, resume: bool = True,
          device: str = "cpu", rank: int = 0, world: int = 1, progress: bool = True, on_step=None,
          canonical_frame: bool = False) -> dict:
    """The training loop; rank 0 writes checkpoints and the resume state into `out`.
    `on_step(step, loss)` is called after every step (and may raise to interrupt)."""
    import torch

    from savla_cli.heads_io import save_head
    from savla_cli.models import HEADS

    norm = fit_normalizer(reader, kind)
    data = TrainingData(reader, kind, norm, canonical_frame)
    torch.manual_seed(tc.seed)  # identical initial weights on every rank
    head = HEADS[kind](head_cfg).to(device)
    opt = torch.optim.AdamW(head.parameters(), lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay)
    state = {"step": 0, "losses": [], "data_s": 0.0, "compute_s": 0.0}
    resume_path = out / RESUME if out is not None else None
    saved = None
    if resume and resume_path is not None and resume_path.exists():
        saved = torch.load(resume_path, map_location=device, weights_only=False)
    if world > 1:  # rank 0 alone owns the resume state: hand it to every rank
        import torch.distributed as dist

        box = [saved]
        dist.broadcast_object_list(box, src=0)
        saved = box[0]
    if saved is not None:
        head.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        state = saved["state"]
        if rank == 0:
            ui.log(f"resuming fit-head at step {state['step']} of {tc.steps}")
    model = head
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(head, device_ids=[device] if device.startswith("cuda") else None)
    meta_common = {"features": None, "train": asdict(tc)}
    keep = sorted(set(tc.checkpoints) | {tc.steps})

    def save_resume():
        if rank == 0 and out is not None:
            tmp = out / f".{RESUME}.tmp"
            torch.save({"model": head.state_dict(), "opt": opt.state_dict(), "state": state}, tmp)
            os.replace(tmp, resume_path)

    head.train()
    t_last, s_last = time.perf_counter(), state["step"]
    window: list[float] = []
    bar_cm = ui.progress("fit-head") if progress and rank == 0 else None
    bar = bar_cm.__enter__() if bar_cm else None
    tid = bar.add_task("steps", total=tc.steps, completed=state["step"], info="") if bar else None
    try:
        while state["step"] < tc.steps:
            k = state["step"]
            t0 = time.perf_counter()
            rng = np.random.default_rng(_seed(tc.seed, "batch", k, rank))
            b = data.batch(reader.sample(tc.batch, rng), head_cfg.horizon)
            b = {n: v.to(device) for n, v in b.items()}
            t1 = time.perf_counter()
            for g in opt.param_groups:
                g["lr"] = tc.lr_at(k)
            torch.manual_seed(_seed(tc.seed, "dropout", k, rank))
            gen = torch.Generator(device=device).manual_seed(_seed(tc.seed, "noise", k, rank))
            loss = head.loss(b["a_vec"], b["a_sca"], b["s_vec"], b["s_sca"], b["c_sca"], b["c_vec"], b["c_mask"],
                             generator=gen) if world == 1 else _ddp_loss(model, head, b, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            state["data_s"] += t1 - t0
            state["compute_s"] += t2 - t1
            window.append(float(loss.detach()))
            state["step"] = k + 1
            if state["step"] % tc.log_every == 0 or state["step"] == tc.steps:
                state["losses"].append([state["step"], float(np.mean(window))])
                window = []
            if bar is not None and (state["step"] % 5 == 0 or state["step"] == tc.steps):
                now = time.perf_counter()
                rate = (state["step"] - s_last) / max(now - t_last, 1e-9)
                bar.update(tid, completed=state["step"],
                           info=f"loss {state['losses'][-1][1] if state['losses'] else float(loss.detach()):.4f}  {rate:.1f} steps/s")
            if rank == 0 and out is not None:
                if state["step"] in keep:
                    save_head(out / "checkpoints" / f"step_{state['step']:07d}", head, kind, head_cfg, norm,
                              dict(meta_common, step=state["step"]))
                if state["step"] % tc.save_every == 0 or state["step"] in keep:
                    save_resume()
            if on_step is not None:
                on_step(state["step"], window[-1] if window else state["losses"][-1][1])
    finally:
        if bar_cm:
            bar_cm.__exit__(None, None, None)
    return {"head": head, "normalizer": norm, "state": state}


def _ddp_loss(model, head, b, gen):
    """The flow-matching loss through the DDP wrapper (so its gradient hooks all-reduce)."""
    from savla_cli.models.flow import flow_matching_loss

    class _Through:
        cfg = head.cfg

        def __call__(self, *args):
            return model(*args)

    return flow_matching_loss(_Through(), b["a_vec"], b["a_sca"], b["s_vec"], b["s_sca"], b["c_sca"], b["c_vec"],
                              b["c_mask"], gen)


def head_config(reader, overrides: dict, match_budget: bool = False):
    """HeadConfig with the paper's defaults, cond_dim from the features, and the given overrides;
    with `match_budget` the baseline's head width is chosen so that both heads have the same
    parameter count at this cond_dim, as the paper matches them (100.8 M vs 103.3 M)."""
    from savla_cli.heads_io import config_from_dict
    from savla_cli.models import HeadConfig, budget_matched

    d = asdict(HeadConfig())
    d.update({k: v for k, v in overrides.items() if v is not None})
    d["cond_dim"] = reader.dim
    cfg = config_from_dict(d)
    return budget_matched(cfg) if match_budget else cfg


def run(store: Store, features: Artifact, *, head: str = "savla", config: dict | None = None,
        train_config: TrainConfig | None = None, match_budget: bool = True, state_frame: str = "observed",
        device: str | None = None, name: str | None = None, force: bool = False, progress: bool = True) -> Artifact:
    """Train (or find) a head. state_frame (baseline only): "observed" trains on each row's state and
    actions as recorded or augmented; "canonical" first rotates them by Rz(-theta_hat_row), the frame
    the full canonicalization wrapper gives the baseline at test time (rows whose front end was the
    canonicalizer, e.g. consistent-training features)."""
    import torch

    from savla_cli.features import FeatureReader
    from savla_cli.heads_io import save_head
    from savla_cli.models import HEADS, param_count
    from savla_cli.plots import plot_losses

    if head not in HEADS:
        raise UserError(f"--head: '{head}' must be one of {', '.join(HEADS)}")
    if state_frame not in ("observed", "canonical"):
        raise UserError(f"--state-frame: '{state_frame}' must be observed or canonical")
    if state_frame == "canonical" and head != "groot":
        raise UserError("--state-frame canonical is for the groot head; the SAVLA head is equivariant and "
                        "takes the state in the observed frame with the rotated reference points")
    tc = train_config or TrainConfig()
    if tc.steps < 1 or tc.batch < 1 or tc.lr <= 0:
        raise UserError("--steps and --batch must be at least 1 and --lr positive")
    bad = [c for c in tc.checkpoints if not 1 <= c <= tc.steps]
    if bad:
        raise UserError(f"--checkpoints: {bad} outside 1-{tc.steps} (--steps)")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    reader = FeatureReader(features.path, preload=_fits_in_memory(features))
    cfg = head_config(reader, config or {}, match_budget=match_budget)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    tc_dict = asdict(tc)
    tc_dict["checkpoints"] = sorted(set(tc.checkpoints))
    params = {"head": head, "config": asdict(cfg), "train": tc_dict, "world_size": world}
    if state_frame != "observed":
        params["state_frame"] = state_frame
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
            train(reader, head, cfg, tc, None, device=device, rank=rank, world=world, progress=False,
                  canonical_frame=state_frame == "canonical")
            return None

    def work(tmp: Path, ctx: BuildContext) -> dict:
        t0 = time.perf_counter()
        res = train(reader, head, cfg, tc, tmp, resume=ctx.resumed, device=device, rank=rank, world=world,
                    progress=progress, canonical_frame=state_frame == "canonical")
        wall = time.perf_counter() - t0
        meta = {"features": features.id, "canon": canon_id, "backbone": backbone,
                "image_size": int(reader.layout.image_size[0]), "train": tc_dict, "step": tc.steps}
        save_head(tmp, res["head"], head, cfg, res["normalizer"], meta)
        for ck in sorted((tmp / "checkpoints").glob("step_*")):  # checkpoints carry the same provenance
            m = json.loads((ck / "head.json").read_text())
            m.update({k: v for k, v in meta.items() if k != "step"})
            (ck / "head.json").write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
        (tmp / RESUME).unlink(missing_ok=True)
        st = res["state"]
        steps, losses = zip(*st["losses"]) if st["losses"] else ((), ())
        plot_losses(tmp / "loss.png", {f"{head} head": (list(steps), list(losses))}, "flow-matching loss")
        busy = st["compute_s"] / max(st["compute_s"] + st["data_s"], 1e-9)
        return {"head": head, "params": param_count(HEADS[head], cfg), "steps": tc.steps,
                "final_loss": losses[-1] if losses else None, "loss_curve": st["losses"],
                "compute_fraction": busy, "data_s": round(st["data_s"], 3), "compute_s": round(st["compute_s"], 3),
                "steps_per_s": tc.steps / max(st["compute_s"] + st["data_s"], 1e-9), "wall_s_this_run": round(wall, 2),
                "device": device, "world_size": world, "threads": torch.get_num_threads(),
                "checkpoints": sorted(p.name for p in (tmp / "checkpoints").glob("step_*"))}

    return store.build(STAGE, version=VERSION, kind=KIND, params=params, inputs={"features": features}, work=work,
                       name=name, force=force, resumable=True)


def _fits_in_memory(features: Artifact, budget: float = 4e9) -> bool:
    size = sum(f["size"] for f in features.manifest.get("files", []) if f["path"].startswith("tokens/"))
    return size * 4 < budget  # float16 on disk, gzip'd: allow for decompression and float32 copies


def _init_distributed(device: str, rank: int, world: int) -> None:
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
