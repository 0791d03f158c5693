"""`probe`: the open-loop robustness probe of the warp-failure study (beyond the paper).

A head (or one of its checkpoints) meets rotated renders of demonstrations it never trained on (a
`rerender` at swept angles, 0 among them, usually with `--frame-stride`: the demos of a new
`collect` seed), through an eval front end (`canon_mode`) and a wedge treatment
(`savla_cli.policy.treatments`). At every rendered frame t and swept angle theta it samples one
action chunk from that render, the demo's wrist frame and the state in the rotated frame, through
the very `Policy` that `eval` runs, and scores it against the demonstration's own next H actions
in the same rotated frame (the rerender's): the mean absolute error of translation a[0:3],
rotation a[3:6] and gripper a[6] over the chunk's steps inside the demo (fit-head's held-out
metric), the zero predictor's beside it, and the angle between the chunk's summed translation and
the demo's (the motion direction, degrees). No physics runs: minutes where a sweep takes hours.

The oracle views come from the same rerender: `oracle-view` feeds the 0-degree render of the
frame, and the oracle treatments (fill-true, wedge-only) take it as the true canonical view.
A query's flow noise is a pure function of (seed, task, demo, frame), so the angles, modes and
treatments of one head are paired query by query.

Output: a "probe" artifact
    records.jsonl  one query per line: task, demo, t, angle, theta_hat, err and zero (xyz, rot,
                   grip), dir_err_deg
    probe.json     the means by angle, by sign (negative, 0, positive), by task and task x sign,
                   and over every angle except 0
    probe.png      translation error and direction error against the angle
Resumable: each finished task's records are kept (parts/) and a rerun does the others.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from savla_cli.formats import demos as D
from savla_cli.infra import ui
from savla_cli.infra.errors import UserError
from savla_cli.infra.options import options_from
from savla_cli.infra.store import Artifact, BuildContext, Store, write_json_atomic
from savla_cli.policy.frontend import CANON_MODES, WARPING_MODES
from savla_cli.policy.treatments import TREATMENTS

STAGE = "probe"
VERSION = 1
KIND = "probe"
PARTS_DIR = "parts"
SIGNS = (("negative", lambda a: a < 0), ("zero", lambda a: a == 0), ("positive", lambda a: a > 0))
ERRORS = ("err_xyz", "err_rot", "err_grip", "zero_xyz", "zero_rot", "zero_grip", "dir_err_deg")


@dataclass(frozen=True)
class Options:
    """probe's knobs, checked on construction: a bad value raises the one-line UserError naming
    its flag."""

    canon_mode: str = "learned"  # the eval front end (savla_cli.policy.frontend.CANON_MODES)
    treatment: str = "none"  # what is done about the warp's wedge (savla_cli.policy.treatments)
    checkpoint: int | None = None  # a checkpoint step of the head; None: its final weights
    seed: int = 0  # of the flow noise
    allow_frontend_mismatch: bool = False  # as eval's: run a front end the head was not trained for

    def __post_init__(self):
        if self.canon_mode not in CANON_MODES:
            raise UserError(f"--canon-mode: '{self.canon_mode}' is not one of {', '.join(CANON_MODES)}")
        if self.treatment not in TREATMENTS:
            raise UserError(f"--treatment: '{self.treatment}' is not one of {', '.join(TREATMENTS)}")
        if self.treatment != "none" and self.canon_mode not in WARPING_MODES:
            raise UserError(
                f"--treatment {self.treatment}: treats the warp's wedge, so it needs --canon-mode "
                f"{' or '.join(WARPING_MODES)} (--canon-mode {self.canon_mode} feeds an unwarped view)"
            )
        if not 0 <= self.seed < 2**31:
            raise UserError(f"--seed: {self.seed} must be in 0-{2**31 - 1}")

    def params(self) -> dict:
        """The artifact's hashed params."""
        return {"canon_mode": self.canon_mode, "treatment": self.treatment, "checkpoint": self.checkpoint,
                "seed": self.seed}  # fmt: skip


def query_seed(seed: int, task: int, demo: str, t: int) -> int:
    """The flow noise's seed of one frame: the same at every angle, mode and treatment."""
    h = hashlib.sha256(f"probe|{seed}|{task}|{demo}|{t}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


def chunk_errors(pred: np.ndarray, target: np.ndarray) -> dict:
    """fit-head's held-out metric of one chunk: mean |pred - target| per part over the target's
    steps (pred (H, 7), target (n <= H, 7)), the zero predictor's, and the direction error of the
    summed translation (degrees; NaN where the demo does not move)."""
    n = len(target)
    diff, zero = np.abs(pred[:n] - target), np.abs(target)
    out = {}
    for part, sl in (("xyz", slice(0, 3)), ("rot", slice(3, 6)), ("grip", slice(6, 7))):
        out[f"err_{part}"] = float(diff[:, sl].mean())
        out[f"zero_{part}"] = float(zero[:, sl].mean())
    a, b = pred[:n, :3].sum(0), target[:, :3].sum(0)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    cos = float(a @ b / (na * nb)) if na > 1e-9 and nb > 1e-9 else float("nan")
    out["dir_err_deg"] = math.degrees(math.acos(max(-1.0, min(1.0, cos)))) if not math.isnan(cos) else float("nan")
    return out


def _mean(values) -> float | None:
    v = [x for x in values if x is not None and not math.isnan(x)]
    return round(float(np.mean(v)), 6) if v else None


def summarize(records: list[dict]) -> dict:
    """Means of every error (and |theta_hat - theta| in degrees) by angle, sign, task, task x sign,
    and over the nonzero angles."""

    def block(rs: list[dict]) -> dict:
        out = {"n": len(rs), **{k: _mean(r[k] for r in rs) for k in ERRORS}}
        out["theta_err_deg"] = _mean(abs(math.degrees(r["theta_hat"]) - r["angle"]) for r in rs)
        return out

    angles = sorted({r["angle"] for r in records})
    tasks = sorted({r["task"] for r in records})
    signs = {name: [r for r in records if test(r["angle"])] for name, test in SIGNS}
    return {
        "by_angle": {f"{a:g}": block([r for r in records if r["angle"] == a]) for a in angles},
        "by_sign": {k: block(v) for k, v in signs.items() if v},
        "by_task": {str(t): block([r for r in records if r["task"] == t]) for t in tasks},
        "by_task_sign": {
            f"{t}/{k}": block([r for r in v if r["task"] == t]) for t in tasks for k, v in signs.items() if v
        },
        "rotated": block([r for r in records if r["angle"] != 0]),
    }


def probe_task(policy, rr, ti: int, td: D.TaskDemos, geometry: dict, horizon: int, seed: int, bar=None) -> list[dict]:
    """Every query of one task: each rendered frame of each demo at each swept angle."""
    import torch

    from savla_cli.canon.homography import PlaneCamera

    camera = PlaneCamera.from_dict(geometry["camera"])
    policy.bind_task(td.language, camera, np.asarray(geometry["c_ws"], float))
    r0 = rr.angle_index(0.0)
    records = []
    with td.open() as f:
        for demo in td.demos:
            states8, actions = rr.policy_frame(ti, demo)
            T = states8.shape[1]
            for t in range(0, T - 1, rr.frame_stride):
                wrist = D.frames_upright(f, demo, t, camera="eye_in_hand_rgb")
                true_view = rr.render_upright(ti, demo, r0, t)
                for r, angle in enumerate(rr.rotations_deg):
                    image = true_view if policy.canon_mode == "oracle-view" else rr.render_upright(ti, demo, r, t)
                    gen = torch.Generator().manual_seed(query_seed(seed, ti, demo, t))
                    chunk, info = policy.act(
                        image, wrist, states8[r, t], theta_true=math.radians(angle), generator=gen,
                        true_view=true_view,
                    )  # fmt: skip
                    rec = {"task": ti, "demo": demo, "t": t, "angle": float(angle),
                           "theta_hat": float(info["theta_hat"])}  # fmt: skip
                    rec.update(chunk_errors(chunk, actions[r, t : t + horizon]))
                    records.append(rec)
                    if bar is not None:
                        bar()
    return records


def run(
    store: Store,
    head: Artifact,
    rerendered: Artifact,
    options: Options | None = None,
    *,
    canon: Artifact | None = None,
    name: str | None = None,
    force: bool = False,
    progress: bool = True,
    **knobs,
) -> Artifact:
    """Run (or find) the probe of `head` on the held-out renders `rerendered`; the knobs are
    `Options`; `canon` is the fit-canon artifact of canon_mode "learned" (default: the one the
    head's features were made with)."""
    from savla_cli.formats.rerendered import Rerendered
    from savla_cli.rollout.frontends import check_frontend
    from savla_cli.rollout.runner import build_policy, head_folder

    opts = options_from(Options, options, knobs, "probe.run")
    if head.kind != "head":
        raise UserError(f"--head: {head.stage}/{head.id[:12]} is not a fit-head artifact")
    if rerendered.kind != "rerender":
        raise UserError(f"--rerendered: {rerendered.stage}/{rerendered.id[:12]} is not a rerender artifact")
    meta = json.loads((head_folder(head, opts.checkpoint) / "head.json").read_text())
    canon_mode = opts.canon_mode
    if canon_mode == "learned" and canon is None and meta.get("canon"):
        canon = store.get(meta["canon"])
    if canon_mode == "learned" and canon is None:
        raise UserError("--canon-mode learned needs a canonicalizer: pass --canon REF (a fit-canon artifact)")
    if canon_mode != "learned":
        canon = None
    if canon is not None:
        from savla_cli.canon import require_canonicalizer

        require_canonicalizer(canon, flag="--canon")
    frontend = check_frontend(store, head, meta, canon_mode, canon, opts.allow_frontend_mismatch)
    demos_art = store.get(rerendered.inputs["demos"])
    tasks = D.load_demos(store, demos_art)
    with Rerendered(rerendered, tasks, strided=True) as rr:
        if 0.0 not in rr.rotations_deg or rr.random_deg is not None:
            raise UserError(
                f"--rerendered: {rerendered.id[:12]} must be rendered at swept angles with 0 among them "
                f"(it has {rr.rotations_deg or 'random angles'}); e.g. savla rerender --rotations -30:30:5"
            )
    params = opts.params()
    inputs = {"head": head, "rerendered": rerendered, **({"canon": canon} if canon else {})}

    def work(tmp: Path, ctx: BuildContext) -> dict:
        from savla_cli.report.plots import plot_probe
        from savla_cli.sim.env import task_geometry

        import torch

        from savla_cli.infra.threads import default_threads

        torch.set_num_threads(default_threads())  # the free cores, or $OMP_NUM_THREADS
        t0 = time.time()
        (tmp / PARTS_DIR).mkdir(exist_ok=True)
        policy, _ = build_policy(store, head, canon_mode, canon, opts.checkpoint, treatment=opts.treatment)
        horizon = int(meta["config"]["horizon"])
        records, done_before = [], 0
        with Rerendered(rerendered, tasks, strided=True) as rr, ui.progress("probe") as bar:
            size = int(rr.file(0).attrs["image_size"])
            per_task = [
                sum(len(range(0, td.lengths.get(d, 0) - 1, rr.frame_stride)) for d in td.demos) * len(rr.rotations_deg)
                for td in tasks
            ]
            tid = bar.add_task("queries", total=sum(per_task), info="") if progress else None
            for ti, td in enumerate(tasks):
                part = tmp / PARTS_DIR / f"task_{ti:03d}.jsonl"
                if part.is_file():  # resume: a finished task's records
                    recs = [json.loads(line) for line in part.read_text().splitlines() if line.strip()]
                    done_before += 1
                    if tid is not None:
                        bar.update(tid, advance=per_task[ti])
                else:
                    geometry = task_geometry(td, size)
                    tick = (lambda: bar.update(tid, advance=1)) if tid is not None else None
                    recs = probe_task(policy, rr, ti, td, geometry, horizon, opts.seed, tick)
                    tmp_part = part.with_name(f".{part.name}.tmp")
                    tmp_part.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in recs))
                    tmp_part.replace(part)
                records += recs
        summary = summarize(records)
        write_json_atomic(tmp / "probe.json", {"frontend": frontend, "params": params, **summary})
        body = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records)
        (tmp / ".records.jsonl.tmp").write_text(body)
        (tmp / ".records.jsonl.tmp").replace(tmp / "records.jsonl")
        for p in (tmp / PARTS_DIR).glob("*.jsonl"):
            p.unlink()
        (tmp / PARTS_DIR).rmdir()
        label = f"{meta['head']} {canon_mode}" + (f" + {opts.treatment}" if opts.treatment != "none" else "")
        plot_probe(tmp / "probe.png", summary["by_angle"], label)
        secs = time.time() - t0
        return {
            "queries": len(records),
            "rotated": summary["rotated"],
            "frontend": frontend["relation"],
            "resumed_tasks": done_before,
            "seconds": round(secs, 1),
            "queries_per_s": round(len(records) / max(secs, 1e-9), 2),
        }

    return store.build(
        STAGE, version=VERSION, kind=KIND, params=params, inputs=inputs, work=work, name=name, force=force,
        resumable=True,
    )  # fmt: skip
