"""`fit-canon`: train the canonicalizer's scorer on demo frames, calibrate its gain, report accuracy.

Inputs: a demos artifact (its third-person frames are the canonical views). Simulator renders at
known scene rotations serve twice: N_cal calibration frames from layouts sampled by seeded resets
(not LIBERO's fixed init states, which evaluation uses), and the held-out accuracy report on fixed
init states at -45..45 (5 deg) and the full circle (30 deg). Writes weights.safetensors,
canon.json (config, gains, canonical cameras per task), metrics.json and accuracy.png.
An interrupted build resumes: training saves its whole state every SAVE_EVERY steps, and the resumed
build's weights are the uninterrupted build's.
The renders come from a `Views` object (default `SimViews`, one rendering env per process).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from savla_cli.formats import demos as D
from savla_cli.canon import KIND as CANON_KIND
from savla_cli.canon.homography import PlaneCamera
from savla_cli.canon.scorer import CanonConfig, Canonicalizer, count_params, fit_gain, prepare, save, train, wrap
from savla_cli.infra.errors import UserError
from savla_cli.formats.rerendered import Rerendered
from savla_cli.infra.store import Artifact, BuildContext, Store
from savla_cli.infra.options import options_from

STAGE = "fit-canon"
KIND = CANON_KIND  # the kind `savla_cli.canon.require_canonicalizer` checks
VERSION = 5  # 2: candidates from the anti-aliased source; 3: calibration range a parameter; 4: seeded init, one-thread backward; 5: seeded view resets
RESUME = "resume.safetensors"  # the training state an interrupted build resumes from (removed before the build lands)
SAVE_EVERY = 250  # steps between saves of that state (~5 min at 3,000 steps on one loaded core)
CAL_DEG = 30.0  # calibration angles ~ U(-CAL_DEG, CAL_DEG): the paper's evaluation range -30..30
SWEEP_DEG = [float(a) for a in range(-45, 50, 5)]  # the held-out sweep of the report
CIRCLE_DEG = [float(a) for a in range(-180, 180, 30)]
PASSES = (1, 2)  # 1 = the paper's single circular mean; 2 = re-centred second pass (refinement)


class Views(Protocol):
    """Where canonical cameras and frames at known rotations come from."""

    def cameras(self, tasks: list[D.TaskDemos]) -> list[PlaneCamera]:
        """The canonical third-person camera of each task (at the demos' image size)."""

    def eval_camera(self) -> PlaneCamera:
        """The canonical camera of the rendering task."""

    def render(self, layout: tuple[str, int], theta_deg: float) -> np.ndarray:
        """Upright uint8 third-person image of layout ('cal', i) or ('eval', i) at scene rotation theta."""


class SimViews:
    """Views from `savla_cli.sim`: cameras from render-free envs, renders from ONE rendering env
    (a second GL context in a process breaks robosuite's renderer). ('eval', i) is LIBERO's fixed
    init state i in the scene its eval episodes get (fixtures placed by their seed); ('cal', i) the
    layout a reset seeded with CAL_SEED + i samples."""

    CAL_SEED = 10_000

    def __init__(self, suite: str, task_index: int, image_size: int):
        self.suite, self.task_index, self.image_size = suite, task_index, image_size
        self._env = None
        self._layout = None

    def cameras(self, tasks: list[D.TaskDemos]) -> list[PlaneCamera]:
        from savla_cli.sim import make_env

        out, seen = [], {}
        for t in tasks:
            key = (t.suite, t.task_index)
            if key not in seen:
                with make_env(t.suite, t.task_index, render=False, image_size=self.image_size) as env:
                    seen[key] = PlaneCamera.from_geometry(env.camera_geometry())
            out.append(seen[key])
        return out

    def _env_ready(self):
        if self._env is None:
            from savla_cli.sim import make_env

            self._env = make_env(self.suite, self.task_index, image_size=self.image_size)
            self._camera = PlaneCamera.from_geometry(self._env.camera_geometry())  # before any orbit
        return self._env

    def eval_camera(self) -> PlaneCamera:
        self._env_ready()
        return self._camera

    def render(self, layout: tuple[str, int], theta_deg: float) -> np.ndarray:
        from savla_cli.sim.rotation import RotatedScene

        env = self._env_ready()
        if layout != self._layout:
            kind, i = layout
            if kind == "eval":  # the scene an eval episode of init state i sees (`scene_seed`)
                from savla_cli.sim.env import scene_seed

                env.reset(int(i), seed=scene_seed(self.suite, self.task_index, int(i)))
            else:
                env.reset(seed=self.CAL_SEED + int(i))
            self._layout = layout
        try:
            RotatedScene(env, theta_deg)  # orbits agentview by -theta from its home pose
            return env.render("agentview")
        finally:
            RotatedScene(env, 0.0)  # back to the canonical camera

    def close(self) -> None:
        if self._env is not None:
            self._env.close()


def _with_task_index(t: D.TaskDemos) -> D.TaskDemos:
    """The task with its LIBERO suite and task index (`savla_cli.sim.env.libero_task`): the canonical
    camera comes from the simulator's scene of that task."""
    from savla_cli.sim.env import libero_task

    suite, i = libero_task(t, hint="fit-canon needs the task's simulator scene")
    return dataclasses.replace(t, suite=suite, task_index=i)


def _evenly_spaced(tasks: list[D.TaskDemos], max_n: int):
    """(task index, task file, demo, picked frame indices) for up to ~max_n frames evenly spaced
    over all demos; one stride for every demo, counted across them."""
    total = sum(t.frames for t in tasks)
    if total == 0:
        raise UserError("--demos: the artifact has no frames")
    stride = max(1, math.ceil(total / max_n))
    k = 0
    for ti, t in enumerate(tasks):
        with t.open() as f:
            for d in t.demos:
                n = f[f"data/{d}/obs/agentview_rgb"].shape[0]
                pick = [i for i in range(n) if (k + i) % stride == 0]
                k += n
                if pick:
                    yield ti, f, d, pick, k


def _frames(tasks: list[D.TaskDemos], max_frames: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Up to max_frames upright third-person frames (N, H, W, 3), evenly spaced over all demos and
    `prepare`d for a size x size scorer, and the task index of each."""
    imgs, owner = [], []
    for ti, f, d, pick, _ in _evenly_spaced(tasks, max_frames):
        imgs.append(prepare(D.frames_upright(f, d, pick), size))
        owner += [ti] * len(pick)
    return np.concatenate(imgs)[:max_frames], np.asarray(owner[:max_frames])


def _estimate(model: Canonicalizer, images: np.ndarray, camera: PlaneCamera, passes: int) -> np.ndarray:
    """Raw (ungained) estimates in radians (float64), all images in one batched pass on the model's
    device and in its dtype (on CPU float32 the same bits as raw_theta on the prepared images)."""
    return model.estimate(images, camera, passes=passes, gained=False)


def _summary(true_deg: np.ndarray, est_deg: np.ndarray, lo: float | None = None, hi: float | None = None) -> dict:
    err = np.abs(np.degrees(wrap(np.radians(est_deg - true_deg))))
    sel = np.ones_like(err, bool) if lo is None else (true_deg >= lo) & (true_deg <= hi)
    return {"mean_abs_deg": round(float(err[sel].mean()), 3), "max_abs_deg": round(float(err[sel].max()), 3)}


def accuracy_report(
    model: Canonicalizer,
    views: Views,
    *,
    n_cal: int,
    n_eval: int,
    seed: int,
    log: Callable[[str], None] = lambda m: None,
    passes=PASSES,
    cal_deg: float = CAL_DEG,
) -> dict:
    """Calibrate a gain per pass count on n_cal frames at angles ~ U(-cal_deg, cal_deg), then measure
    the held-out sweep and circle."""
    camera = views.eval_camera()
    rng = np.random.default_rng(seed)
    cal_layouts = max(1, n_cal // 3)
    cal_theta = rng.uniform(-cal_deg, cal_deg, n_cal)  # degrees, one known angle per frame
    cal_imgs = np.stack([views.render(("cal", i % cal_layouts), t) for i, t in enumerate(cal_theta)])
    log(f"rendered {n_cal} calibration frames")
    angles = sorted(set(SWEEP_DEG) | set(CIRCLE_DEG))
    ev_true, ev_imgs = [], []
    for i in range(n_eval):
        for a in angles:
            ev_imgs.append(views.render(("eval", i), a))
            ev_true.append(a)
    ev_true, ev_imgs = np.asarray(ev_true), np.stack(ev_imgs)
    log(f"rendered {len(ev_imgs)} held-out frames ({n_eval} init states x {len(angles)} angles)")

    report = {
        "calibration": {
            "frames": n_cal,
            "layouts": cal_layouts,
            "range_deg": [-cal_deg, cal_deg],
            "angles_deg": np.round(cal_theta, 3).tolist(),
        },
        "heldout": {"init_states": list(range(n_eval)), "angles_deg": angles},
        "passes": {},
    }
    for n_pass in passes:
        gain = fit_gain(_estimate(model, cal_imgs, camera, n_pass), np.radians(cal_theta))
        raw = np.degrees(_estimate(model, ev_imgs, camera, n_pass))
        cal = np.degrees(wrap(gain * np.radians(raw)))
        per_angle = []
        for a in angles:
            s = ev_true == a
            per_angle.append(
                {
                    "true_deg": a,
                    "raw_deg": np.round(raw[s], 3).tolist(),
                    "cal_deg": np.round(cal[s], 3).tolist(),
                    "abs_err_raw_deg": round(float(np.abs(np.degrees(wrap(np.radians(raw[s] - a)))).mean()), 3),
                    "abs_err_cal_deg": round(float(np.abs(np.degrees(wrap(np.radians(cal[s] - a)))).mean()), 3),
                }
            )
        summ = {}
        for name, lo, hi in (("pm30", -30, 30), ("pm45", -45, 45), ("circle", None, None)):
            pick = np.isin(ev_true, CIRCLE_DEG) if name == "circle" else np.ones_like(ev_true, bool)
            summ[name] = {
                "raw": _summary(ev_true[pick], raw[pick], lo, hi),
                "cal": _summary(ev_true[pick], cal[pick], lo, hi),
            }
        report["passes"][str(n_pass)] = {"gain": round(gain, 6), "summary": summ, "per_angle": per_angle}
    return report


def plot(path: Path, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    for passes, style in zip(report["passes"], ("o-", "s--", "^:")):
        rows = report["passes"][passes]["per_angle"]
        label = "paper (1 pass)" if passes == "1" else f"refined ({passes} passes)"
        t = np.array([r["true_deg"] for r in rows])
        est = np.array([np.mean(r["cal_deg"]) for r in rows])
        raw = np.array([np.mean(r["raw_deg"]) for r in rows])
        sw = np.abs(t) <= 45
        axes[0].plot(t[sw], est[sw], style, ms=3, label=f"{label}, gain")
        axes[0].plot(t[sw], raw[sw], style, ms=2, alpha=0.4, label=f"{label}, raw")
        axes[1].plot(t[sw], [r["abs_err_cal_deg"] for r, s in zip(rows, sw) if s], style, ms=3, label=label)
        c = np.isin(t, CIRCLE_DEG)
        axes[2].plot(t[c], est[c], style[0], ms=4, label=label)  # markers only: estimates wrap at +-180
    axes[0].plot([-45, 45], [-45, 45], "k:", lw=1)
    axes[2].plot([-180, 150], [-180, 150], "k:", lw=1)
    axes[0].set(xlabel="true scene rotation (deg)", ylabel="estimated (deg)", title="estimate vs. true, -45..45")
    lo, hi = report["calibration"]["range_deg"]
    axes[1].axvspan(lo, hi, color="0.9", zorder=0, label=f"gain fitted over {lo:g}..{hi:g}")
    axes[1].set(xlabel="true scene rotation (deg)", ylabel="mean abs error after gain (deg)", title="error")
    axes[2].set(xlabel="true scene rotation (deg)", ylabel="estimated (deg)", title="full circle")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def rendered_pairs(tasks: list[D.TaskDemos], rendered: Artifact, max_pairs: int, size: int) -> dict:
    """Up to max_pairs (canonical frame, its simulator render at a known scene rotation) pairs from
    a rerender artifact of these demos, evenly spaced over all frames and `prepare`d: {"x0", "xd"
    (P, H, W, 3), "delta" (P,) radians, "camera" (P,) task index}. A random-angle rerender gives
    each frame's own angle; a sweep cycles through its non-zero angles."""
    x0, xd, delta, owner = [], [], [], []
    with Rerendered(rendered, tasks, flag="--rendered") as rr:
        n_copies = len(rr.rot_index) - 1
        for ti, f, d, pick, k in _evenly_spaced(tasks, max_pairs):  # the frames _frames picks
            if rr.random_deg is not None:
                copies, deg = [1] * len(pick), rr.frame_deg(ti, d)[pick]
            else:
                copies = [1 + (k + i) % n_copies for i in range(len(pick))]
                deg = np.array([rr.copies_deg[c - 1] for c in copies])
            x0.append(prepare(D.frames_upright(f, d, pick), size))
            xd.append(prepare(np.stack([rr.frames_upright(ti, d, c, i) for c, i in zip(copies, pick)]), size))
            delta.append(np.radians(deg))
            owner += [ti] * len(pick)
    return {
        "x0": np.concatenate(x0)[:max_pairs],
        "xd": np.concatenate(xd)[:max_pairs],
        "delta": np.concatenate(delta)[:max_pairs],
        "camera": np.asarray(owner[:max_pairs]),
    }


@dataclasses.dataclass(frozen=True)
class Options:
    """fit-canon's knobs, checked on construction: a bad value raises the one-line UserError naming
    its flag. `config` is the scorer and its training (CanonConfig; None: the paper's); `eval_task`
    indexes the demos artifact's tasks (the rendering task, checked against them by `run`);
    `rendered_frac` counts only with a `rendered` input. `device` (not hashed) and `dtype` (hashed
    only when not float32, so existing ids stay) are where and in what precision the scorer trains
    and scores the calibration and report frames (`Canonicalizer.set_device`: bfloat16 autocasts
    its convolutions, its weights stay float32)."""

    config: CanonConfig | None = None
    max_frames: int = 4000
    n_cal: int = 12
    n_eval: int = 3
    eval_task: int = 0
    seed: int = 0
    cal_deg: float = CAL_DEG
    rendered_frac: float = 0.5
    device: str = "cpu"  # not hashed
    dtype: str = "float32"

    def __post_init__(self):
        from savla_cli.infra.device import resolve_device, resolve_dtype

        resolve_device(self.device)
        resolve_dtype(self.dtype)
        if self.config is None:
            object.__setattr__(self, "config", CanonConfig())
        if self.n_cal < 1 or self.n_eval < 1 or self.max_frames < 1:
            raise UserError("--n-cal, --n-eval and --max-frames must be at least 1")
        if not 0 < self.cal_deg <= 180:
            raise UserError(f"--cal-deg: {self.cal_deg:g} must be in (0, 180] degrees")
        if not 0 < self.rendered_frac <= 1:
            raise UserError(f"--rendered-frac: {self.rendered_frac:g} must be in (0, 1]")

    def params(self, eval_task: tuple[str, int], rendered: bool) -> dict:
        """The artifact's hashed params, given the rendering task's (suite, task index) and whether a
        rendered input is given (rendered_frac only then, so the paper recipe's ids stay as they were)."""
        p = {
            "config": self.config.to_dict(),
            "max_frames": self.max_frames,
            "n_cal": self.n_cal,
            "n_eval": self.n_eval,
            "cal_deg": float(self.cal_deg),
            "eval_task": list(eval_task),
            "seed": self.seed,
        }
        if rendered:
            p["rendered_frac"] = float(self.rendered_frac)
        dtype = _dtype_name(self.dtype)
        if dtype != "float32":  # only then, so float32 ids stay as they were
            p["dtype"] = dtype
        return p


def _dtype_name(spec: str) -> str:
    """The canonical --dtype name of spec ("bf16" -> "bfloat16")."""
    from savla_cli.infra.device import dtype_name, resolve_dtype

    return dtype_name(resolve_dtype(spec))


def run(
    store: Store,
    demos: Artifact,
    options: Options | None = None,
    *,
    rendered: Artifact | None = None,
    views: Views | None = None,
    on_step=None,
    log: Callable[[str], None] = lambda m: None,
    name: str | None = None,
    force: bool = False,
    **knobs,
) -> Artifact:
    """Train, calibrate and report. The knobs are `Options` (given whole, or as keyword arguments:
    run(store, demos, config=CanonConfig(steps=300), n_cal=6)); `views` is where renders come from
    (default `SimViews` of the rendering task), `on_step(step, loss, stats)` and `log(message)`
    report progress. rendered (not the paper): a rerender artifact of these demos; rendered_frac of
    every batch are its (frame, real render at delta) pairs instead of synthetic warps (closing the
    warp-vs-render gap)."""
    opts = options_from(Options, options, knobs, "fit_canon.run")
    config, max_frames, n_cal, n_eval, seed = opts.config, opts.max_frames, opts.n_cal, opts.n_eval, opts.seed
    cal_deg, rendered_frac, eval_task = opts.cal_deg, opts.rendered_frac, opts.eval_task
    tasks = D.load_demos(store, demos)
    if not 0 <= eval_task < len(tasks):
        raise UserError(f"--eval-task: {eval_task} is out of range; the demos artifact has {len(tasks)} task(s)")
    tasks = [_with_task_index(t) for t in tasks]
    image_size = int(tasks[0].entry.get("image_size", [128])[0])
    et = tasks[eval_task]
    params = opts.params((et.suite, et.task_index), rendered is not None)
    inputs = {"demos": demos}
    if rendered is not None:  # only then, so the paper recipe's ids stay as they were
        inputs["rendered"] = rendered

    def work(tmp: Path, ctx: BuildContext) -> dict:
        import torch

        from savla_cli.infra.device import resolve_device

        device = resolve_device(opts.device)
        with contextlib.ExitStack() as stack:  # the views' renderer closes on every path
            v = views if views is not None else SimViews(et.suite, et.task_index, image_size)
            if hasattr(v, "close"):
                stack.callback(v.close)
            cameras = v.cameras(tasks)
            frames, owner = _frames(tasks, max_frames, config.image_size)
            log(
                f"{len(frames)} canonical frames from {len(tasks)} task(s); scorer "
                f"{count_params(Canonicalizer(config).scorer)} parameters"
            )
            model = Canonicalizer(config)
            pairs = None
            if rendered is not None:
                pairs = rendered_pairs(tasks, rendered, max_frames, config.image_size)
                log(
                    f"{len(pairs['x0'])} rendered pairs (|delta| up to "
                    f"{np.degrees(np.abs(pairs['delta'])).max():.0f} deg), {rendered_frac:.0%} of every batch"
                )
            losses = train(
                model,
                frames,
                cameras,
                owner,
                seed=seed,
                on_step=on_step,
                pairs=pairs,
                pair_frac=rendered_frac,
                device=device,
                dtype=opts.dtype,
                resume_path=tmp / RESUME,
                save_every=SAVE_EVERY,
            )  # leaves the model there
            (tmp / RESUME).unlink(missing_ok=True)
            report = accuracy_report(
                model,
                v,
                n_cal=n_cal,
                n_eval=n_eval,
                seed=seed + 1,
                log=log,
                passes=sorted({*PASSES, config.passes}),
                cal_deg=cal_deg,
            )
        gains = {p: r["gain"] for p, r in report["passes"].items()}
        model.gain = gains[str(config.passes)]
        by_task = {f"{t.suite}/{t.task_index}": c for t, c in zip(tasks, cameras)}
        save(model, tmp, by_task, gains)
        plot(tmp / "accuracy.png", report)
        k = max(1, len(losses) // 20)
        head = report["passes"]
        return {
            "params": count_params(model.scorer),
            "frames": len(frames),
            "steps": config.steps,
            "rendered_pairs": 0 if pairs is None else len(pairs["x0"]),
            "loss_first": round(float(np.mean(losses[:k])), 5),
            "loss_last": round(float(np.mean(losses[-k:])), 5),
            "gain": model.gain,
            "passes_default": config.passes,
            "threads": torch.get_num_threads(),
            "device": str(device),
            "dtype": _dtype_name(opts.dtype),
            "pm30_mean_abs_deg": {p: head[p]["summary"]["pm30"]["cal"]["mean_abs_deg"] for p in head},
            "report": report,
        }

    return store.build(
        STAGE,
        version=VERSION,
        kind=KIND,
        params=params,
        inputs=inputs,
        work=work,
        name=name,
        force=force,
        resumable=True,
    )
