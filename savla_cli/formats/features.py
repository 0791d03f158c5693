"""The features artifact: frozen-backbone tokens per frame plus everything `fit-head` needs, in HDF5.

Files of a features artifact (written by `cache-features`):

    features.h5                       everything but the per-frame tokens (small, read into memory)
    tokens/part-00000.h5, ...         per-frame tokens, `rows_per_part` rows per file

features.h5 (N rows; S recorded steps; E episodes; T tasks; N_c = n_frame + n_task tokens of D0):

    attrs   format="savla-features", format_version, backbone (name), backbone_options (JSON: the
            get_backbone kwargs that rebuild it), backbone_params (JSON), dim (D0), token_dtype,
            n_rows, rows_per_part, n_parts, augment (JSON), demos (artifact id), canon (id or ""),
            recipe ("paper": the frames as given; "consistent": re-rendered views through eval's
            front end), consistent_angle ("estimated" | "true" | ""), rerendered (rerender artifact
            id or ""), rerendered_deg (JSON: the rerender's non-zero angles, copy k = k-th of them),
            rerendered_random_deg (D > 0: a random-angle rerender, ONE copy per step at that
            frame's own angle from U(-D, D), rows/theta; 0 otherwise)
    layout/kinds (N_c,) int8           0 third-person patch, 1 wrist, 2 language (backbones.base)
    layout/patch_centers (N_3p, 2)     (u, v) of third-person patch centres in input-image pixels
    layout/patch_size (2,)             attrs image_size (H, W), n_frame
    tasks/language (T,) str            instruction per task; tasks/file, tasks/suite (T,) str
    tasks/tokens (T, n_task, D0) f32   per-instruction tokens (MiniLM for `default`; empty for eagle)
    tasks/mask (T, n_task) bool
    tasks/c_ws (T, 3) f64              workspace rotation centre used for the typed state
    tasks/camera (T,) str              JSON of the canonical third-person PlaneCamera ("" if unknown)
    episodes/task, start, length (E,)  start = index of the episode's first step in steps/
    episodes/demo (E,) str             demo key in the task's LIBERO file
    steps/state_raw (S, 8) f64         the recorded demo: [eef pos, eef axis-angle, gripper (2)]
    steps/action_raw (S, 7) f64        [dpos, daxis-angle, gripper]; steps/episode, steps/t (S,)
    rows/step (N,) i64                 the recorded step a row shows
    rows/copy (N,) i16                 0 = the recording, k >= 1 = k-th augmented copy (warped, or
                                       re-rendered at rerendered_deg[k-1])
    rows/theta (N,) f64                scene rotation of the row vs the recording (radians, CCW
                                       about +z through c_ws); its state and actions are the step's
                                       rotated by R_z(theta) (0 for the recording; re-rendered rows
                                       keep rerender's own rotated state `states8`)
    rows/theta_hat (N,) f32            angle the front end warped the image back with: the
                                       canonicalizer's estimate, or theta for consistent_angle
                                       "true" (NaN: no front end)
    rows/state_raw (N, 8), rows/action_raw (N, 7)          rotated raw state / action of the row
    rows/state_vec (N, 4, 3), rows/state_sca (N, 2)        typed (geometry.typed_state), f32
    rows/action_vec (N, 2, 3), rows/action_sca (N, 1)      typed (geometry.typed_action), f32
    stats/<key>/{mean, std, min, max, q01, q99}  over rows, per dimension, for state_raw,
                                       action_raw, state_sca, action_sca; stats/state_vec_rms (4,),
                                       stats/action_vec_rms (2,): RMS component of each vector channel
tokens/part-K.h5: `tokens` (n, n_frame, D0) float16 (or float32), `mask` (n, n_frame) bool,
one chunk per row (gzip 1 + shuffle), rows K*rows_per_part ... in order.

Read it with `FeatureReader`. This module knows nothing of backbones, stages or the store.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from savla_cli.backbones.base import TokenLayout  # the stored layout is the backbone's, read back

FORMAT = "savla-features"
FORMAT_VERSION = 1
MAIN = "features.h5"
PARTS = "tokens"
KIND = "features"
_STAT_KEYS = ("state_raw", "action_raw", "state_sca", "action_sca")


def _h5py():
    import h5py

    return h5py


def part_name(k: int) -> str:
    return f"{PARTS}/part-{k:05d}.h5"


# ------------------------------------------------------------------ writing


def write_part(
    folder: Path, k: int, tokens: np.ndarray, mask: np.ndarray, theta_hat: np.ndarray, dtype: str = "float16"
) -> None:
    """Write token part k whole, under a temporary name first (a part file exists only complete)."""
    folder = Path(folder)
    path = folder / part_name(k)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with _h5py().File(tmp, "w") as f:
        n, nf, d = tokens.shape
        f.create_dataset(
            "tokens", data=tokens.astype(dtype), chunks=(1, nf, d), compression="gzip", compression_opts=1, shuffle=True
        )
        f.create_dataset("mask", data=mask.astype(bool), chunks=(min(n, 1024), nf))
        f.create_dataset("theta_hat", data=np.asarray(theta_hat, np.float32))
    os.replace(tmp, path)


def done_parts(folder: Path) -> set[int]:
    d = Path(folder) / PARTS
    return {int(p.stem.split("-")[1]) for p in d.glob("part-*.h5")} if d.is_dir() else set()


def row_stats(rows: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """Normalization statistics over rows (see the module docstring)."""
    out = {}
    for k in _STAT_KEYS:
        x = np.asarray(rows[k], np.float64).reshape(len(rows[k]), -1)
        out[k] = {
            "mean": x.mean(0),
            "std": x.std(0),
            "min": x.min(0),
            "max": x.max(0),
            "q01": np.quantile(x, 0.01, axis=0),
            "q99": np.quantile(x, 0.99, axis=0),
        }
    for k in ("state_vec", "action_vec"):
        v = np.asarray(rows[k], np.float64)  # (N, C, 3)
        out[f"{k}_rms"] = np.sqrt((v**2).mean(axis=(0, 2)))
    return out


def write_main(folder: Path, *, attrs: dict, layout, tasks: dict, episodes: dict, steps: dict, rows: dict) -> None:
    """Write features.h5 (after all parts exist: it gathers rows/theta_hat from them)."""
    h5py = _h5py()
    folder = Path(folder)
    n_parts = attrs["n_parts"]
    theta_hat = []
    for k in range(n_parts):
        with h5py.File(folder / part_name(k), "r") as part:
            theta_hat.append(part["theta_hat"][()])
    theta_hat = np.concatenate(theta_hat)
    rows = dict(rows, theta_hat=theta_hat)
    path = folder / MAIN
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    s = h5py.string_dtype()
    with h5py.File(tmp, "w") as f:
        for k, v in dict(attrs, format=FORMAT, format_version=FORMAT_VERSION).items():
            f.attrs[k] = json.dumps(v) if isinstance(v, (dict, list)) else v
        g = f.create_group("layout")
        g["kinds"] = layout.kinds.astype(np.int8)
        g["patch_centers"] = layout.patch_centers.astype(np.float64)
        g["patch_size"] = np.asarray(layout.patch_size, np.float64)
        g.attrs["image_size"] = list(layout.image_size)
        g.attrs["n_frame"] = layout.n_frame
        for name, group in (("tasks", tasks), ("episodes", episodes), ("steps", steps), ("rows", rows)):
            g = f.create_group(name)
            for k, v in group.items():
                if isinstance(v, list) and (not v or isinstance(v[0], str)):
                    g.create_dataset(k, data=np.array(v, dtype=object), dtype=s)
                else:
                    g[k] = np.asarray(v)
        g = f.create_group("stats")
        for k, v in row_stats(rows).items():
            if isinstance(v, dict):
                for sk, sv in v.items():
                    g[f"{k}/{sk}"] = sv
            else:
                g[k] = v
    os.replace(tmp, path)


# ------------------------------------------------------------------ reading


class FeatureReader:
    """Random-batch access to a features artifact, for `fit-head`.

        r = FeatureReader(artifact.path)            # or the folder / features.h5 path
        b = r.batch(r.sample(16, rng), horizon=16)  # dict of numpy arrays, see `batch`
        len(r), r.layout, r.dim, r.language, r.c_ws, r.camera(task), r.stats

    Everything but the tokens is read into memory at open (a few hundred bytes per frame);
    tokens are read per row from the part files (one compressed chunk each), or all at once
    with `preload=True`. Files are opened lazily per process, so a reader may be handed to
    DataLoader workers (fork or spawn).
    """

    def __init__(self, path, *, preload: bool = False):
        path = Path(path)
        self.folder = path.parent if path.is_file() else path
        h5py = _h5py()
        with h5py.File(self.folder / MAIN, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise ValueError(f"{self.folder / MAIN} is not a savla features file")
            self.attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            g = f["layout"]
            self.layout = TokenLayout(
                kinds=g["kinds"][()],
                patch_centers=g["patch_centers"][()],
                patch_size=g["patch_size"][()],
                image_size=tuple(int(x) for x in g.attrs["image_size"]),
                n_frame=int(g.attrs["n_frame"]),
            )
            self.tasks = {k: _read(v) for k, v in f["tasks"].items()}
            self.episodes = {k: _read(v) for k, v in f["episodes"].items()}
            self.steps = {k: v[()] for k, v in f["steps"].items()}
            self.rows = {k: v[()] for k, v in f["rows"].items()}
            self.stats = _read_group(f["stats"])
        self.dim = int(self.attrs["dim"])
        self.rows_per_part = int(self.attrs["rows_per_part"])
        self.n_parts = int(self.attrs["n_parts"])
        self.backbone = str(self.attrs["backbone"])
        self.backbone_options = json.loads(self.attrs["backbone_options"])
        self.language: list[str] = list(self.tasks["language"])
        self.c_ws: np.ndarray = self.tasks["c_ws"]  # (T, 3)
        step = self.rows["step"]
        self.row_task = self.episodes["task"][self.steps["episode"][step]]  # (N,)
        ep = self.steps["episode"][step]
        self._ep_end = (self.episodes["start"] + self.episodes["length"])[ep]  # (N,) exclusive step end
        self._files: dict[int, object] = {}
        self._pid = None
        self._tokens = self._mask = None
        if preload:
            self._tokens, self._mask = self._read_all()

    def __len__(self) -> int:
        return len(self.rows["step"])

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_files"], d["_pid"] = {}, None  # h5py handles do not cross processes
        return d

    def camera(self, task: int):
        """The task's canonical third-person PlaneCamera, or None if cache-features had none."""
        s = self.tasks["camera"][task]
        if not s:
            return None
        from savla_cli.canon.homography import PlaneCamera

        return PlaneCamera.from_dict(json.loads(s))

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Row indices drawn uniformly with replacement."""
        return rng.integers(0, len(self), size=batch_size)

    def _part(self, k: int):
        if self._pid != os.getpid():
            self._files, self._pid = {}, os.getpid()
        if k not in self._files:
            self._files[k] = _h5py().File(self.folder / part_name(k), "r")
        return self._files[k]

    def _read_all(self):
        toks, masks = [], []
        for k in range(self.n_parts):
            f = self._part(k)
            toks.append(f["tokens"][()])
            masks.append(f["mask"][()])
        return np.concatenate(toks), np.concatenate(masks)

    def frame_tokens(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame tokens (B, n_frame, D0) in the stored dtype and mask (B, n_frame)."""
        rows = np.asarray(rows, np.int64)
        if self._tokens is not None:
            return self._tokens[rows], self._mask[rows]
        nf = self.layout.n_frame
        out = None
        mask = np.empty((len(rows), nf), bool)
        for i, r in enumerate(rows):
            f = self._part(int(r) // self.rows_per_part)
            j = int(r) % self.rows_per_part
            t = f["tokens"][j]
            if out is None:
                out = np.empty((len(rows),) + t.shape, t.dtype)
            out[i] = t
            mask[i] = f["mask"][j]
        return out, mask

    def batch(self, rows, horizon: int = 16) -> dict[str, np.ndarray]:
        """Everything a head needs for the given rows (B = len(rows)):

        C0 (B, N_c, D0) float32 and C0_mask (B, N_c) bool: [frame tokens | the task's tokens];
        task (B,), theta (B,), theta_hat (B,) (NaN without a canonicalizer), c_ws (B, 3);
        state_raw (B, 8), state_vec (B, 4, 3), state_sca (B, 2): the row's (rotated) state;
        action_raw (B, H, 7), action_vec (B, H, 2, 3), action_sca (B, H, 1): the next H actions
        of the episode from this step, rotated by R_z(theta) like the row; past the episode end
        the last action is repeated and action_mask (B, H) is False.
        """
        from savla_cli.geometry.rotations import rz
        from savla_cli.geometry.state_action import rotate_raw_action, typed_action

        rows = np.asarray(rows, np.int64)
        tok, fmask = self.frame_tokens(rows)
        task = self.row_task[rows]
        tt, tm = self.tasks["tokens"][task], self.tasks["mask"][task]  # (B, n_task, D0), (B, n_task)
        C0 = np.concatenate([tok.astype(np.float32), tt.astype(np.float32)], 1)
        step = self.rows["step"][rows]
        idx = step[:, None] + np.arange(horizon)[None]  # (B, H)
        last = self._ep_end[rows][:, None] - 1
        amask = idx <= last
        a = self.steps["action_raw"][np.minimum(idx, last)]  # (B, H, 7)
        theta = self.rows["theta"][rows]
        rot = theta != 0
        a[rot] = rotate_raw_action(a[rot], rz(theta[rot])[:, None])
        a_vec, a_sca = typed_action(a)
        return {
            "C0": C0,
            "C0_mask": np.concatenate([fmask, tm], 1),
            "task": task,
            "theta": theta,
            "theta_hat": self.rows["theta_hat"][rows],
            "c_ws": self.c_ws[task],
            "state_raw": self.rows["state_raw"][rows],
            "state_vec": self.rows["state_vec"][rows],
            "state_sca": self.rows["state_sca"][rows],
            "action_raw": a,
            "action_vec": a_vec.astype(np.float32),
            "action_sca": a_sca.astype(np.float32),
            "action_mask": amask,
        }

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}


def _read(ds):
    v = ds[()]
    if v.dtype == object:
        return [x.decode() if isinstance(x, bytes) else str(x) for x in v]
    return v


def _read_group(g) -> dict:
    h5py = _h5py()
    return {k: (_read_group(v) if isinstance(v, h5py.Group) else v[()]) for k, v in g.items()}
