"""`collect`: scripted demonstrations in the official LIBERO HDF5 layout (a demos artifact).

Per task, two passes: (1) roll the scripted expert out without any renderer and keep the
successful episodes' sim states and actions; (2) rebuild each demo's model, set every saved
state and render both 128 px cameras through the env's own renderer, storing images bottom-up
as LIBERO does. Init layouts: LIBERO's placement sampler after a HARD reset (a soft reset
misplaces objects that start on fixtures) plus a widened perturbation, never within 1 cm of one
of LIBERO's 50 fixed init states, which savla keeps for evaluation (`demo_layout`,
`savla_cli.sim.layouts.perturb_layout`). Tasks finish one at a time; an interrupted run resumes
at the first unfinished task (a task file half-written when it stopped is dropped and redone).
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from savla_cli.formats import demos as D
from savla_cli.formats.orientation import bottom_up
from savla_cli.infra import ui
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, BuildContext, Store, drop_temp_files, write_json_atomic
from savla_cli.infra.options import options_from

STAGE = "collect"
VERSION = 2  # 2: hard resets for demo layouts, grasp retries
CAMERA_KEYS = {"agentview": "agentview_rgb", "robot0_eye_in_hand": "eye_in_hand_rgb"}


def episode_seed(seed: int, task_index: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, task_index, attempt]).generate_state(1)[0])


def demo_layout(env, seed: int, *, radius: float = 0.03) -> float:
    """Reset `env` to the demo layout of episode seed `seed`; returns its distance (m) to the
    nearest fixed init state. The env must do HARD resets (`make_env(..., hard_reset=True)`):
    a soft reset keeps the first model's fixture placement while LIBERO re-samples the objects
    placed on fixtures (a bowl on the stove or cabinet, in the drawer), which then land tens of
    cm from where they belong (~0.25-0.4 m from every fixed init state, measured on Spatial 4
    and 7). `perturb_layout` refuses such layouts."""
    from savla_cli.sim.layouts import perturb_layout

    np.random.seed(seed % (2**32))  # LIBERO's placement sampler draws from the global np.random
    env.reset()
    return perturb_layout(env, np.random.default_rng(seed), radius=radius)


def collect_states(
    suite: str, task_index: int, n_demos: int, seed: int, *, max_attempts: int, radius: float, progress=None
) -> tuple[list[dict], dict]:
    """Pass 1: successful expert episodes (states, actions, model XML), no renderer."""
    from savla_cli.sim import make_env
    from savla_cli.sim.expert import ScriptedExpert

    with make_env(suite, task_index, render=False, hard_reset=True) as env:
        expert = ScriptedExpert()
        kept, reasons, attempts = [], Counter(), 0
        t0 = time.time()
        while len(kept) < n_demos and attempts < max_attempts:
            s = episode_seed(seed, task_index, attempts)
            attempts += 1
            try:
                dist = demo_layout(env, s, radius=radius)
            except RuntimeError:
                reasons["no layout"] += 1
                continue
            ep = expert.rollout(env, seed=s)
            reasons[ep.reason] += 1
            if ep.success:
                kept.append(
                    {
                        "states": ep.states,
                        "actions": ep.actions,
                        "model_file": env.model_xml(),
                        "seed": s,
                        "layout_distance": dist,
                    }
                )
                if progress:
                    progress(len(kept))
    secs = time.time() - t0
    return kept, {
        "attempts": attempts,
        "successes": len(kept),
        "outcomes": dict(reasons),
        "seconds_states": round(secs, 2),
        "seconds_per_demo_states": round(secs / max(1, len(kept)), 3),
    }


def render_demo(env, demo: dict) -> dict[str, np.ndarray]:
    """Pass 2 for one demo: the official obs arrays from its saved states (images bottom-up)."""
    from robosuite.utils import transform_utils as T

    env.reset_from_model_xml(demo["model_file"])
    obs = {k: [] for k in (*CAMERA_KEYS.values(), "ee_pos", "ee_ori", "ee_states", "gripper_states", "joint_states")}
    robot_states = []
    for state in demo["states"]:
        env.set_state(state)
        for cam, key in CAMERA_KEYS.items():
            obs[key].append(bottom_up(env.render(cam)))  # LIBERO stores images bottom-up
        r = env.robot_arrays()
        ori = T.quat2axisangle(r["eef_quat"])
        obs["ee_pos"].append(r["eef_pos"])
        obs["ee_ori"].append(ori)
        obs["ee_states"].append(np.concatenate([r["eef_pos"], ori]))
        obs["gripper_states"].append(r["gripper_qpos"])
        obs["joint_states"].append(r["joint_pos"])
        robot_states.append(np.concatenate([r["gripper_qpos"], r["eef_pos"], r["eef_quat"]]))
    out = {k: np.stack(v).astype(np.uint8 if k in CAMERA_KEYS.values() else np.float64) for k, v in obs.items()}
    out["robot_states"] = np.stack(robot_states)
    return out


_RENDER_ENV = None  # a render worker's env (`_render_init`)


def _render_init(suite: str, task_index: int, image_size: int) -> None:
    """A render worker process: one thread for llvmpipe and torch, its own env (closed at exit)."""
    global _RENDER_ENV
    os.environ["OMP_NUM_THREADS"] = os.environ["LP_NUM_THREADS"] = "1"
    from savla_cli.sim import make_env

    _RENDER_ENV = make_env(suite, task_index, image_size=image_size, render=True)


def _render_one(demo: dict) -> dict[str, np.ndarray]:
    return render_demo(_RENDER_ENV, demo)


def rendered_demos(env, kept: list[dict], suite: str, task_index: int, image_size: int, workers: int = 1):
    """`render_demo` of each kept demo, in order: in this process, or split over `workers` processes
    (each demo is rendered from its own saved states, so the frames are the same either way)."""
    if workers <= 1 or len(kept) <= 1:
        for demo in kept:
            yield render_demo(env, demo)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    payload = [{"model_file": d["model_file"], "states": d["states"]} for d in kept]
    with ProcessPoolExecutor(
        min(workers, len(kept)),
        mp_context=mp.get_context("spawn"),
        initializer=_render_init,
        initargs=(suite, task_index, image_size),
    ) as ex:
        yield from ex.map(_render_one, payload)


def write_task_file(
    path: Path, suite: str, task_index: int, kept: list[dict], image_size: int, progress=None, workers: int = 1
) -> float:
    """Pass 2: render every kept demo (in `workers` processes when more than one) and write the
    task's HDF5 file; returns seconds spent."""
    from savla_cli.sim import make_env

    with make_env(suite, task_index, image_size=image_size, render=workers <= 1) as env:
        info = env.info
        raw = env.raw
        t0 = time.time()
        env_args = {
            "type": 1,
            "env_name": raw.problem_name,
            "problem_info": {
                "problem_name": raw.problem_name,
                "domain_name": raw.domain_name,
                "language_instruction": raw.language_instruction,
            },
            "bddl_file": info.bddl_file,
            "env_kwargs": {
                "robots": ["Panda"],
                "controller": "OSC_POSE",
                "camera_names": list(CAMERA_KEYS),
                "camera_heights": image_size,
                "camera_widths": image_size,
                "control_freq": 20,
            },
        }
        with D.LiberoFileWriter(
            path,
            env_name=raw.problem_name,
            problem_info=env_args["problem_info"],
            bddl_file_name=info.bddl_file,
            bddl_file_content=Path(info.bddl_file).read_text(),
            env_args=env_args,
        ) as w:
            for i, (demo, obs) in enumerate(
                zip(kept, rendered_demos(env, kept, suite, task_index, image_size, workers))
            ):
                robot_states = obs.pop("robot_states")
                n = len(demo["actions"])
                dones = np.zeros(n, dtype=np.uint8)
                dones[-1] = 1
                w.add_demo(
                    f"demo_{i}",
                    obs=obs,
                    actions=demo["actions"],
                    states=demo["states"],
                    robot_states=robot_states,
                    rewards=dones.copy(),
                    dones=dones,
                    init_state=demo["states"][0],
                    model_file=demo["model_file"],
                )
                if progress:
                    progress(i + 1)
    return time.time() - t0


def collect_task(
    suite: str,
    task_index: int,
    name: str,
    tmp: Path,
    *,
    demos_per_task: int,
    seed: int,
    max_attempts: int,
    radius: float,
    image_size: int,
    bar=None,
    render_workers: int = 1,
) -> dict:
    """One task, both passes, into `tmp/tasks/<name>_demo.hdf5`; its metrics go to
    `tmp/progress/<task>.json` last, so a marker means the task file is whole."""
    rel = f"tasks/{name}_demo.hdf5"
    label = f"{suite} {task_index}"
    b1 = bar.add_task(f"{label} rollouts", total=demos_per_task, info="") if bar else None
    kept, m = collect_states(
        suite,
        task_index,
        demos_per_task,
        seed,
        max_attempts=max_attempts,
        radius=radius,
        progress=(lambda k: bar.update(b1, completed=k)) if bar else None,
    )
    if not kept:
        raise RuntimeError(
            f"{suite} task {task_index}: the expert kept no demo in {m['attempts']} attempts ({m['outcomes']})"
        )
    b2 = bar.add_task(f"{label} rendering", total=len(kept), info="") if bar else None
    secs = write_task_file(
        tmp / rel,
        suite,
        task_index,
        kept,
        image_size,
        progress=(lambda k: bar.update(b2, completed=k)) if bar else None,
        workers=render_workers,
    )
    frames = int(sum(len(d["actions"]) for d in kept))
    m.update(
        {
            "seconds_render": round(secs, 2),
            "frames": frames,
            "seconds_per_demo_render": round(secs / len(kept), 3),
            "seconds_per_demo": round((m["seconds_states"] + secs) / len(kept), 3),
            "attempts_per_demo": round(m["attempts"] / len(kept), 3),
            "min_layout_distance_m": round(min(d["layout_distance"] for d in kept), 4),
        }
    )
    write_json_atomic(tmp / "progress" / f"{task_index}.json", m)
    return m


def _task_worker(args: tuple) -> dict:
    """A `--workers` process: one task, one thread for torch and llvmpipe (set before any import)."""
    suite, task_index, name, tmp, kw = args
    os.environ["OMP_NUM_THREADS"] = os.environ["LP_NUM_THREADS"] = "1"
    return collect_task(suite, task_index, name, Path(tmp), **kw)


@dataclass(frozen=True)
class Options:
    """collect's knobs, checked on construction: a bad value raises the one-line UserError naming
    its flag (the suite and task indices are looked up in LIBERO's task list, no simulator runs).
    `workers` processes collect whole tasks side by side, or split the rendering pass of the one
    task left: an execution knob, not hashed (each task's demos are a function of (seed, task)
    alone, so the artifact is the same at any count)."""

    suite: str
    tasks: list[int]
    demos_per_task: int
    seed: int = 0
    image_size: int = 128
    radius: float = 0.03  # m: the widened layout perturbation (`demo_layout`)
    max_attempts_per_demo: float = 3.0
    workers: int = 1  # not hashed

    def __post_init__(self):
        from savla_cli.sim.env import task_info
        from savla_cli.sim.expert import covered

        for t in self.tasks:
            task_info(self.suite, t)  # the suite and the index exist
        missing = [t for t in self.tasks if not covered(self.suite, t)]
        if missing:
            raise UserError(
                f"--tasks: the scripted expert does not cover {self.suite} task(s) {','.join(map(str, missing))}"
            )
        if self.demos_per_task < 1:
            raise UserError("--demos-per-task: must be at least 1")
        if self.workers < 1:
            raise UserError("--workers: must be at least 1")

    def max_attempts(self) -> int:
        """Expert rollouts allowed per task."""
        return int(np.ceil(self.max_attempts_per_demo * self.demos_per_task)) + 2

    def params(self) -> dict:
        """The artifact's hashed params ("expert": pick-place-v2 where the old pick-and-place
        expert made every task, so those ids stay as they were; skills-v3 otherwise)."""
        from savla_cli.sim.expert import expert_tag

        return {
            "suite": self.suite,
            "tasks": list(self.tasks),
            "demos_per_task": self.demos_per_task,
            "seed": self.seed,
            "image_size": self.image_size,
            "layout_radius": self.radius,
            "max_attempts_per_demo": self.max_attempts_per_demo,
            "expert": expert_tag(self.suite, self.tasks),
        }


def run(
    store: Store, options: Options | None = None, *, name: str | None = None, force: bool = False, **knobs
) -> Artifact:
    """Build (or find) the demos artifact; the knobs are `Options` (given whole, or as keyword
    arguments: run(store, suite="libero_object", tasks=[3], demos_per_task=1, workers=2))."""
    from savla_cli.sim.env import task_info

    opts = options_from(Options, options, knobs, "collect.run")
    suite, workers = opts.suite, opts.workers
    infos = [task_info(suite, t) for t in opts.tasks]
    params = opts.params()
    kw = {
        "demos_per_task": opts.demos_per_task,
        "seed": opts.seed,
        "max_attempts": opts.max_attempts(),
        "radius": opts.radius,
        "image_size": opts.image_size,
    }

    def work(tmp: Path, ctx: BuildContext) -> dict:
        if ctx.resumed:  # a task file half-written when the last attempt was killed: redone below
            stray = drop_temp_files(tmp)
            if stray:
                ui.log(f"resuming: dropped {len(stray)} half-written file(s) of the interrupted attempt")
        done_dir = tmp / "progress"
        done_dir.mkdir(exist_ok=True)
        per_task = {}
        todo = []
        for info in infos:
            marker = done_dir / f"{info.task_index}.json"
            if marker.is_file() and (tmp / f"tasks/{info.name}_demo.hdf5").is_file():  # finished before
                per_task[info.task_index] = json.loads(marker.read_text())
            else:
                todo.append(info)
        if workers <= 1 or len(todo) <= 1:
            with ui.progress() as bar:
                for info in todo:  # one task left: its render pass is split over the workers
                    per_task[info.task_index] = collect_task(
                        suite, info.task_index, info.name, tmp, bar=bar, render_workers=workers, **kw
                    )
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with (
                ui.progress() as bar,
                ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn")) as ex,
            ):
                tid = bar.add_task(
                    f"{suite}: tasks ({workers} workers)", total=len(infos), completed=len(per_task), info=""
                )
                futs = {ex.submit(_task_worker, (suite, i.task_index, i.name, str(tmp), kw)): i for i in todo}
                for f in as_completed(futs):
                    per_task[futs[f].task_index] = m = f.result()
                    bar.update(tid, advance=1, info=f"task {futs[f].task_index}: {m['successes']} demos")
        entries = [
            D.task_entry(
                D.validate_demo_file(tmp / f"tasks/{i.name}_demo.hdf5"),
                f"tasks/{i.name}_demo.hdf5",
                suite=suite,
                task_index=i.task_index,
            )
            for i in infos
        ]
        D.write_demos_index(tmp, entries)
        demos = sum(m["successes"] for m in per_task.values())
        s_states = sum(m["seconds_states"] for m in per_task.values())
        s_render = sum(m["seconds_render"] for m in per_task.values())
        return {
            "tasks": len(entries),
            "demos": demos,
            "workers": workers,
            "frames": sum(m["frames"] for m in per_task.values()),
            "attempts": sum(m["attempts"] for m in per_task.values()),
            "demos_per_hour_states_only": round(3600 * demos / max(s_states, 1e-9), 1),
            "demos_per_hour_with_rendering": round(3600 * demos / max(s_states + s_render, 1e-9), 1),
            "per_task": {str(k): v for k, v in sorted(per_task.items())},
        }

    return store.build(
        STAGE,
        version=VERSION,
        kind=D.KIND,
        params=params,
        inputs={},
        work=work,
        name=name,
        force=force,
        resumable=True,
        simulator_dependent=True,
    )  # its output depends on the simulator's version
