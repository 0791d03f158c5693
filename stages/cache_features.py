"""`cache-features`: run the frozen backbone once over a demos artifact into a features artifact.

Rows are the recorded frames (copy 0), each optionally followed by rotated copies:
- `augment_warped` copies at theta ~ U(-augment_deg, augment_deg): the third-person image warped
  by the plane homography, warp(x, H(theta)^-1), state and actions rotated by R_z(theta) about
  c_ws (Table 2's warped baseline);
- or, with `rerendered` (a rerender artifact of these demos), one copy per non-zero angle of the
  rerender: its third-person render at that angle, the wrist image and instruction of the demo,
  the state as rerender recorded it in the rotated frame (`states8`), the actions rotated by
  R_z(theta) (checked against rerender's `actions`) (Table 2's re-rendered baseline). The
  recording stays in as copy 0, as with warped copies: rerender's 0 degree render is that frame.
With a canonicalizer (`canon`), every third-person image goes through eval's front end
(`savla_cli.policy.frontend.front_end`: theta_hat, then warp(x, H(theta_hat))) before the backbone, and
theta_hat is kept. recipe="consistent" (canonicalization-consistent training, beyond the paper) is
that front end applied to every row of the
re-rendered set (the recording included: eval canonicalizes at 0 degrees too), so the head trains
on the views it meets at test time; `consistent_angle="true"` warps with the true angle instead
of theta_hat (the front end's oracle-angle mode).
Work is written in parts of `rows_per_part` rows; an interrupted build resumes at the first
missing part. The format is documented in `savla_cli/formats/features.py`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from savla_cli.formats import demos as D
from savla_cli.formats import features as F
from savla_cli.policy import frontend
from savla_cli.infra.errors import UserError
from savla_cli.geometry.rotations import rz
from savla_cli.geometry.state_action import rotate_raw_action, rotate_raw_state, typed_action, typed_state
from savla_cli.formats.rerendered import Rerendered
from savla_cli.infra.store import Artifact, BuildContext, Store
from savla_cli.infra.threads import default_threads
from savla_cli.infra.options import options_from

STAGE = "cache-features"
VERSION = 1
TOKEN_DTYPES = ("float16", "float32")
RECIPES = ("paper", "consistent")  # paper: the frames as given; consistent: re-rendered views through eval's front end
CONSISTENT_ANGLES = ("estimated", "true")  # theta_hat of the canonicalizer, or the rerender's true angle
THREADS_CAP = 2  # default torch threads: at most this many (`default_threads`), unless --threads / $OMP_NUM_THREADS
_ACTION_TOL = 1e-9  # rerender's actions are rotate_raw_action(actions, R_z(theta)), the reader's function


# ------------------------------------------------------------------ rows


def _theta(seed: int, step: int, copy: int, max_deg: float) -> float:
    """theta ~ U(-max, max) of one augmented copy, a pure function of (seed, step, copy)."""
    h = hashlib.sha256(f"{seed}|{step}|{copy}".encode()).digest()
    u = int.from_bytes(h[:8], "little") / 2.0**64
    return math.radians((2 * u - 1) * max_deg)


def build_tables(
    tasks: list[D.TaskDemos],
    geometry: list[dict],
    *,
    augment_warped: int = 0,
    augment_deg: float = 30.0,
    seed: int = 0,
    copies_deg: list[float] | None = None,
    frame_deg=None,
) -> tuple[dict, dict, dict]:
    """(episodes, steps, rows) arrays of the features file, computed from the demos alone.
    copies_deg: fixed angles (degrees) of the copies of every step instead of random warped ones;
    frame_deg(task index, demo) -> (T,) degrees: ONE copy per step at that frame's own angle
    (a rerender made with random_deg)."""
    ep = {"task": [], "start": [], "length": [], "demo": []}
    st_state, st_action, st_ep, st_t = [], [], [], []
    n = 0
    for ti, t in enumerate(tasks):
        with t.open() as f:
            for d in t.demos:
                g = f[f"data/{d}"]
                o = g["obs"]
                state = np.concatenate([o["ee_pos"][()], o["ee_ori"][()], o["gripper_states"][()]], -1)
                T = len(state)
                ep["task"].append(ti)
                ep["start"].append(n)
                ep["length"].append(T)
                ep["demo"].append(d)
                st_state.append(state.astype(np.float64))
                st_action.append(g["actions"][()].astype(np.float64))
                st_ep.append(np.full(T, len(ep["demo"]) - 1))
                st_t.append(np.arange(T))
                n += T
    steps = {
        "state_raw": np.concatenate(st_state),
        "action_raw": np.concatenate(st_action),
        "episode": np.concatenate(st_ep).astype(np.int32),
        "t": np.concatenate(st_t).astype(np.int32),
    }
    S, k = n, 1 + (augment_warped if copies_deg is None else len(copies_deg))
    if frame_deg is not None:
        k = 2
    step = np.repeat(np.arange(S), k)
    copy = np.tile(np.arange(k), S).astype(np.int16)
    if frame_deg is not None:  # math.radians, as RotatedScene converts rerender's angles
        per_step = np.concatenate(
            [[math.radians(a) for a in frame_deg(ti, d)] for ti, d in zip(ep["task"], ep["demo"])]
        )
        theta = np.where(copy == 1, per_step[step], 0.0)
    elif copies_deg is None:
        theta = np.array([_theta(seed, s, c, augment_deg) if c else 0.0 for s, c in zip(step, copy)])
    else:  # math.radians, as RotatedScene converts rerender's angles
        theta = np.tile([0.0] + [math.radians(a) for a in copies_deg], S)
    c_ws = np.array([geometry[i]["c_ws"] for i in range(len(tasks))], np.float64)
    cw = c_ws[np.asarray(ep["task"])[steps["episode"][step]]]  # (N, 3)
    state, action = steps["state_raw"][step], steps["action_raw"][step]
    rot = theta != 0  # recorded rows keep their numbers bit for bit
    R = rz(theta[rot])  # (n_rot, 3, 3)
    state[rot] = rotate_raw_state(state[rot], R, cw[rot])
    action[rot] = rotate_raw_action(action[rot], R)
    s_vec, s_sca = typed_state(state, cw)
    a_vec, a_sca = typed_action(action)
    rows = {
        "step": step,
        "copy": copy,
        "theta": theta,
        "state_raw": state,
        "action_raw": action,
        "state_vec": s_vec.astype(np.float32),
        "state_sca": s_sca.astype(np.float32),
        "action_vec": a_vec.astype(np.float32),
        "action_sca": a_sca.astype(np.float32),
    }
    return {k: np.asarray(v) if k != "demo" else v for k, v in ep.items()}, steps, rows


def apply_rerendered(src: Rerendered, episodes: dict, steps: dict, rows: dict, c_ws: np.ndarray) -> dict:
    """Give the re-rendered copies rerender's own rotated state (`states8`) and check that its
    `actions` are the rows' (the reader rotates chunks by rows/theta). Returns the deviations:
    of the actions, and of the typed states8 from the recorded state rotated by R_z(theta)."""
    copy, step = rows["copy"], rows["step"]
    state = rows["state_raw"]
    act_dev = state_dev = 0.0
    for ti, start, T, demo in zip(episodes["task"], episodes["start"], episodes["length"], episodes["demo"]):
        g = src.file(int(ti))[f"data/{demo}"]
        s8, acts = g["states8"], g["actions"]
        if s8.shape[1] != T:
            raise UserError(
                f"--rerendered: {demo} of {src.paths[ti].name} has {s8.shape[1]} frames, the demo {T}; "
                f"the rerender was made from other demos"
            )
        s8, acts = s8[()], acts[()]
        in_ep = (step >= start) & (step < start + T)
        for k in range(1, len(src.rot_index)):
            r = np.flatnonzero(in_ep & (copy == k))  # ordered by step
            ri, t = src.rot_index[k], step[r] - start
            act_dev = max(act_dev, float(np.abs(acts[ri, t] - rows["action_raw"][r]).max()))
            # compared typed (rotation matrices): axis-angle flips sign near pi between recorders
            want, got = typed_state(state[r], c_ws[ti]), typed_state(s8[ri, t], c_ws[ti])
            state_dev = max(state_dev, *(float(np.abs(a - b).max()) for a, b in zip(want, got)))
            state[r] = s8[ri, t]
    if act_dev > _ACTION_TOL:
        raise UserError(
            f"--rerendered: its actions differ from the demos' actions rotated by R_z(theta) by up to "
            f"{act_dev:.3g}; it was made from other demos or by another rotation convention"
        )
    cw = c_ws[episodes["task"][steps["episode"][step]]]
    s_vec, s_sca = typed_state(state, cw)
    rows.update(state_raw=state, state_vec=s_vec.astype(np.float32), state_sca=s_sca.astype(np.float32))
    return {"rerender_action_max_dev": act_dev, "rerender_state_max_dev": state_dev}


class _Frames:
    """Upright (third-person, wrist) images of rows, rotated and canonicalized as the row asks.
    mode: the front end's canon mode for every row (None: no front end)."""

    def __init__(
        self,
        tasks,
        episodes,
        steps,
        rows,
        geometry,
        canon,
        *,
        mode: str | None = None,
        rerendered: Rerendered | None = None,
    ):
        self.tasks, self.episodes, self.steps, self.rows = tasks, episodes, steps, rows
        self.cams = [g.get("camera") for g in geometry]
        self.canon, self.mode, self.rerendered = canon, mode, rerendered
        self._files: dict[int, object] = {}

    def _file(self, ti):
        if ti not in self._files:
            self._files[ti] = self.tasks[ti].open()
        return self._files[ti]

    def task_of(self, r: int) -> int:
        return int(self.episodes["task"][self.steps["episode"][self.rows["step"][r]]])

    def load(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(third-person (B, H, W, 3), wrist (B, H, W, 3), theta_hat (B,)) for rows of ONE task."""
        from savla_cli.canon.homography import PlaneCamera, warp

        tps, wrs, th = [], [], np.full(len(rows), np.nan, np.float32)
        for i, r in enumerate(rows):
            s = int(self.rows["step"][r])
            e = int(self.steps["episode"][s])
            ti, t = int(self.episodes["task"][e]), int(self.steps["t"][s])
            demo = self.episodes["demo"][e]
            f = self._file(ti)
            copy, theta = int(self.rows["copy"][r]), float(self.rows["theta"][r])
            if copy and self.rerendered is not None:
                tp = self.rerendered.frames_upright(ti, demo, copy, t)
            else:
                tp = D.frames_upright(f, demo, t)
            tp = np.ascontiguousarray(tp)
            wr = D.frames_upright(f, demo, t, camera="eye_in_hand_rgb")
            warped = theta and self.rerendered is None
            if warped or self.mode is not None:
                cam = PlaneCamera.from_dict(self.cams[ti])
                if cam.width != tp.shape[1] or cam.height != tp.shape[0]:
                    cam = cam.resized(tp.shape[1], tp.shape[0])
                if warped:
                    tp = warp(tp, cam.homography(-theta))  # H(theta)^-1 = H(-theta)
                if self.mode is not None:  # eval's front end, the very function Policy calls
                    tp, th[i] = frontend.front_end(tp, cam, mode=self.mode, canonicalizer=self.canon, theta_true=theta)
            tps.append(tp)
            wrs.append(wr)
        return np.ascontiguousarray(np.stack(tps)), np.ascontiguousarray(np.stack(wrs)), th

    def close(self):
        for f in self._files.values():
            f.close()
        self._files = {}

    def __enter__(self) -> _Frames:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _batches(frames: _Frames, lo: int, hi: int, batch_size: int):
    """Row ranges within [lo, hi) of at most batch_size rows, never crossing a task boundary."""
    start = lo
    while start < hi:
        ti = frames.task_of(start)
        end = start + 1
        while end < hi and end - start < batch_size and frames.task_of(end) == ti:
            end += 1
        yield ti, np.arange(start, end)
        start = end


# ------------------------------------------------------------------ the stage


@dataclass(frozen=True)
class Options:
    """cache-features' knobs (everything but its input artifacts and the store's name/force),
    checked on construction: a bad value raises the one-line UserError naming its flag.
    `geometry` gives per task {"c_ws", "camera" (PlaneCamera dict or None)}; without it, `c_ws`
    for every task, or else the simulator. recipe="consistent" needs a rerender, and a
    canonicalizer unless consistent_angle="true" (`front_end_mode` checks that). `device` and
    `dtype` place the backbone (`--device`, `--dtype`); the canonicalizer of the front end stays on
    the CPU in float32 (today's path). A bfloat16 backbone adds "dtype" to its own params, so the
    id changes by itself; float32 adds nothing, and the device is not hashed."""

    backbone: str = "default"
    backbone_options: dict | None = None
    token_dtype: str = "float16"
    batch_size: int = 16
    c_ws: list[float] | None = None
    geometry: list[dict] | None = None
    augment_warped: int = 0
    augment_deg: float = 30.0
    seed: int = 0
    recipe: str = "paper"
    consistent_angle: str = "estimated"
    rows_per_part: int = 512
    threads: int | None = None  # torch threads; None: default_threads(cap=THREADS_CAP). Not hashed
    bench_batches: int = 3
    progress: bool = True
    device: str = "cpu"  # where the backbone runs (`savla_cli.infra.device.resolve_device`). Not hashed
    dtype: str = "float32"  # the backbone's weights: float32 or bfloat16 (hashed through its params)

    def __post_init__(self):
        from savla_cli.infra.device import resolve_device, resolve_dtype

        if self.token_dtype not in TOKEN_DTYPES:
            raise UserError(
                f"--token-dtype: '{self.token_dtype}' must be one of {', '.join(TOKEN_DTYPES)} "
                f"(the stored token precision; --dtype is the backbone's)"
            )
        resolve_device(self.device)
        resolve_dtype(self.dtype)
        if self.batch_size < 1 or self.rows_per_part < 1:
            raise UserError("--batch-size and rows per part must be at least 1")
        if self.augment_warped < 0:
            raise UserError(f"--augment-warped: {self.augment_warped} must be >= 0 (copies per frame)")
        if self.recipe not in RECIPES:
            raise UserError(f"--recipe: '{self.recipe}' must be one of {', '.join(RECIPES)}")
        if self.consistent_angle not in CONSISTENT_ANGLES:
            raise UserError(
                f"--consistent-angle: '{self.consistent_angle}' must be one of {', '.join(CONSISTENT_ANGLES)}"
            )

    def front_end_mode(self, *, canon: Artifact | None, rerendered: Artifact | None) -> str | None:
        """The front-end canon mode every row goes through (None: none), after checking that the
        input artifacts suit the recipe."""
        if rerendered is not None and self.augment_warped:
            raise UserError("--rerendered and --augment-warped both add rotated copies; pick one")
        if self.recipe == "paper":
            if rerendered is not None and canon is not None:
                raise UserError(
                    "--rerendered with --canon is canonicalization-consistent training: say so with --recipe consistent"
                )
            return "learned" if canon is not None else None
        if rerendered is None:
            raise UserError("--recipe consistent needs --rerendered REF (a rerender artifact of the demos)")
        if self.consistent_angle == "true":
            if canon is not None:
                raise UserError("--consistent-angle true warps with the true angle; drop --canon (or use estimated)")
            return "oracle-angle"
        if canon is None:
            raise UserError(
                "--recipe consistent needs --canon REF (whose theta_hat warps each view back), "
                "or --consistent-angle true"
            )
        return "learned"

    def params(self, backbone_params: dict, geometry: list[dict]) -> dict:
        """The artifact's hashed params, given the backbone's own params and the resolved geometry.
        Keys that only some recipes have are left out otherwise, so existing ids stay as they were."""
        p = {
            "backbone": self.backbone,
            "backbone_params": backbone_params,
            "token_dtype": self.token_dtype,
            "geometry": geometry,
            "augment_warped": self.augment_warped,
            "augment_deg": self.augment_deg if self.augment_warped else None,
            "seed": self.seed if self.augment_warped else None,
            "rows_per_part": self.rows_per_part,
        }
        if self.recipe != "paper":  # only non-default keys, so the paper recipe's artifact ids stay as they were
            p.update(recipe=self.recipe, consistent_angle=self.consistent_angle)
        return p


def _geometry(
    opts: Options, tasks: list[D.TaskDemos], source: Rerendered | None, size: int, need_camera: bool
) -> list[dict]:
    """Per task {"c_ws", "camera"}: as given, from the rerender, from --c-ws, or from the simulator."""
    geometry, c_ws = opts.geometry, opts.c_ws
    if geometry is None:
        if source is not None and c_ws is None and not need_camera:  # the rerender knows its c_ws
            geometry = [{"c_ws": source.c_ws(i).tolist(), "camera": None} for i in range(len(tasks))]
        elif c_ws is not None and not need_camera:
            geometry = [{"c_ws": [float(x) for x in c_ws], "camera": None} for _ in tasks]
        else:
            from savla_cli.sim.env import task_geometry

            hint = "pass --c-ws X,Y,Z (no warped augmentation or --canon then)"
            geometry = [task_geometry(t, size, hint=hint) for t in tasks]
            if c_ws is not None:
                geometry = [dict(g, c_ws=[float(x) for x in c_ws]) for g in geometry]
    if len(geometry) != len(tasks):
        raise ValueError(f"geometry has {len(geometry)} entries for {len(tasks)} tasks")
    if need_camera and any(g.get("camera") is None for g in geometry):
        raise UserError(
            "--augment-warped/--canon/--recipe consistent need each task's camera; it could not be determined"
        )
    if source is not None:
        for i, (t, g) in enumerate(zip(tasks, geometry)):
            if not np.allclose(g["c_ws"], source.c_ws(i), atol=1e-9, rtol=0):
                raise UserError(
                    f"--rerendered: {t.file.name} was re-rendered about c_ws {source.c_ws(i).tolist()}, "
                    f"not {list(g['c_ws'])} (--c-ws); leave --c-ws out"
                )
    return geometry


def run(
    store: Store,
    demos: Artifact,
    options: Options | None = None,
    *,
    canon: Artifact | None = None,
    rerendered: Artifact | None = None,
    name: str | None = None,
    force: bool = False,
    **knobs,
) -> Artifact:
    """Build (or find) the features artifact. The knobs are `Options` (given whole, or as keyword
    arguments: run(store, demos, backbone="tiny", augment_warped=2, ...)); `canon` is a
    canonicalizer, `rerendered` a rerender artifact of these demos. Every file it opens is closed
    when it returns or raises, a cache hit included."""
    import torch

    from savla_cli.backbones import get_backbone
    from savla_cli.canon import require_canonicalizer
    from savla_cli.infra.device import resolve_device, resolve_dtype

    opts = options_from(Options, options, knobs, "cache_features.run")
    device, dtype = resolve_device(opts.device), resolve_dtype(opts.dtype)
    mode = opts.front_end_mode(canon=canon, rerendered=rerendered)
    torch.set_num_threads(opts.threads or default_threads(cap=THREADS_CAP))
    tasks = D.load_demos(store, demos)
    with contextlib.ExitStack() as stack:
        source = stack.enter_context(Rerendered(rerendered, tasks)) if rerendered is not None else None
        sizes = {tuple(t.entry.get("image_size") or ()) for t in tasks}
        if len(sizes) != 1:
            raise UserError(f"--demos: tasks have different image sizes {sorted(sizes)}; cache them separately")
        size = int(next(iter(sizes))[0]) if next(iter(sizes)) else 128
        geometry = _geometry(opts, tasks, source, size, need_camera=opts.augment_warped > 0 or mode is not None)
        canonicalizer = None
        if canon is not None:
            from savla_cli.canon import load as load_canon

            canonicalizer, _ = load_canon(require_canonicalizer(canon, flag="--canon").path)
        options_bb = dict(opts.backbone_options or {})
        bb = get_backbone(opts.backbone, store=store, device=device, dtype=dtype, **options_bb)  # outputs CPU float32
        params = opts.params(bb.params, geometry)
        inputs = {"demos": demos, **getattr(bb, "inputs", {})}
        if canon is not None:
            inputs["canon"] = canon
        if rerendered is not None:
            inputs["rerendered"] = rerendered

        def work(tmp: Path, ctx: BuildContext) -> dict:
            return _build(
                tmp,
                ctx,
                opts,
                bb,
                options_bb,
                tasks,
                geometry,
                size,
                demos,
                canon,
                canonicalizer,
                mode,
                rerendered,
                source,
            )

        return store.build(
            STAGE,
            version=VERSION,
            kind=F.KIND,
            params=params,
            inputs=inputs,
            work=work,
            name=name,
            force=force,
            resumable=True,
        )


def _build(
    tmp: Path,
    ctx: BuildContext,
    opts: Options,
    bb,
    backbone_options: dict,
    tasks,
    geometry,
    size: int,
    demos: Artifact,
    canon: Artifact | None,
    canonicalizer,
    mode: str | None,
    rerendered: Artifact | None,
    source: Rerendered | None,
) -> dict:
    """The build itself: tables, then the backbone over every missing part, then the main file."""
    import torch

    from savla_cli.infra.device import dtype_name

    batch_size, rows_per_part, token_dtype = opts.batch_size, opts.rows_per_part, opts.token_dtype
    episodes, steps, rows = build_tables(
        tasks,
        geometry,
        augment_warped=opts.augment_warped,
        augment_deg=opts.augment_deg,
        seed=opts.seed,
        **(source.tables_kwargs() if source else {}),
    )
    dev = apply_rerendered(source, episodes, steps, rows, np.array([g["c_ws"] for g in geometry])) if source else {}
    N = len(rows["step"])
    n_parts = math.ceil(N / rows_per_part)
    done = F.done_parts(tmp) if ctx.resumed else set()
    todo = [k for k in range(n_parts) if k not in done]
    with _Frames(tasks, episodes, steps, rows, geometry, canonicalizer, mode=mode, rerendered=source) as frames:
        layout = bb.layout((size, size))
        raw = _raw_throughput(bb, frames, tasks, batch_size, opts.bench_batches) if todo else None
        n_todo = sum(min(N, (k + 1) * rows_per_part) - k * rows_per_part for k in todo)
        t0, forward_s, n_done = time.perf_counter(), 0.0, 0
        with _progress(opts.progress, n_todo) as bar:
            for k in todo:
                lo, hi = k * rows_per_part, min(N, (k + 1) * rows_per_part)
                toks = np.empty((hi - lo, layout.n_frame, bb.dim), np.float32)
                masks = np.empty((hi - lo, layout.n_frame), bool)
                th = np.full(hi - lo, np.nan, np.float32)
                for ti, rr in _batches(frames, lo, hi, batch_size):
                    tp, wr, th[rr - lo] = frames.load(rr)
                    f0 = time.perf_counter()
                    cond = bb.encode(tp, wr, tasks[ti].language)
                    forward_s += time.perf_counter() - f0
                    toks[rr - lo], masks[rr - lo] = cond.frame_tokens.numpy(), cond.frame_mask.numpy()
                    n_done += len(rr)
                    bar(len(rr), n_done / max(time.perf_counter() - t0, 1e-9))
                F.write_part(tmp, k, toks, masks, th, token_dtype)
        seconds = time.perf_counter() - t0
    recipe, consistent_angle = opts.recipe, opts.consistent_angle
    task_tok = [bb.task_tokens(t.language) for t in tasks]
    tasks_arr = {
        "language": [t.language for t in tasks],
        "file": [t.file.name for t in tasks],
        "suite": [t.suite or "" for t in tasks],
        "tokens": np.stack([tt.numpy() for tt, _ in task_tok]).astype(np.float32),
        "mask": np.stack([tm.numpy() for _, tm in task_tok]),
        "c_ws": np.array([g["c_ws"] for g in geometry], np.float64),
        "camera": [_json(g.get("camera")) for g in geometry],
    }
    attrs = {
        "backbone": opts.backbone,
        "backbone_options": backbone_options,
        "backbone_params": bb.params,
        "dim": bb.dim,
        "token_dtype": token_dtype,
        "n_rows": N,
        "rows_per_part": rows_per_part,
        "n_parts": n_parts,
        "demos": demos.id,
        "canon": canon.id if canon else "",
        "augment": {"warped": opts.augment_warped, "deg": opts.augment_deg, "seed": opts.seed},
        "recipe": recipe,
        "consistent_angle": consistent_angle if recipe == "consistent" else "",
        "rerendered": rerendered.id if rerendered else "",
        "rerendered_deg": source.copies_deg if source else [],
        "rerendered_random_deg": source.random_deg if source and source.random_deg else 0.0,
    }
    F.write_main(tmp, attrs=attrs, layout=layout, tasks=tasks_arr, episodes=episodes, steps=steps, rows=rows)
    fps = n_done / seconds if n_done and seconds > 0 else None
    m = {
        "frames": N,
        "steps": len(steps["t"]),
        "episodes": len(episodes["demo"]),
        "tasks": len(tasks),
        "frames_this_run": n_done,
        "parts": n_parts,
        "resumed_parts": len(done),
        "seconds": round(seconds, 3),
        "frames_per_s": fps,
        "forward_s": round(forward_s, 3),
        "forward_fraction": forward_s / seconds if seconds > 0 else None,
        # the backbone's own forward rate on the same batches in the same window: on a shared
        # machine this is the fair "raw" rate; the separate bench below sees other load
        "raw_frames_per_s": n_done / forward_s if forward_s > 0 else None,
        "batch_size": batch_size,
        "threads": torch.get_num_threads(),
        "backbone": opts.backbone,
        "device": str(bb.device),
        "dtype": dtype_name(bb.dtype),
        "tokens_per_frame": layout.n_tokens,
        "dim": bb.dim,
        "token_dtype": token_dtype,
        "recipe": recipe,
        "copies_per_step": N // max(len(steps["t"]), 1) - 1,
        **dev,
    }
    if fps:
        m["throughput_ratio"] = fps / m["raw_frames_per_s"]
        m["s_per_10k_frames"] = 1e4 / fps
    if raw:
        m.update(raw)
        if fps:
            m["throughput_ratio_vs_bench"] = fps / raw["raw_bench_frames_per_s"]
    return m


def _json(v) -> str:
    return json.dumps(v) if v else ""


def _raw_throughput(bb, frames: _Frames, tasks, batch_size: int, n_batches: int) -> dict | None:
    """The backbone's forward throughput alone (frames/s), one real batch repeated after a warm-up."""
    if n_batches <= 0:
        return None
    ti, rr = next(_batches(frames, 0, len(frames.rows["step"]), batch_size))
    tp, wr, _ = frames.load(rr)
    lang = tasks[ti].language
    bb.encode(tp, wr, lang)  # warm-up (allocations, task tokens)
    t0 = time.perf_counter()
    for _ in range(n_batches):
        bb.encode(tp, wr, lang)
    dt = time.perf_counter() - t0
    return {
        "raw_bench_frames_per_s": n_batches * len(rr) / dt,
        "raw_bench_frames": n_batches * len(rr),
        "raw_bench_s": round(dt, 3),
    }


class _progress:
    """A rich bar with frames/s, or nothing."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total = enabled, total

    def __enter__(self):
        if not self.enabled:
            return lambda n, fps: None
        from savla_cli.infra.ui import progress

        self.p = progress("cache-features")
        self.p.start()
        task = self.p.add_task("frames", total=self.total, info="")
        return lambda n, fps: self.p.update(task, advance=n, info=f"{fps:.1f} frames/s")

    def __exit__(self, *exc):
        if self.enabled:
            self.p.stop()
