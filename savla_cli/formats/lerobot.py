"""Reader of LeRobot datasets of LIBERO demonstrations (formats v2.0, v2.1 and v3.0), for
`import-demos`, which converts them into LIBERO's HDF5 layout (savla_cli/formats/demos.py).

    v2.x  meta/info.json, meta/episodes.jsonl, meta/tasks.jsonl,
          data/chunk-000/episode_000000.parquet (one episode a file),
          videos/chunk-000/<video_key>/episode_000000.mp4
    v3.0  meta/info.json, meta/episodes/chunk-000/file-000.parquet, meta/tasks.parquet,
          data/chunk-000/file-000.parquet (many episodes a file),
          videos/<video_key>/chunk-000/file-000.mp4 (many episodes a file; each episode's span is
          videos/<key>/from_timestamp .. to_timestamp in meta/episodes)

The paths come from info.json's `data_path` / `video_path` templates. Cameras are `video` features
(or `image` features, PNG bytes in the parquet); the 8-D state is [eef pos, eef axis-angle,
2 gripper joints] and the 7-D action LIBERO's own command (docs/facts.md, "LeRobot LIBERO
datasets"). Frames come out as stored; `orientation.lerobot_to_bottom_up` orients them. Every problem
with the folder is a one-line UserError naming the file. This module writes nothing.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from savla_cli.infra.errors import UserError

INFO = "meta/info.json"
VERSIONS = ("v2.0", "v2.1", "v3.0")
# Feature names of the public LIBERO datasets (docs/facts.md, "LeRobot LIBERO datasets"), tried in order.
IMAGE_KEYS = ("observation.images.image", "image")
WRIST_KEYS = ("observation.images.image2", "observation.images.wrist_image", "wrist_image")
STATE_KEYS = ("observation.state", "state")
ACTION_KEYS = ("action", "actions")
JOINT_KEYS = ("observation.states.joint_state",)  # optional: LIBERO's 7 arm joint positions
STATE_DIM, ACTION_DIM, JOINT_DIM = 8, 7, 7


def is_lerobot_dataset(path: Path | str) -> bool:
    """A folder with meta/info.json: how `import-demos` tells a LeRobot dataset from HDF5 files."""
    return Path(path).is_dir() and (Path(path) / INFO).is_file()


@dataclass(frozen=True)
class Keys:
    """The dataset features read: cameras, state, action (flags --image-key ...), joints if any."""

    image: str
    wrist: str
    state: str
    action: str
    joints: str | None = None


@dataclass(frozen=True)
class Episode:
    index: int
    length: int
    task: str
    data_file: Path
    videos: dict = field(default_factory=dict)  # video key -> (file, from_s, to_s); to_s None = to the end


@dataclass
class Dataset:
    root: Path
    version: str
    fps: float
    features: dict
    keys: Keys
    episodes: list[Episode]

    def files(self) -> list[Path]:
        """Every file the import reads (its content identifies the import)."""
        out = {self.root / INFO}
        meta = self.root / "meta"
        out |= {p for p in meta.rglob("*") if p.is_file()}
        for e in self.episodes:
            out.add(e.data_file)
            out |= {v[0] for v in e.videos.values()}
        return sorted(out)


# ------------------------------------------------------------------ meta


def _bad(path: Path, what: str) -> UserError:
    return UserError(f"{path}: {what}")


def _json(path: Path) -> dict:
    if not path.is_file():
        raise _bad(path, "missing (not a complete LeRobot dataset)")
    try:
        v = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise _bad(path, f"is not JSON ({e})") from None
    if not isinstance(v, dict):
        raise _bad(path, "is not a JSON object")
    return v


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise _bad(path, "missing (a LeRobot v2 dataset lists its episodes and tasks there)")
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except ValueError as e:
                raise _bad(path, f"line {i} is not JSON ({e})") from None
    return rows


def _parquet(path: Path, columns: list[str] | None = None):
    import pyarrow.parquet as pq

    if not path.is_file():
        raise _bad(path, "missing (not a complete LeRobot dataset)")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as e:  # pyarrow raises its own error types for unreadable files and absent columns
        raise _bad(
            path,
            f"cannot be read as parquet{' with columns ' + ', '.join(columns) if columns else ''} "
            f"({str(e).splitlines()[0]})",
        ) from None


def _pick(features: dict, given: str | None, candidates: tuple, flag: str, what: str, kinds: tuple, info: Path) -> str:
    if given is not None:
        if given not in features:
            raise UserError(f"{flag}: '{given}' is no feature of {info} (it has {', '.join(sorted(features))})")
        found = given
    else:
        hits = [k for k in candidates if k in features]
        if not hits:
            have = sorted(k for k, f in features.items() if f.get("dtype") in kinds) or sorted(features)
            raise UserError(
                f"{info}: no {what} feature among {', '.join(candidates)}; name it with {flag} "
                f"(features: {', '.join(have)})"
            )
        found = hits[0]
    if features[found].get("dtype") not in kinds:
        raise UserError(
            f"{flag}: feature '{found}' of {info} has dtype {features[found].get('dtype')}, "
            f"expected {' or '.join(kinds)}"
        )
    return found


def _width(features: dict, key: str, dim: int, flag: str, what: str, info: Path) -> None:
    shape = list(features[key].get("shape") or [])
    if shape != [dim]:
        raise UserError(f"{flag}: feature '{key}' of {info} has shape {shape}, expected [{dim}] ({what})")


def open_dataset(
    root: Path | str,
    *,
    image_key: str | None = None,
    wrist_key: str | None = None,
    state_key: str | None = None,
    action_key: str | None = None,
) -> Dataset:
    """Read and check a dataset's meta data: version, features, episodes, tasks, and that every
    data and video file they name is there (frames are read by `read_episode`)."""
    root = Path(root)
    info_path = root / INFO
    info = _json(info_path)
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise _bad(info_path, f"codebase_version {version!r} is not one savla reads ({', '.join(VERSIONS)})")
    fps = info.get("fps")
    if not isinstance(fps, (int, float)) or not fps > 0:
        raise _bad(info_path, f"fps {fps!r} is not a positive number")
    features = info.get("features")
    if not isinstance(features, dict) or not all(isinstance(f, dict) for f in features.values()):
        raise _bad(info_path, "has no 'features' object")
    for k in ("data_path",) + (("video_path",) if any(f.get("dtype") == "video" for f in features.values()) else ()):
        if not isinstance(info.get(k), str):
            raise _bad(info_path, f"has no '{k}' template")
    cams = ("video", "image")
    keys = Keys(
        image=_pick(features, image_key, IMAGE_KEYS, "--image-key", "third-person camera", cams, info_path),
        wrist=_pick(features, wrist_key, WRIST_KEYS, "--wrist-key", "wrist camera", cams, info_path),
        state=_pick(features, state_key, STATE_KEYS, "--state-key", "state", ("float32", "float64"), info_path),
        action=_pick(features, action_key, ACTION_KEYS, "--action-key", "action", ("float32", "float64"), info_path),
        joints=next((k for k in JOINT_KEYS if list(features.get(k, {}).get("shape") or []) == [JOINT_DIM]), None),
    )
    if keys.image == keys.wrist:
        raise UserError(f"--wrist-key: '{keys.wrist}' is also the third-person camera; name two cameras")
    _width(features, keys.state, STATE_DIM, "--state-key", "eef pos, eef axis-angle, 2 gripper joints", info_path)
    _width(features, keys.action, ACTION_DIM, "--action-key", "LIBERO's 7-D command", info_path)
    videos = [k for k in (keys.image, keys.wrist) if features[k]["dtype"] == "video"]
    episodes = (_episodes_v2 if version.startswith("v2") else _episodes_v3)(root, info, videos)
    if not episodes:
        raise _bad(root / "meta", "lists no episodes")
    for e in episodes:
        if not e.data_file.is_file():
            raise _bad(e.data_file, f"missing (the data of episode {e.index})")
        for k, (f, _, _) in e.videos.items():
            if not f.is_file():
                raise _bad(f, f"missing (the {k} video of episode {e.index})")
    return Dataset(root=root, version=version, fps=float(fps), features=features, keys=keys, episodes=episodes)


def _task_of(raw, where: Path, index: int) -> str:
    tasks = list(raw) if isinstance(raw, (list, tuple)) else [raw] if isinstance(raw, str) else []
    if len(tasks) != 1 or not isinstance(tasks[0], str) or not tasks[0].strip():
        raise _bad(where, f"episode {index} has tasks {tasks!r}; a LIBERO demo has exactly one instruction")
    return tasks[0]


def _int(v, where: Path, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
        raise _bad(where, f"{what} is {v!r}, expected a non-negative integer")
    return int(v)


MAX_PATH_CHARS = 1024  # a formatted template longer than this is no dataset file name


def _path(root: Path, info: dict, template: str, **fields) -> Path:
    """A file of the dataset from one of info.json's path templates; it must stay inside the
    dataset's folder (no '..', no absolute path, no link out of it): security class 3."""
    text = info[template]
    if not isinstance(text, str) or len(text) > MAX_PATH_CHARS:
        raise _bad(root / INFO, f"{template} is not a path template (a string of at most {MAX_PATH_CHARS} characters)")
    try:
        rel = text.format(**fields)
    except (KeyError, IndexError, ValueError, AttributeError, OverflowError, MemoryError) as e:
        raise _bad(root / INFO, f"{template} {text!r} uses a field other than {', '.join(fields)} ({e})") from None
    if len(rel) > MAX_PATH_CHARS or rel.startswith(("/", "\\")) or ".." in rel.replace("\\", "/").split("/"):
        raise _bad(root / INFO, f"{template} {text!r} gives {rel[:80]!r}, a path outside the dataset's folder")
    path = root / rel
    base = os.path.realpath(root)
    if os.path.commonpath([base, os.path.realpath(path)]) != base:  # a link that leaves the folder
        raise _bad(root / INFO, f"{template} {text!r} gives {rel!r}, which leads outside the dataset's folder")
    return path


def _episodes_v2(root: Path, info: dict, videos: list[str]) -> list[Episode]:
    path = root / "meta" / "episodes.jsonl"
    _jsonl(root / "meta" / "tasks.jsonl")  # part of the layout; each episode row names its task itself
    chunks = int(info.get("chunks_size") or 1000)
    out = []
    for row in _jsonl(path):
        i = _int(row.get("episode_index"), path, "episode_index")
        n = _int(row.get("length"), path, f"episode {i}'s length")
        chunk = i // chunks
        vids = {
            k: (_path(root, info, "video_path", episode_chunk=chunk, video_key=k, episode_index=i), 0.0, None)
            for k in videos
        }
        out.append(
            Episode(
                index=i,
                length=n,
                task=_task_of(row.get("tasks"), path, i),
                data_file=_path(root, info, "data_path", episode_chunk=chunk, episode_index=i),
                videos=vids,
            )
        )
    return sorted(out, key=lambda e: e.index)


def _episodes_v3(root: Path, info: dict, videos: list[str]) -> list[Episode]:
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise _bad(
            root / "meta" / "episodes", "has no chunk-*/file-*.parquet (a LeRobot v3 dataset lists its episodes there)"
        )
    _parquet(root / "meta" / "tasks.parquet")  # part of the layout; each episode row names its task itself
    cols = ["episode_index", "length", "tasks", "data/chunk_index", "data/file_index"]
    for k in videos:
        cols += [f"videos/{k}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    out = []
    for f in files:
        for row in _parquet(f, cols).to_pylist():
            i = _int(row["episode_index"], f, "episode_index")
            vids = {}
            for k in videos:
                c, n = (
                    _int(row[f"videos/{k}/{x}"], f, f"episode {i}'s videos/{k}/{x}")
                    for x in ("chunk_index", "file_index")
                )
                t0, t1 = row[f"videos/{k}/from_timestamp"], row[f"videos/{k}/to_timestamp"]
                if not (isinstance(t0, (int, float)) and isinstance(t1, (int, float)) and 0 <= t0 < t1):
                    raise _bad(f, f"episode {i}'s videos/{k} spans {t0!r} .. {t1!r} s, not an interval")
                vids[k] = (
                    _path(root, info, "video_path", video_key=k, chunk_index=c, file_index=n),
                    float(t0),
                    float(t1),
                )
            dc, df = (_int(row[f"data/{x}"], f, f"episode {i}'s data/{x}") for x in ("chunk_index", "file_index"))
            out.append(
                Episode(
                    index=i,
                    length=_int(row["length"], f, f"episode {i}'s length"),
                    task=_task_of(row["tasks"], f, i),
                    data_file=_path(root, info, "data_path", chunk_index=dc, file_index=df),
                    videos=vids,
                )
            )
    return sorted(out, key=lambda e: e.index)


# ------------------------------------------------------------------ frames


def _matrix(table, key: str, dim: int, where: Path) -> np.ndarray:
    col = table.column(key).combine_chunks()
    flat = np.asarray(col.flatten(), dtype=np.float64) if hasattr(col, "flatten") else np.zeros(0)
    if flat.size != len(col) * dim:
        raise _bad(where, f"column '{key}' does not hold {dim} numbers a row")
    m = flat.reshape(len(col), dim)
    if not np.isfinite(m).all():
        raise _bad(where, f"column '{key}' has NaN or inf values")
    return m


def _images(table, key: str, where: Path) -> np.ndarray:
    """An `image` feature: PNG/JPEG bytes per row (a struct {bytes, path}) -> (T, H, W, 3) RGB."""
    import cv2

    out = []
    for i, v in enumerate(table.column(key).to_pylist()):
        data = v.get("bytes") if isinstance(v, dict) else None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
        if img is None:
            raise _bad(where, f"row {i} of '{key}' holds no decodable image bytes")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return np.stack(out)


class EpisodeReader:
    """Reads episodes one by one, keeping the last data file's table (v3 files hold many episodes)."""

    def __init__(self, ds: Dataset):
        self.ds = ds
        self._file: Path | None = None
        self._table = None

    def _rows(self, e: Episode):
        import pyarrow.compute as pc

        ds, k = self.ds, self.ds.keys
        if self._file != e.data_file:
            cols = [k.state, k.action, "episode_index", "frame_index"]
            cols += [c for c in (k.joints,) if c]
            cols += [c for c in (k.image, k.wrist) if ds.features[c]["dtype"] == "image"]
            self._table, self._file = _parquet(e.data_file, cols), e.data_file
        t = self._table
        if ds.version.startswith("v3"):
            t = t.filter(pc.equal(t.column("episode_index"), e.index))
        t = t.sort_by("frame_index")
        if t.num_rows != e.length:
            raise _bad(e.data_file, f"holds {t.num_rows} frames of episode {e.index}, its meta says {e.length}")
        if t.column("frame_index").to_pylist() != list(range(e.length)):
            raise _bad(e.data_file, f"episode {e.index}'s frame_index is not 0..{e.length - 1}")
        return t

    def _camera(self, e: Episode, key: str, rows) -> np.ndarray:
        if self.ds.features[key]["dtype"] == "image":
            return _images(rows, key, e.data_file)
        from savla_cli.formats.video import read_video

        path, t0, t1 = e.videos[key]
        half = 0.5 / self.ds.fps  # a frame belongs to the span its timestamp falls in, to half a frame
        frames, _ = read_video(path, t0 - half if t0 else None, None if t1 is None else t1 - half)
        if len(frames) != e.length:
            raise _bad(path, f"holds {len(frames)} frames of episode {e.index} ({key}), its data {e.length}")
        return frames

    def read(self, e: Episode) -> dict[str, np.ndarray]:
        """{image, wrist (T, H, W, 3) uint8 as stored; state (T, 8), action (T, 7), joints (T, 7) or
        absent; float64}."""
        k = self.ds.keys
        rows = self._rows(e)
        out = {
            "image": self._camera(e, k.image, rows),
            "wrist": self._camera(e, k.wrist, rows),
            "state": _matrix(rows, k.state, STATE_DIM, e.data_file),
            "action": _matrix(rows, k.action, ACTION_DIM, e.data_file),
        }
        if k.joints:
            out["joints"] = _matrix(rows, k.joints, JOINT_DIM, e.data_file)
        return out


def libero_obs(arrays: dict[str, np.ndarray], orientation: str) -> dict[str, np.ndarray]:
    """An episode's `read` arrays as LIBERO's obs datasets (images bottom-up, as its files store them)."""
    from savla_cli.formats.orientation import lerobot_to_bottom_up

    s = arrays["state"]
    obs = {
        "agentview_rgb": np.ascontiguousarray(lerobot_to_bottom_up(arrays["image"], orientation)),
        "eye_in_hand_rgb": np.ascontiguousarray(lerobot_to_bottom_up(arrays["wrist"], orientation)),
        "ee_pos": s[:, :3],
        "ee_ori": s[:, 3:6],
        "ee_states": s[:, :6],
        "gripper_states": s[:, 6:8],
    }
    if "joints" in arrays:
        obs["joint_states"] = arrays["joints"]
    return obs
