"""A small writer of LeRobot datasets (formats v2.1 and v3.0), with pyarrow and PyAV, for tests:
the stand-in of a LeRobot LIBERO dataset that `import-demos` reads. Written from the layout as
LeRobot documents it (docs/facts.md, "LeRobot datasets"), independently of savla_cli/formats/lerobot.py.

Videos are H.264 in RGB at qp 0 (libx264rgb: lossless), so decoded frames equal the written ones
bit for bit and a test can compare them exactly.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import numpy as np

IMAGE, WRIST = "observation.images.image", "observation.images.wrist_image"
STATE, ACTION, JOINTS = "observation.state", "action", "observation.states.joint_state"
# openpi's LIBERO dataset (format v2.0): its own feature names, cameras as PNG images in the parquet
OPENPI = {IMAGE: "image", WRIST: "wrist_image", STATE: "state", ACTION: "actions"}


def from_libero_file(path: Path) -> list[dict]:
    """Episodes of a LIBERO-layout task file as a LeRobot LIBERO dataset holds them: frames turned
    by 180 degrees from the file's (raw render) rows, state [ee_pos, ee_ori, gripper_states]."""
    import h5py

    out = []
    with h5py.File(path, "r") as f:
        task = json.loads(f["data"].attrs["problem_info"])["language_instruction"]
        for d in sorted(f["data"], key=lambda k: int(k.split("_")[1])):
            o = f[f"data/{d}/obs"]
            out.append(
                {
                    "task": task,
                    IMAGE: o["agentview_rgb"][()][:, ::-1, ::-1],
                    WRIST: o["eye_in_hand_rgb"][()][:, ::-1, ::-1],
                    STATE: np.concatenate([o["ee_pos"][()], o["ee_ori"][()], o["gripper_states"][()]], 1),
                    ACTION: f[f"data/{d}/actions"][()],
                    JOINTS: o["joint_states"][()],
                }
            )
    return out


def write_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream("libx264rgb", rate=Fraction(fps), options={"qp": "0"})
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "rgb24"
        for f in frames:
            c.mux(s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")))
        c.mux(s.encode())


def _features(ep: dict, joints: bool, fps: int, openpi: bool = False) -> dict:
    H, W = ep[IMAGE].shape[1:3]
    video = {
        "dtype": "video",
        "shape": [H, W, 3],
        "names": ["height", "width", "rgb"],
        "info": {"video.fps": fps, "video.codec": "h264", "video.pix_fmt": "rgb24", "has_audio": False},
    }
    image = {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channel"]}
    f = {
        IMAGE: image if openpi else video,
        WRIST: image if openpi else video,
        STATE: {"dtype": "float32", "shape": [8], "names": {"motors": ["x", "y", "z", "rx", "ry", "rz", "g0", "g1"]}},
        ACTION: {"dtype": "float32", "shape": [7], "names": {"motors": ["x", "y", "z", "rx", "ry", "rz", "gripper"]}},
    }
    if joints:
        f[JOINTS] = {"dtype": "float32", "shape": [7], "names": {"motors": [f"joint_{i}" for i in range(7)]}}
    for k, dt in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        f[k] = {"dtype": dt, "shape": [1], "names": None}
    return {OPENPI.get(k, k) if openpi else k: v for k, v in f.items()}


def _png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))  # cv2 writes BGR
    assert ok
    return buf.tobytes()


def _table(eps: list[tuple[int, dict]], tasks: list[str], start: int, fps: int, joints: bool, openpi: bool = False):
    """The data parquet rows of some episodes (global frame index from `start`); with `openpi` the
    cameras are rows of PNG bytes ({bytes, path} structs, as HF datasets store an Image)."""
    import pyarrow as pa

    arrays = (STATE, ACTION, *((JOINTS,) if joints else ()))
    cols = {
        k: []
        for k in (
            *arrays,
            *((IMAGE, WRIST) if openpi else ()),
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        )
    }
    i = start
    for e, ep in eps:
        for t in range(len(ep[ACTION])):
            for k in arrays:
                cols[k].append(np.asarray(ep[k][t], np.float32).tolist())
            if openpi:
                for k in (IMAGE, WRIST):
                    cols[k].append({"bytes": _png(ep[k][t]), "path": f"frame_{i:06d}.png"})
            cols["timestamp"].append(t / fps)
            cols["frame_index"].append(t)
            cols["episode_index"].append(e)
            cols["index"].append(i)
            cols["task_index"].append(tasks.index(ep["task"]))
            i += 1
    img = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    types = {
        "timestamp": pa.float32(),
        "frame_index": pa.int64(),
        "episode_index": pa.int64(),
        "index": pa.int64(),
        "task_index": pa.int64(),
        IMAGE: img,
        WRIST: img,
    }
    return pa.table(
        {
            (OPENPI.get(k, k) if openpi else k): pa.array(v, type=types.get(k, pa.list_(pa.float32())))
            for k, v in cols.items()
        }
    )


def write_v21(root: Path, episodes: list[dict], fps: int = 20, joints: bool = True, openpi: bool = False) -> Path:
    """LeRobot v2.1: one parquet and one MP4 per camera per episode, meta as JSON lines. `openpi`:
    format v2.0 with openpi's feature names and the cameras as PNGs in the parquet, no videos."""
    import pyarrow.parquet as pq

    tasks = list(dict.fromkeys(ep["task"] for ep in episodes))
    info = {
        "codebase_version": "v2.0" if openpi else "v2.1",
        "robot_type": "panda",
        "total_episodes": len(episodes),
        "total_frames": sum(len(ep[ACTION]) for ep in episodes),
        "total_tasks": len(tasks),
        "total_videos": 0 if openpi else 2 * len(episodes),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None
        if openpi
        else "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": _features(episodes[0], joints and not openpi, fps, openpi),
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks))
    )
    (root / "meta/episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "tasks": [ep["task"]], "length": len(ep[ACTION])}) + "\n"
            for e, ep in enumerate(episodes)
        )
    )
    start = 0
    for e, ep in enumerate(episodes):
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table([(e, ep)], tasks, start, fps, joints and not openpi, openpi), path)
        start += len(ep[ACTION])
        if not openpi:
            for k in (IMAGE, WRIST):
                write_mp4(root / f"videos/chunk-000/{k}/episode_{e:06d}.mp4", ep[k], fps)
    return root


def write_v30(root: Path, episodes: list[dict], fps: int = 20, per_file: int = 3) -> Path:
    """LeRobot v3.0: `per_file` episodes per data parquet and per MP4 (file-000, file-001, ...),
    meta/episodes as parquet with each episode's rows and video span, meta/tasks.parquet."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tasks = list(dict.fromkeys(ep["task"] for ep in episodes))
    info = {
        "codebase_version": "v3.0",
        "robot_type": "panda",
        "total_episodes": len(episodes),
        "total_frames": sum(len(ep[ACTION]) for ep in episodes),
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": _features(episodes[0], False, fps),
    }
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    # pandas writes the task strings as the frame's index, named "task"
    pq.write_table(pa.table({"task_index": list(range(len(tasks))), "task": tasks}), root / "meta/tasks.parquet")
    rows = {
        k: []
        for k in (
            "episode_index",
            "tasks",
            "length",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
            "meta/episodes/chunk_index",
            "meta/episodes/file_index",
        )
    }
    for k in (IMAGE, WRIST):
        for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            rows[f"videos/{k}/{c}"] = []
    start = 0
    for n, first in enumerate(range(0, len(episodes), per_file)):
        group = list(enumerate(episodes))[first : first + per_file]
        path = root / f"data/chunk-000/file-{n:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table(group, tasks, start, fps, False), path)
        for k in (IMAGE, WRIST):
            write_mp4(root / f"videos/{k}/chunk-000/file-{n:03d}.mp4", np.concatenate([ep[k] for _, ep in group]), fps)
        t0 = 0
        for e, ep in group:
            T = len(ep[ACTION])
            for k, v in (
                ("episode_index", e),
                ("tasks", [ep["task"]]),
                ("length", T),
                ("data/chunk_index", 0),
                ("data/file_index", n),
                ("dataset_from_index", start),
                ("dataset_to_index", start + T),
                ("meta/episodes/chunk_index", 0),
                ("meta/episodes/file_index", 0),
            ):
                rows[k].append(v)
            for k in (IMAGE, WRIST):
                for c, v in (
                    ("chunk_index", 0),
                    ("file_index", n),
                    ("from_timestamp", t0 / fps),
                    ("to_timestamp", (t0 + T) / fps),
                ):
                    rows[f"videos/{k}/{c}"].append(v)
            t0 += T
            start += T
    pq.write_table(pa.table(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    return root
