"""`rerender`: every frame's third-person image again from agentview orbited by -theta about
the vertical axis through c_ws, with state and actions transformed into each rotated frame
(the paper's re-rendered rotation augmentation and the canonicalizer's calibration frames).

Output: a "rerender" artifact (its `parent` is the demos artifact) holding
    index.json                  {kind: "rerender", parent, rotations_deg, tasks: [{file, source, suite,
                                 task_index, language, demos}]}
    tasks/<task>_rerender.hdf5  attrs rotations_deg (R,), c_ws (3,), image_size, source (demo file name)
      data/<demo>/agentview_rgb (R, T, H, W, 3) uint8, BOTTOM-UP like the LIBERO demo files
      data/<demo>/states8       (R, T, 8) raw state [eef pos, eef axis-angle, gripper] in each rotated frame
      data/<demo>/actions       (R, T, 7) [R dp, R omega, gripper] in each rotated frame
Index r of the leading axis is rotations_deg[r]; theta = 0 reproduces the original render.
With `frame_stride` N > 1 (for `savla probe`), only frames t = 0, N, 2N, ... are rendered (the
others are zero images; states8 and actions hold every frame) and index.json has frame_stride N;
training readers refuse such a rerender.

With `random_deg` (random angles, beyond the paper's fixed ones), every frame is rendered once at its own angle
theta ~ U(-random_deg, random_deg), a pure function of (seed, source file, demo, frame):
index.json has mode "random", random_deg and seed, rotations_deg is [], the leading axis has
length 1, and each demo also holds
      data/<demo>/theta_deg     (1, T) float64 the angle of each frame, degrees
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from savla_cli.formats import demos as D
from savla_cli.formats.orientation import bottom_up
from savla_cli.infra import ui
from savla_cli.infra.errors import UserError
from savla_cli.formats.rerendered import KIND  # the reader of this format: savla_cli/formats/rerendered.py
from savla_cli.infra.store import Artifact, BuildContext, Store, write_json_atomic
from savla_cli.infra.options import options_from

STAGE = "rerender"
VERSION = 1


def frame_angle(seed: int, source: str, demo: str, t: int, max_deg: float) -> float:
    """theta ~ U(-max_deg, max_deg) degrees of one frame, a pure function of its arguments."""
    h = hashlib.sha256(f"{seed}|{source}|{demo}|{t}".encode()).digest()
    return (2.0 * int.from_bytes(h[:8], "little") / 2.0**64 - 1.0) * float(max_deg)


def rerender_task(
    td: D.TaskDemos,
    suite: str,
    task_index: int,
    rotations: list[float],
    out: Path,
    progress=None,
    random_deg: float | None = None,
    seed: int = 0,
    frame_stride: int = 1,
) -> int:
    from savla_cli.sim import make_env
    from savla_cli.sim.rotation import RotatedScene

    frames = 0
    with td.open() as src:
        size = int(src[f"data/{td.demos[0]}/obs/agentview_rgb"].shape[1])
        env = make_env(suite, task_index, image_size=size, render=True, cameras=("agentview",))
        tmp = out.with_name(f".{out.name}.tmp")
        try:
            with D.open_h5(tmp, "w") as f:
                f.attrs["rotations_deg"] = np.asarray(rotations, dtype=np.float64)
                f.attrs["image_size"] = size
                f.attrs["source"] = td.file.name
                for k, key in enumerate(td.demos):
                    g = src[f"data/{key}"]
                    states = np.asarray(g["states"], dtype=np.float64)
                    actions = np.asarray(g["actions"], dtype=np.float64)
                    if "model_file" in g.attrs:
                        env.reset_from_model_xml(D.attr_str(g.attrs["model_file"]))
                    T = len(states)
                    if random_deg is not None:  # (1, T): each frame at its own angle
                        angles = np.array([[frame_angle(seed, td.file.name, key, t, random_deg) for t in range(T)]])
                    else:  # (R, T): every frame at every angle
                        angles = np.repeat(np.asarray(rotations, np.float64)[:, None], T, axis=1)
                    imgs = np.zeros((*angles.shape, size, size, 3), dtype=np.uint8)
                    s8, acts = np.zeros((*angles.shape, 8)), np.zeros((*angles.shape, 7))
                    scene = None
                    for r, t in np.ndindex(angles.shape):
                        if scene is None or scene.theta_deg != angles[r, t]:
                            scene = RotatedScene(env, float(angles[r, t]))
                        env.set_state(states[t])
                        if t % frame_stride == 0:  # the others stay zero (states and actions are every frame's)
                            imgs[r, t] = bottom_up(env.render("agentview"))
                        s8[r, t] = scene.state_to_policy(env.observe().state)
                        acts[r, t] = scene.action_to_policy(actions[t])
                    RotatedScene(env, 0.0)
                    d = f.create_group(f"data/{key}")
                    d.create_dataset("agentview_rgb", data=imgs, compression="gzip", chunks=(1, 1, size, size, 3))
                    d.create_dataset("states8", data=s8)
                    d.create_dataset("actions", data=acts)
                    if random_deg is not None:
                        d.create_dataset("theta_deg", data=angles)
                    frames += T
                    if progress:
                        progress(k + 1)
                f.attrs["c_ws"] = env.c_ws
            os.replace(tmp, out)
        finally:
            env.close()
    return frames


@dataclass(frozen=True)
class Options:
    """rerender's knobs, checked on construction: a bad value raises the one-line UserError naming
    its flag. Swept angles (every frame at every angle of `rotations`, degrees) or, with
    `random_deg`, one angle per frame from U(-random_deg, random_deg) drawn with `seed` (then
    `rotations` is ignored)."""

    rotations: list[float]
    random_deg: float | None = None
    seed: int = 0
    frame_stride: int = 1  # render every Nth frame only (a probe's rerender; training needs every frame)

    def __post_init__(self):
        if self.random_deg is not None and not 0 < self.random_deg <= 180:
            raise UserError(f"--random-deg: {self.random_deg:g} must be in (0, 180] degrees")
        if not 1 <= self.frame_stride <= 1000:
            raise UserError(f"--frame-stride: {self.frame_stride} must be in 1-1000 (frames)")
        if self.frame_stride > 1 and self.random_deg is not None:
            raise UserError("--frame-stride: only with swept angles (--rotations), not with --random-deg")

    def angles(self) -> list[float]:
        """The swept angles every frame is rendered at ([] with random_deg)."""
        return [] if self.random_deg is not None else [float(r) for r in self.rotations]

    def params(self) -> dict:
        """The artifact's hashed params."""
        if self.random_deg is not None:
            return {
                "rotations_deg": [],
                "random_deg": float(self.random_deg),
                "seed": int(self.seed),
                "camera": "agentview",
            }
        stride = {"frame_stride": int(self.frame_stride)} if self.frame_stride > 1 else {}  # 1: ids as before
        return {"rotations_deg": self.angles(), "camera": "agentview", **stride}


def run(
    store: Store,
    parent: Artifact,
    options: Options | None = None,
    *,
    name: str | None = None,
    force: bool = False,
    **knobs,
) -> Artifact:
    """Build (or find) the rerender of the demos artifact `parent`; the knobs are `Options` (given
    whole, or as keyword arguments: run(store, demos, rotations=[0, 15], random_deg=None, seed=0))."""
    opts = options_from(Options, options, knobs, "rerender.run")
    tasks = D.load_demos(store, parent)
    D.require_sim_states(tasks, "rerender")  # it replays each frame's MuJoCo state
    from savla_cli.sim.env import libero_task

    resolved = [libero_task(td) for td in tasks]
    params, rotations, random_deg, seed = opts.params(), opts.angles(), opts.random_deg, opts.seed

    def work(tmp: Path, ctx: BuildContext) -> dict:
        (tmp / "tasks").mkdir(exist_ok=True)
        entries, frames, frames_now, resumed, t0 = [], 0, 0, 0, time.time()
        with ui.progress() as bar:
            for td, (suite, ti) in zip(tasks, resolved):
                rel = f"tasks/{Path(td.file).stem.removesuffix('_demo')}_rerender.hdf5"
                n = sum(td.lengths.get(d, 0) for d in td.demos)
                if (tmp / rel).is_file():  # resume: finished task files are kept
                    resumed += 1
                else:
                    b = bar.add_task(f"{suite} {ti} rerender", total=len(td.demos), info="")
                    rerender_task(
                        td,
                        suite,
                        ti,
                        rotations,
                        tmp / rel,
                        progress=lambda k: bar.update(b, completed=k),
                        random_deg=random_deg,
                        seed=seed,
                        frame_stride=opts.frame_stride,
                    )
                    frames_now += n
                frames += n
                entries.append(
                    {
                        "file": rel,
                        "source": td.file.name,
                        "suite": suite,
                        "task_index": ti,
                        "language": td.language,
                        "demos": list(td.demos),
                    }
                )
        index = {"kind": KIND, "parent": parent.id, "rotations_deg": params["rotations_deg"], "tasks": entries}
        if random_deg is not None:
            index.update(mode="random", random_deg=params["random_deg"], seed=params["seed"])
        if opts.frame_stride > 1:
            index["frame_stride"] = opts.frame_stride
        write_json_atomic(tmp / "index.json", index)
        per_frame = (1 if random_deg is not None else len(rotations)) / opts.frame_stride  # about
        renders, renders_now = round(frames * per_frame), round(frames_now * per_frame)
        secs = time.time() - t0
        return {
            "tasks": len(entries),
            "frames": frames,
            "rotations": params["rotations_deg"],
            "random_deg": params.get("random_deg"),
            "renders": renders,
            "seconds": round(secs, 1),  # this run's: a resumed run renders only the tasks it lacked
            "renders_this_run": renders_now,
            "resumed_tasks": resumed,
            "renders_per_s": round(renders_now / max(secs, 1e-9), 2),
        }

    return store.build(
        STAGE,
        version=VERSION,
        kind=KIND,
        params=params,
        inputs={"demos": parent},
        work=work,
        name=name,
        force=force,
        resumable=True,
        simulator_dependent=True,
    )  # its output depends on the simulator's version
