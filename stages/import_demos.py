"""`import-demos`: register LIBERO demonstration files (official HDF5 layout) as a demos artifact.

Every file is validated before anything is copied; the artifact id is the hash of the files'
contents, so importing the same files twice is a cache hit whatever their paths. Each task's
index in LIBERO's standard order is looked up from its BDDL file name (None if it is no LIBERO task).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from savla_cli import demos as D
from savla_cli.errors import UserError
from savla_cli.sim.env import task_index_of
from savla_cli.store import Artifact, BuildContext, Store, sha256_file

STAGE = "import-demos"
VERSION = 2  # 2: task_index looked up from the BDDL file name


def run(store: Store, paths: list[Path], *, name: str | None = None, force: bool = False) -> Artifact:
    if not paths:
        raise UserError("import-demos: give at least one LIBERO .hdf5 file")
    infos = [D.validate_demo_file(p) for p in paths]
    seen: dict[str, Path] = {}
    for info in infos:
        if info.path.name in seen:
            raise UserError(f"{info.path}: has the same file name as {seen[info.path.name]}; "
                            f"LIBERO keeps one file per task, rename one of them")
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
        return {"tasks": len(tasks), "demos": sum(len(i.demos) for i in infos),
                "frames": sum(sum(i.lengths.values()) for i in infos)}

    return store.build(STAGE, version=VERSION, kind=D.KIND, params={"files": files}, inputs={},
                       work=work, name=name, force=force)
