"""`import-demos`: register LIBERO demonstrations as a demos artifact, from the official HDF5 files
or from a LeRobot dataset folder (one with meta/info.json; formats v2.x and v3.0).

HDF5 files are validated before anything is copied; the artifact id is the hash of the files'
contents, so importing the same files twice is a cache hit whatever their paths. Each task's
index in LIBERO's standard order is looked up from its BDDL file name (None if it is no LIBERO task).

A LeRobot dataset is converted into the same layout, one HDF5 file per task (instruction), so the
stages after it read it as they read LIBERO's files: frames oriented by
`orientation.lerobot_to_bottom_up`, state split into ee_pos / ee_ori / gripper_states, actions as they
are, no MuJoCo `states` (`demos.SIM_ONLY`). Each instruction is matched to its LIBERO task by
name (`--suite` keeps one suite's episodes); the id hashes every file the conversion reads.
"""

from __future__ import annotations

import re
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

from savla_cli.formats import demos as D
from savla_cli.formats.orientation import LEROBOT_ORIENTATIONS
from savla_cli.formats import lerobot as LR
from savla_cli.infra import ui
from savla_cli.infra.errors import UserError
from savla_cli.sim.env import SUITES, task_index_of, task_info, tasks_with_language
from savla_cli.infra.store import Artifact, BuildContext, Store, sha256_file
from savla_cli.infra.options import options_from

STAGE = "import-demos"
VERSION = 2  # 2: task_index looked up from the BDDL file name


@dataclass(frozen=True)
class LeRobotOptions:
    """How a LeRobot dataset is read (its flags); None keys are found among LeRobot's usual names."""

    image_key: str | None = None  # third-person camera feature (default: savla_cli/formats/lerobot.py IMAGE_KEYS)
    wrist_key: str | None = None  # wrist camera feature (WRIST_KEYS)
    state_key: str | None = None  # 8-D state feature (STATE_KEYS)
    action_key: str | None = None  # 7-D action feature (ACTION_KEYS)
    orientation: str = "rotated-180"  # how its frames are stored (orientation.LEROBOT_ORIENTATIONS)
    suite: str | None = None  # keep only this suite's tasks

    def __post_init__(self):
        if self.orientation not in LEROBOT_ORIENTATIONS:
            raise UserError(
                f"--orientation: unknown '{self.orientation}'; choose one of {', '.join(LEROBOT_ORIENTATIONS)}"
            )
        if self.suite is not None and self.suite not in SUITES:
            raise UserError(f"--suite: unknown suite '{self.suite}'; choose one of {', '.join(SUITES)}")


@dataclass(frozen=True)
class Options:
    """import-demos' knobs: how a LeRobot dataset folder is read (`lerobot`; None: LeRobot's usual
    names, for a LeRobot folder; official HDF5 files take none). The HDF5 path's params are its
    files' names and contents (`params`), a LeRobot dataset's `run_lerobot` works out."""

    lerobot: LeRobotOptions | None = None

    def __post_init__(self):
        if self.lerobot is not None and not isinstance(self.lerobot, LeRobotOptions):
            raise TypeError(
                f"import_demos.Options: lerobot must be a LeRobotOptions, not {type(self.lerobot).__name__}"
            )

    @staticmethod
    def params(files: list[dict]) -> dict:
        """The hashed params of official HDF5 files: [{"name", "sha256"}] sorted by name, so the same
        files at any paths, given in any order, are one artifact."""
        return {"files": files}


def run(
    store: Store,
    paths: list[Path],
    options: Options | None = None,
    *,
    name: str | None = None,
    force: bool = False,
    **knobs,
) -> Artifact:
    """Register official LIBERO HDF5 files, or ONE LeRobot dataset folder, as a demos artifact; the
    knobs are `Options` (given whole, or as keyword arguments: run(store, [folder], lerobot=LeRobotOptions(...)))."""
    opts = options_from(Options, options, knobs, "import_demos.run")
    lerobot = opts.lerobot
    if not paths:
        raise UserError("import-demos: give at least one LIBERO .hdf5 file or one LeRobot dataset folder")
    folders = [Path(p) for p in paths if LR.is_lerobot_dataset(p)]
    if folders:
        if len(paths) != 1:
            raise UserError(f"{folders[0]}: is a LeRobot dataset; import it alone (one folder, no other paths)")
        return run_lerobot(store, folders[0], lerobot or LeRobotOptions(), name=name, force=force)
    if lerobot is not None:
        raise UserError(
            "--image-key, --wrist-key, --state-key, --action-key, --orientation and --suite read a "
            "LeRobot dataset folder (one with meta/info.json); drop them for HDF5 files"
        )
    infos = [D.validate_demo_file(p) for p in paths]
    seen: dict[str, Path] = {}
    for info in infos:
        if info.path.name in seen:
            raise UserError(
                f"{info.path}: has the same file name as {seen[info.path.name]}; "
                f"LIBERO keeps one file per task, rename one of them"
            )
        seen[info.path.name] = info.path
    infos.sort(key=lambda i: i.path.name)
    files = [{"name": i.path.name, "sha256": sha256_file(i.path)} for i in infos]

    def work(tmp: Path, ctx: BuildContext) -> dict:
        tasks = []
        for info in infos:
            rel = f"tasks/{info.path.name}"
            (tmp / "tasks").mkdir(exist_ok=True)
            shutil.copyfile(info.path, tmp / rel)
            tasks.append(D.task_entry(info, rel, task_index=task_index_of(info.suite, info.bddl_file_name)))
        D.write_demos_index(tmp, tasks)
        return {
            "tasks": len(tasks),
            "demos": sum(len(i.demos) for i in infos),
            "frames": sum(sum(i.lengths.values()) for i in infos),
        }

    return store.build(
        STAGE, version=VERSION, kind=D.KIND, params=opts.params(files), inputs={}, work=work, name=name, force=force
    )


# ------------------------------------------------------------------ LeRobot datasets


@dataclass
class _Task:
    language: str
    episodes: list
    suite: str | None = None
    index: int | None = None
    name: str = ""  # LIBERO's task name (its demo file's stem)
    bddl_path: str = ""  # absolute, from LIBERO's package


def _tasks(ds: LR.Dataset, suite: str | None) -> tuple[list[_Task], int]:
    """The dataset's episodes grouped by instruction (first-seen order), each matched to its LIBERO
    task, and how many episodes `suite` left out."""
    groups: dict[str, _Task] = {}
    for e in ds.episodes:
        groups.setdefault(e.task, _Task(e.task, [])).episodes.append(e)
    kept, skipped = [], 0
    for t in groups.values():
        hits = tasks_with_language(t.language, [suite] if suite else SUITES)
        if len(hits) > 1:
            raise UserError(
                f"{ds.root}: the instruction '{t.language}' is a task of "
                f"{', '.join(s for s, _ in hits)}; pick one with --suite"
            )
        if not hits and suite:
            skipped += len(t.episodes)
            continue
        if hits:
            info = task_info(*hits[0])
            t.suite, t.index, t.name, t.bddl_path = info.suite, info.task_index, info.name, info.bddl_file
        else:
            ui.log(
                f"import-demos: '{t.language}' is no task of {', '.join(SUITES)}; imported without a scene "
                f"(cache-features then needs --c-ws)"
            )
        kept.append(t)
    if not kept:
        raise UserError(f"--suite: no episode of {ds.root} is a task of {suite}")
    return kept, skipped


def _file_name(t: _Task, taken: set) -> str:
    stem = t.name or re.sub(r"[^a-z0-9]+", "_", t.language.lower()).strip("_")[:120] or "task"
    if stem in taken and t.suite:
        stem = f"{t.suite}_{stem}"
    while stem in taken:
        stem += "_"
    taken.add(stem)
    return f"{stem}_demo.hdf5"


def run_lerobot(
    store: Store, root: Path, opts: LeRobotOptions, *, name: str | None = None, force: bool = False
) -> Artifact:
    ds = LR.open_dataset(
        root, image_key=opts.image_key, wrist_key=opts.wrist_key, state_key=opts.state_key, action_key=opts.action_key
    )
    tasks, skipped = _tasks(ds, opts.suite)
    files = [{"name": str(p.relative_to(root)), "sha256": sha256_file(p)} for p in ds.files()]
    params = {
        "format": "lerobot",
        "codebase_version": ds.version,
        "files": files,
        "keys": asdict(ds.keys),
        "orientation": opts.orientation,
        "suite": opts.suite,
    }

    def work(tmp: Path, ctx: BuildContext) -> dict:
        (tmp / "tasks").mkdir(exist_ok=True)
        reader, entries, taken = LR.EpisodeReader(ds), [], set()
        with ui.progress() as bar:
            for t in tasks:
                rel = f"tasks/{_file_name(t, taken)}"
                b = bar.add_task(f"import {t.name or t.language[:40]}", total=len(t.episodes), info="")
                bddl = f"libero/bddl_files/{t.suite}/{Path(t.bddl_path).name}" if t.suite else ""
                text = Path(t.bddl_path).read_text() if t.bddl_path else ""
                problem = re.search(r"\(problem\s+([^\s)]+)", text)
                problem_name = problem.group(1).lower() if problem else ""
                with D.LiberoFileWriter(
                    tmp / rel,
                    env_name=problem.group(1) if problem else "",
                    problem_info={
                        "problem_name": problem_name,
                        "domain_name": "robosuite",
                        "language_instruction": t.language,
                    },
                    bddl_file_name=bddl,
                    bddl_file_content=text,
                    env_args={
                        "source": "lerobot",
                        "codebase_version": ds.version,
                        "fps": ds.fps,
                        "keys": asdict(ds.keys),
                    },
                ) as w:
                    for j, e in enumerate(t.episodes):
                        a = reader.read(e)
                        w.add_demo(
                            f"demo_{j}",
                            obs=LR.libero_obs(a, opts.orientation),
                            actions=a["action"],
                            states=None,
                            attrs={"lerobot_episode_index": e.index},
                        )
                        bar.update(b, completed=j + 1)
                info = D.validate_demo_file(tmp / rel, sim_states=False)
                entries.append(D.task_entry(info, rel, suite=t.suite, task_index=t.index, sim_states=False))
        D.write_demos_index(tmp, entries)
        return {
            "tasks": len(entries),
            "demos": sum(len(t.episodes) for t in tasks),
            "frames": sum(e.length for t in tasks for e in t.episodes),
            "format": f"lerobot {ds.version}",
            "episodes_skipped": skipped,
        }

    return store.build(STAGE, version=VERSION, kind=D.KIND, params=params, inputs={}, work=work, name=name, force=force)
