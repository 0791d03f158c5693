"""Demonstrations in the official LIBERO HDF5 layout: validate, write, and read demos artifacts.

One HDF5 file per task, exactly as LIBERO ships them:

    data                       attrs env_name, problem_info (JSON, has language_instruction),
                               bddl_file_name, bddl_file_content, env_args (JSON), num_demos, total
    data/demo_<i>/obs/         agentview_rgb, eye_in_hand_rgb (T, H, W, 3) uint8, stored BOTTOM-UP
                               (raw MuJoCo row order; flip rows for an upright image),
                               ee_pos (T, 3), ee_ori (T, 3) axis-angle, ee_states (T, 6),
                               gripper_states (T, 2), joint_states (T, 7)
    data/demo_<i>/actions      (T, 7)  [dpos(3), daxis-angle(3), gripper]
    data/demo_<i>/states       (T, n)  flattened MuJoCo state, replayable for re-rendering
    data/demo_<i>/robot_states, rewards (T,), dones (T,);  attrs num_samples, init_state, model_file

A demos artifact (from `import-demos`, `collect` or `subset`) holds an `index.json` listing its
tasks; each entry names the artifact that holds the file, so a subset copies no data.

Files converted from a LeRobot dataset (`import-demos` of a LeRobot folder) have this layout less
what such datasets do not record: `states` (so no `rerender`), and `obs/joint_states` unless the
dataset has joint positions; their index entries say `"sim_states": false` (`SIM_ONLY`).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from savla_cli.infra.errors import UserError
from savla_cli.formats.orientation import upright

INDEX = "index.json"
KIND = "demos"

# key: (trailing shape, or None for "any width"; dtype family)
OBS_KEYS: dict[str, tuple[tuple | None, str]] = {
    "agentview_rgb": (None, "image"),
    "eye_in_hand_rgb": (None, "image"),
    "ee_pos": ((3,), "float"),
    "ee_ori": ((3,), "float"),
    "ee_states": ((6,), "float"),
    "gripper_states": ((2,), "float"),
    "joint_states": ((7,), "float"),
}
DEMO_KEYS: dict[str, tuple[tuple | None, str]] = {
    "actions": ((7,), "float"),
    "states": (None, "float"),
}
OPTIONAL_DEMO_KEYS: dict[str, tuple[tuple | None, str]] = {
    "robot_states": (None, "float"),
    "rewards": ((), "number"),
    "dones": ((), "number"),
}
DATA_ATTRS = ("problem_info", "bddl_file_name")
# What a file converted from a LeRobot dataset may lack (module docstring): keys under data/demo_<i>/.
SIM_ONLY = ("states", "obs/joint_states")


def _h5py():
    import h5py  # imported lazily: the CLI's --help must not pay for it

    return h5py


def open_h5(path: Path | str, mode: str = "r"):
    """An `h5py.File` (h5py imported lazily); use as a context manager."""
    return _h5py().File(path, mode)


def frames_upright(f, demo: str, index, camera: str = "agentview_rgb") -> np.ndarray:
    """Upright frames `index` (an int or increasing indices) of `camera` (agentview_rgb or
    eye_in_hand_rgb) of `demo` in an open task file (`TaskDemos.open()`)."""
    return upright(f[f"data/{demo}/obs/{camera}"][index])


def _bad(path: Path, what: str) -> UserError:
    return UserError(f"{path}: {what}")


def _check_array(path: Path, where: str, ds: Any, trailing: tuple | None, family: str, length: int | None):
    h5py = _h5py()
    if not isinstance(ds, h5py.Dataset):
        raise _bad(path, f"{where} is a group, expected a dataset")
    shape, dtype = ds.shape, ds.dtype
    if len(shape) == 0 or shape[0] == 0:
        raise _bad(path, f"{where} is empty (shape {shape})")
    if family == "image":
        if len(shape) != 4 or shape[3] != 3:
            raise _bad(path, f"{where} has shape {shape}, expected (T, H, W, 3)")
        if shape[1] == 0 or shape[2] == 0:
            raise _bad(path, f"{where} has empty images (shape {shape}), expected (T, H, W, 3) with H, W >= 1")
        if dtype != np.uint8:
            raise _bad(path, f"{where} has dtype {dtype}, expected uint8")
    else:
        if trailing is not None and tuple(shape[1:]) != trailing:
            raise _bad(
                path,
                f"{where} has shape {shape}, expected (T, {', '.join(map(str, trailing))})"
                if trailing
                else f"{where} has shape {shape}, expected (T,)",
            )
        if trailing is None and len(shape) != 2:
            raise _bad(path, f"{where} has shape {shape}, expected (T, n)")
        if trailing is None and shape[1] == 0:
            raise _bad(path, f"{where} has zero width (shape {shape}), expected (T, n) with n >= 1")
        ok = (
            np.issubdtype(dtype, np.floating)
            if family == "float"
            else (np.issubdtype(dtype, np.number) or dtype == np.bool_)
        )
        if not ok:
            raise _bad(path, f"{where} has dtype {dtype}, expected {'float' if family == 'float' else 'numeric'}")
    if length is not None and shape[0] != length:
        raise _bad(path, f"{where} has {shape[0]} steps but actions has {length}; lengths must agree")
    if family != "image" and np.issubdtype(dtype, np.floating):
        bad = ~np.isfinite(ds[()])
        if bad.any():
            first = np.argwhere(bad)[0]
            demo = where.split("/")[1] if where.count("/") >= 1 else where
            raise _bad(
                path,
                f"demo {demo}: {where} has {int(bad.sum())} NaN or inf value(s) (first at index "
                f"{tuple(int(i) for i in first)}); fix or drop that demo",
            )


@dataclass
class TaskFileInfo:
    """What validation learned about one task file."""

    path: Path
    language: str
    problem_name: str
    bddl_file_name: str
    demos: list[str]
    lengths: dict[str, int]
    suite: str | None
    image_size: tuple[int, int]


def demo_sort_key(key: str) -> tuple:
    m = re.fullmatch(r"demo_(\d+)", key)
    return (0, int(m.group(1)), key) if m else (1, 0, key)


def validate_demo_file(path: Path | str, *, sim_states: bool = True) -> TaskFileInfo:
    """Check one file against the official layout; raise a one-line UserError naming file, demo, key.
    Every float dataset is read whole and must be finite (no NaN or inf); images need H, W >= 1.
    `sim_states=False` (files converted from LeRobot) lets the SIM_ONLY keys be absent."""
    path = Path(path)
    h5py = _h5py()
    if path.is_dir():
        raise _bad(
            path,
            "is a folder; give the LIBERO demonstration files in it (e.g. folder/*_demo.hdf5), or a "
            "LeRobot dataset folder (it has meta/info.json)",
        )
    if not path.is_file():
        raise _bad(path, "no such file")
    if not h5py.is_hdf5(path):
        raise _bad(path, "not an HDF5 file; give LIBERO demonstration files (*.hdf5)")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise _bad(path, f"cannot be opened as HDF5 ({e})") from None
    with f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise _bad(path, "missing group 'data' (not the LIBERO demonstration layout)")
        data = f["data"]
        for a in DATA_ATTRS:
            if a not in data.attrs:
                raise _bad(path, f"data is missing attribute '{a}'")
        try:
            info = json.loads(_str(data.attrs["problem_info"]))
            language = info["language_instruction"]
        except (ValueError, KeyError, TypeError):
            raise _bad(path, "data attribute 'problem_info' is not JSON with 'language_instruction'") from None
        demos = sorted((k for k in data.keys() if k.startswith("demo")), key=demo_sort_key)
        if not demos:
            raise _bad(path, "data has no demo_<i> groups")
        lengths, size = {}, None
        for d in demos:
            g = data[d]
            if not isinstance(g, h5py.Group):
                raise _bad(path, f"data/{d} is not a group")
            for k in DEMO_KEYS:
                if k not in g and (sim_states or k not in SIM_ONLY):
                    raise _bad(path, f"data/{d} is missing '{k}'")
            _check_array(path, f"data/{d}/actions", g["actions"], *DEMO_KEYS["actions"], None)
            n = g["actions"].shape[0]
            if "states" in g:
                _check_array(path, f"data/{d}/states", g["states"], *DEMO_KEYS["states"], n)
            for k, spec in OPTIONAL_DEMO_KEYS.items():
                if k in g:
                    _check_array(path, f"data/{d}/{k}", g[k], *spec, n)
            if "obs" not in g or not isinstance(g["obs"], h5py.Group):
                raise _bad(path, f"data/{d} is missing group 'obs'")
            for k, spec in OBS_KEYS.items():
                if k not in g["obs"] and not sim_states and f"obs/{k}" in SIM_ONLY:
                    continue
                if k not in g["obs"]:
                    raise _bad(path, f"data/{d}/obs is missing '{k}'")
                _check_array(path, f"data/{d}/obs/{k}", g["obs"][k], *spec, n)
            img = tuple(g["obs"]["agentview_rgb"].shape[1:3])
            if size is None:
                size = img
            elif img != size:
                raise _bad(path, f"data/{d}/obs/agentview_rgb is {img}, other demos are {size}")
            lengths[d] = n
        bddl = _str(data.attrs["bddl_file_name"])
        return TaskFileInfo(
            path=path,
            language=str(language),
            problem_name=str(info.get("problem_name", "")),
            bddl_file_name=bddl,
            demos=demos,
            lengths=lengths,
            suite=suite_from_bddl(bddl),
            image_size=size,
        )


def _str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def attr_str(v: Any) -> str:
    """An HDF5 string attribute as `str` (h5py returns `bytes` or `str` depending on how it was written)."""
    return _str(v)


SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


def suite_from_bddl(bddl_file_name: str) -> str | None:
    """The suite a BDDL path belongs to (LIBERO keeps each suite's files in a folder of its name)."""
    parts = Path(bddl_file_name).parts
    for s in SUITES:
        if s in parts:
            return s
    return None


# ------------------------------------------------------------------ writing


class LiberoFileWriter:
    """Write one task's demonstrations in the official layout, to a temporary name first.

        with LiberoFileWriter(path, env_name=..., problem_info={...}, bddl_file_name=...,
                              bddl_file_content=..., env_args={...}) as w:
            w.add_demo("demo_0", obs={...}, actions=..., states=..., ...)

    Images go in as given: callers pass them bottom-up, as LIBERO stores them.
    """

    def __init__(
        self,
        path: Path | str,
        *,
        env_name: str,
        problem_info: dict,
        bddl_file_name: str,
        bddl_file_content: str,
        env_args: dict,
        compression: str | None = "gzip",
    ):
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        self.attrs = dict(
            env_name=env_name,
            problem_info=json.dumps(problem_info),
            bddl_file_name=bddl_file_name,
            bddl_file_content=bddl_file_content,
            env_args=json.dumps(env_args),
        )
        self.compression = compression
        self.total = 0
        self.n = 0
        self.f = None

    def __enter__(self) -> LiberoFileWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = _h5py().File(self.tmp, "w")
        self.data = self.f.create_group("data")
        for k, v in self.attrs.items():
            self.data.attrs[k] = v
        return self

    def add_demo(
        self,
        key: str,
        *,
        obs: dict[str, np.ndarray],
        actions: np.ndarray,
        states: np.ndarray | None,
        robot_states: np.ndarray | None = None,
        rewards: np.ndarray | None = None,
        dones: np.ndarray | None = None,
        init_state: np.ndarray | None = None,
        model_file: str | None = None,
        attrs: dict | None = None,
    ) -> None:
        """`states` None only for data that never had them (SIM_ONLY); `attrs` go on the demo's group."""
        g = self.data.create_group(key)
        og = g.create_group("obs")
        for k, v in obs.items():
            v = np.asarray(v)
            kw = dict(compression=self.compression, chunks=(1,) + v.shape[1:]) if v.ndim == 4 else {}
            og.create_dataset(k, data=v, **kw)
        g.create_dataset("actions", data=np.asarray(actions, dtype=np.float64))
        if states is not None:
            g.create_dataset("states", data=np.asarray(states, dtype=np.float64))
        for k, v in (("robot_states", robot_states), ("rewards", rewards), ("dones", dones)):
            if v is not None:
                g.create_dataset(k, data=np.asarray(v))
        n = len(actions)
        g.attrs["num_samples"] = n
        if init_state is not None:
            g.attrs["init_state"] = np.asarray(init_state, dtype=np.float64)
        if model_file is not None:
            g.attrs["model_file"] = model_file
        for k, v in (attrs or {}).items():
            g.attrs[k] = v
        self.total += n
        self.n += 1

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.data.attrs["num_demos"] = self.n
            self.data.attrs["total"] = self.total
        self.f.close()
        if exc_type is None:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)


def task_entry(
    info: TaskFileInfo,
    file: str,
    artifact: str | None = None,
    *,
    suite: str | None = None,
    task_index: int | None = None,
    sim_states: bool = True,
) -> dict:
    """One task of a demos artifact's index (`artifact` None = the artifact that holds the index);
    `sim_states` False marks a file without MuJoCo states (SIM_ONLY)."""
    entry = {
        "file": file,
        "artifact": artifact,
        "suite": suite or info.suite,
        "task_index": task_index,
        "language": info.language,
        "problem_name": info.problem_name,
        "bddl_file_name": info.bddl_file_name,
        "demos": list(info.demos),
        "lengths": dict(info.lengths),
        "image_size": list(info.image_size),
    }
    if not sim_states:
        entry["sim_states"] = False
    return entry


def write_demos_index(folder: Path, tasks: list[dict], parent: str | None = None) -> None:
    """Write the index.json that makes `folder` a demos artifact."""
    from savla_cli.infra.store import write_json_atomic

    write_json_atomic(Path(folder) / INDEX, {"kind": KIND, "parent": parent, "tasks": tasks})


# ------------------------------------------------------------------ reading


@dataclass
class TaskDemos:
    """One task of a demos artifact: its file and the demo keys that belong to the artifact."""

    file: Path
    suite: str | None
    task_index: int | None
    language: str
    problem_name: str
    bddl_file_name: str
    demos: list[str]
    lengths: dict[str, int] = field(default_factory=dict)
    holder: str = ""  # id of the artifact that holds the file
    entry: dict = field(default_factory=dict, repr=False)  # the raw index entry

    @property
    def frames(self) -> int:
        return sum(self.lengths.get(d, 0) for d in self.demos)

    def open(self):
        """The task file, opened read-only with h5py (a context manager)."""
        return _h5py().File(self.file, "r")


def require_sim_states(tasks: list[TaskDemos], stage: str) -> None:
    """A one-line UserError when a task's file has no MuJoCo states to replay (imported from LeRobot)."""
    for t in tasks:
        if t.entry.get("sim_states") is False:
            raise UserError(
                f"{stage}: {t.file.name} was imported from a LeRobot dataset, which records no MuJoCo "
                f"states to replay; {stage} needs demos from collect or LIBERO's HDF5 files"
            )


def load_demos(store, art) -> list[TaskDemos]:
    """The tasks of any demos artifact (import-demos, collect or subset), files resolved."""
    index_path = art.path / INDEX
    if art.kind != KIND or not index_path.is_file():
        raise UserError(f"artifact {art.id[:12]} ({art.stage}) is not a demos artifact")
    index = json.loads(index_path.read_text())
    out = []
    for t in index["tasks"]:
        holder = store.get(t["artifact"]) if t.get("artifact") else art
        out.append(
            TaskDemos(
                file=holder.path / t["file"],
                suite=t.get("suite"),
                task_index=t.get("task_index"),
                language=t["language"],
                problem_name=t.get("problem_name", ""),
                bddl_file_name=t.get("bddl_file_name", ""),
                demos=list(t["demos"]),
                lengths={k: int(v) for k, v in t.get("lengths", {}).items()},
                holder=holder.id,
                entry=dict(t, artifact=holder.id),
            )
        )
    return out
