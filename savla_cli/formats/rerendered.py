"""Reading a rerender artifact (the format `stages/rerender.py` writes and documents) next to the
demos it was made from: for cache-features' re-rendered copies, fit-canon's rendered pairs and
the probe's held-out renders.

Its HDF5 files store agentview images bottom-up like LIBERO's; `Rerendered.frames_upright` (by
copy) and `render_upright` (by swept angle, 0 included) are the ways to read them, upright. Open it in a `with` block: it keeps one h5py file per task
open until then.
"""

from __future__ import annotations

import json

import numpy as np

from savla_cli.formats import demos as D
from savla_cli.formats.orientation import upright
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact

KIND = "rerender"


class Rerendered:
    """A rerender artifact's view of these demos: one file per task, the non-zero angles that
    become copies, each copy's index in the file (copy 0 is the recording itself)."""

    def __init__(self, art: Artifact, tasks: list[D.TaskDemos], flag: str = "--rerendered", strided: bool = False):
        """strided: accept a rerender of every Nth frame only (`rerender --frame-stride`, the probe's);
        training readers leave it False and refuse one."""
        index_path = art.path / "index.json"
        index = json.loads(index_path.read_text()) if index_path.is_file() else {}
        if art.kind != KIND or index.get("kind") != KIND:
            raise UserError(
                f"{flag}: {art.stage}/{art.id[:12]} is not a rerender artifact; give the output of 'savla rerender'"
            )
        self.art = art
        self.frame_stride = int(index.get("frame_stride", 1))
        if self.frame_stride > 1 and not strided:
            raise UserError(
                f"{flag}: {art.id[:12]} renders every {self.frame_stride}th frame only (rerender --frame-stride, "
                "for savla probe); rerender without --frame-stride for training"
            )
        self.random_deg = float(index["random_deg"]) if index.get("mode") == "random" else None
        self.rotations_deg = [float(a) for a in index["rotations_deg"]]
        self.copies_deg = list(dict.fromkeys(a for a in self.rotations_deg if a != 0.0))
        self.rot_index = [None] + [self.rotations_deg.index(a) for a in self.copies_deg]  # copy -> leading axis
        if self.random_deg is not None:  # one copy, at each frame's own angle (rerender's theta_deg)
            self.copies_deg, self.rot_index = [], [None, 0]
        by_source = {e["source"]: e for e in index["tasks"]}
        self.paths = []
        for t in tasks:
            e = by_source.get(t.file.name)
            missing = [d for d in t.demos if e is None or d not in e["demos"]]
            if missing:
                raise UserError(
                    f"{flag}: {art.id[:12]} has no renders of {t.file.name} {missing[:3]}; "
                    f"rerender these demos (savla rerender --demos ...) or pass the demos it was made from"
                )
            self.paths.append(art.path / e["file"])
        if not self.copies_deg and self.random_deg is None:
            raise UserError(
                f"{flag}: {art.id[:12]} has only 0 degree renders (rotations {self.rotations_deg}); "
                f"rerender at non-zero angles"
            )
        self._files: dict[int, object] = {}

    def __enter__(self) -> Rerendered:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def file(self, ti: int):
        if ti not in self._files:
            self._files[ti] = D.open_h5(self.paths[ti], "r")
        return self._files[ti]

    def frames_upright(self, ti: int, demo: str, copy: int, index) -> np.ndarray:
        """Upright render(s) of copy `copy` (>= 1) of frame(s) `index` of `demo` of task `ti`."""
        return upright(self.file(ti)[f"data/{demo}/agentview_rgb"][self.rot_index[copy], index])

    def angle_index(self, deg: float) -> int:
        """Index of the swept angle `deg` on the leading axis (a KeyError where it was not rendered)."""
        if float(deg) not in self.rotations_deg:
            raise KeyError(deg)
        return self.rotations_deg.index(float(deg))

    def render_upright(self, ti: int, demo: str, r: int, t: int) -> np.ndarray:
        """Upright render of frame `t` of `demo` of task `ti` at the r-th swept angle (r indexes the
        leading axis, 0-degree renders included)."""
        return upright(self.file(ti)[f"data/{demo}/agentview_rgb"][r, t])

    def policy_frame(self, ti: int, demo: str) -> tuple[np.ndarray, np.ndarray]:
        """(states8 (R, T, 8), actions (R, T, 7)) of `demo` in each rotated frame."""
        g = self.file(ti)[f"data/{demo}"]
        return np.asarray(g["states8"], np.float64), np.asarray(g["actions"], np.float64)

    def c_ws(self, ti: int) -> np.ndarray:
        return np.asarray(self.file(ti).attrs["c_ws"], np.float64)

    def frame_deg(self, ti: int, demo: str) -> np.ndarray:
        """(T,) angle of each frame's single render, degrees (random_deg rerenders only)."""
        return np.asarray(self.file(int(ti))[f"data/{demo}/theta_deg"][0], np.float64)

    def tables_kwargs(self) -> dict:
        """How build_tables lays out this rerender's copies."""
        if self.random_deg is not None:
            return {"frame_deg": self.frame_deg}
        return {"copies_deg": self.copies_deg}

    def close(self):
        for f in self._files.values():
            f.close()
        self._files = {}
