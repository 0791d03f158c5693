"""`import-demos` of LeRobot datasets (v2.0 with images in the parquet, v2.1, v3.0): written here
from official-layout demo files with pyarrow and PyAV (lossless video), imported, and compared
with the originals frame for frame; bad datasets give one-line errors and leave nothing behind."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

import lerobot_kit as K
from conftest import make_official_file, ok_cli
from savla_cli.formats import demos as D
from savla_cli.formats.orientation import lerobot_to_bottom_up, upright
from savla_cli.infra.errors import UserError
from stages import import_demos

SOUP = "pick up the alphabet soup and place it in the basket"
KETCHUP = "pick up the ketchup and place it in the basket"


def test_lerobot_frames_are_rotated_180_degrees_and_turned_back_in_one_place():
    x = np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(2, 3, 4, 3)  # bottom-up rows, as LIBERO stores them
    lerobot = x[:, ::-1, ::-1]  # the public LeRobot LIBERO datasets: the raw render turned by 180 degrees
    assert np.array_equal(lerobot_to_bottom_up(lerobot), x)
    # so a LeRobot frame is the upright image mirrored left-right, not the upright image itself
    assert np.array_equal(upright(lerobot_to_bottom_up(lerobot)), lerobot[:, :, ::-1])
    assert np.array_equal(lerobot_to_bottom_up(x, "bottom-up"), x)
    assert np.array_equal(lerobot_to_bottom_up(upright(x), "upright"), x)
    with pytest.raises(UserError, match="--orientation: unknown 'flipped'"):
        lerobot_to_bottom_up(x, "flipped")


def _episodes(files, interleave=False):
    per_file = [K.from_libero_file(f) for f in files]
    if not interleave:
        return [e for eps in per_file for e in eps]
    out = []
    for i in range(max(map(len, per_file))):
        out += [eps[i] for eps in per_file if i < len(eps)]
    return out


WRITERS = {
    "v2.1": lambda root, eps: K.write_v21(root, eps),
    "v3.0": lambda root, eps: K.write_v30(root, eps, per_file=3),
    "v2.0-openpi": lambda root, eps: K.write_v21(root, eps, openpi=True),
}


@pytest.mark.parametrize("layout", list(WRITERS))
def test_import_lerobot_dataset_equals_the_original_demos(store, official_files, tmp_path, layout):
    root = WRITERS[layout](tmp_path / "libero_lerobot", _episodes(official_files, interleave=layout == "v3.0"))
    art = import_demos.run(store, [root])
    m = art.metrics
    assert (m["tasks"], m["demos"], m["format"]) == (2, 14, f"lerobot {layout.split('-')[0]}")
    tasks = D.load_demos(store, art)
    assert [t.language for t in tasks] == [SOUP, KETCHUP]
    from savla_cli.sim.env import task_info

    for t, original in zip(tasks, official_files):
        # matched to its LIBERO task by instruction, named as LIBERO names the task's file
        assert t.suite == "libero_object" and task_info("libero_object", t.task_index).language == t.language
        assert t.file.name == f"{task_info('libero_object', t.task_index).name}_demo.hdf5"
        assert t.entry["sim_states"] is False
        D.validate_demo_file(t.file, sim_states=False)
        with t.open() as got, h5py.File(original, "r") as want:
            assert t.demos == sorted(want["data"], key=D.demo_sort_key)
            for d in t.demos:
                g, w = got[f"data/{d}"], want[f"data/{d}"]
                for cam in ("agentview_rgb", "eye_in_hand_rgb"):  # lossless video: equal bit for bit
                    assert np.array_equal(g[f"obs/{cam}"][()], w[f"obs/{cam}"][()]), (d, cam)
                f32 = lambda a: a.astype(np.float32).astype(np.float64)  # LeRobot stores float32
                for k in ("ee_pos", "ee_ori", "gripper_states"):
                    assert np.array_equal(g[f"obs/{k}"][()], f32(w[f"obs/{k}"][()])), (d, k)
                assert np.array_equal(
                    g["obs/ee_states"][()], f32(np.concatenate([w["obs/ee_pos"], w["obs/ee_ori"]], 1))
                )
                assert np.array_equal(g["actions"][()], f32(w["actions"][()]))
                assert ("obs/joint_states" in g) == (layout == "v2.1")  # only that dataset has joint positions
                if layout == "v2.1":
                    assert np.array_equal(g["obs/joint_states"][()], f32(w["obs/joint_states"][()]))
                assert "states" not in g  # LeRobot records no MuJoCo state
    # what the stages after it read: upright frames, through the one reader
    with tasks[0].open() as f, h5py.File(official_files[0], "r") as w:
        assert np.array_equal(D.frames_upright(f, "demo_1", 2), w["data/demo_1/obs/agentview_rgb"][2][::-1])
    again = import_demos.run(store, [root])
    assert again.cached and again.id == art.id and store.verify(art) == []


def test_downstream_stages_read_an_imported_lerobot_dataset(store, official_files, tmp_path, capsys):
    from stages import cache_features, rerender
    from test_features import KW

    root = K.write_v30(tmp_path / "ds", _episodes(official_files[:1]), per_file=2)
    dd = ["--data-dir", str(store.root)]
    out = ok_cli(["import-demos", str(root), "--name", "lr", *dd], capsys)
    assert "imported 1 task file(s), 4 demos, 26 frames from a LeRobot v3.0 dataset" in out
    art = store.resolve("lr")
    feats = cache_features.run(store, art, **KW)
    assert feats.metrics["frames"] == 26
    with pytest.raises(UserError, match=r"^rerender: .* was imported from a LeRobot dataset, which records no MuJoCo"):
        rerender.run(store, art, rotations=[0.0])


def test_suite_keeps_its_tasks_and_other_instructions_import_without_a_scene(store, official_files, tmp_path):
    eps = _episodes(official_files[:1])
    eps[1] = dict(eps[1], task="wave at the camera")  # no LIBERO task
    root = K.write_v21(tmp_path / "ds", eps)
    art = import_demos.run(store, [root])
    tasks = D.load_demos(store, art)
    assert [(t.language, t.suite, t.task_index) for t in tasks] == [
        (SOUP, "libero_object", 0),
        ("wave at the camera", None, None),
    ]
    assert tasks[1].file.name == "wave_at_the_camera_demo.hdf5"
    only = import_demos.run(store, [root], lerobot=import_demos.LeRobotOptions(suite="libero_object"))
    assert only.metrics["demos"] == 3 and only.metrics["episodes_skipped"] == 1
    with pytest.raises(UserError, match="--suite: no episode of .* is a task of libero_goal"):
        import_demos.run(store, [root], lerobot=import_demos.LeRobotOptions(suite="libero_goal"))


def _edit_json(path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def _edit_jsonl(path, fn):
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    fn(rows)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _short_video(root):
    p = root / "videos/chunk-000/observation.images.wrist_image/episode_000001.mp4"
    K.write_mp4(p, np.zeros((3, 16, 16, 3), np.uint8), 20)


def _nan_state(root):
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = root / "data/chunk-000/episode_000000.parquet"
    t = pq.read_table(p)
    rows = t.column(K.STATE).to_pylist()
    rows[2][0] = float("nan")
    pq.write_table(t.set_column(t.schema.get_field_index(K.STATE), K.STATE, pa.array(rows, pa.list_(pa.float32()))), p)


BAD_V21 = {
    "missing episodes": (lambda r: (r / "meta/episodes.jsonl").unlink(), r"meta/episodes\.jsonl: missing"),
    "missing tasks": (lambda r: (r / "meta/tasks.jsonl").unlink(), r"meta/tasks\.jsonl: missing"),
    "missing video": (
        lambda r: (r / "videos/chunk-000/observation.images.image/episode_000001.mp4").unlink(),
        r"episode_000001\.mp4: missing \(the observation\.images\.image video of episode 1\)",
    ),
    "missing data": (
        lambda r: (r / "data/chunk-000/episode_000000.parquet").unlink(),
        r"episode_000000\.parquet: missing \(the data of episode 0\)",
    ),
    "length": (
        lambda r: _edit_jsonl(r / "meta/episodes.jsonl", lambda rows: rows[0].update(length=99)),
        r"episode_000000\.parquet: holds 5 frames of episode 0, its meta says 99",
    ),
    "short video": (
        _short_video,
        r"episode_000001\.mp4: holds 3 frames of episode 1 \(observation\.images\.wrist_image\), "
        r"its data 6",
    ),
    "version": (
        lambda r: _edit_json(r / "meta/info.json", lambda d: d.update(codebase_version="v1.6")),
        r"info\.json: codebase_version 'v1\.6' is not one savla reads",
    ),
    "state width": (
        lambda r: _edit_json(r / "meta/info.json", lambda d: d["features"][K.STATE].update(shape=[7])),
        r"^--state-key: feature 'observation\.state' of .* has shape \[7\], expected \[8\]",
    ),
    "no camera": (
        lambda r: _edit_json(r / "meta/info.json", lambda d: d["features"].update(cam=d["features"].pop(K.IMAGE))),
        r"no third-person camera feature among .*; name it with --image-key \(features: cam, ",
    ),
    "two tasks": (
        lambda r: _edit_jsonl(r / "meta/episodes.jsonl", lambda rows: rows[1].update(tasks=["a", "b"])),
        r"episode 1 has tasks \['a', 'b'\]; a LIBERO demo has exactly one instruction",
    ),
    "nan state": (_nan_state, r"column 'observation\.state' has NaN or inf values"),
    "not json": (lambda r: (r / "meta/info.json").write_text("{"), r"meta/info\.json: is not JSON"),
    "template": (
        lambda r: _edit_json(r / "meta/info.json", lambda d: d.update(data_path="data/{shard}.parquet")),
        r"info\.json: data_path 'data/\{shard\}\.parquet' uses a field other than episode_chunk, episode_index",
    ),
    # security class 3: a template that leaves the dataset's folder, an absolute one, a huge width
    "template ..": (
        lambda r: _edit_json(
            r / "meta/info.json",
            lambda d: d.update(data_path="../" + d["data_path"]),
        ),
        r"info\.json: data_path '\.\./.*' gives .*, a path outside the dataset's folder",
    ),
    "template absolute": (
        lambda r: _edit_json(r / "meta/info.json", lambda d: d.update(data_path="/etc/{episode_index}.parquet")),
        r"info\.json: data_path '/etc/\{episode_index\}\.parquet' gives .*, a path outside the dataset's folder",
    ),
    "template width": (
        lambda r: _edit_json(r / "meta/info.json", lambda d: d.update(data_path="data/{episode_index:999999999}.pq")),
        r"info\.json: data_path .* uses a field other than|info\.json: data_path .* gives",
    ),
}


@pytest.fixture
def small_dataset(tmp_path):
    f = make_official_file(tmp_path / "a_demo.hdf5", demos=2, steps=5, size=16, seed=3)
    return K.write_v21(tmp_path / "ds", K.from_libero_file(f))


@pytest.mark.parametrize("case", list(BAD_V21))
def test_bad_lerobot_datasets_are_one_line_errors(store, small_dataset, case):
    edit, match = BAD_V21[case]
    edit(small_dataset)
    with pytest.raises(UserError, match=match) as e:
        import_demos.run(store, [small_dataset])
    assert "\n" not in str(e.value)
    assert not list(store.artifacts())  # nothing half-written in the store


def test_bad_v30_meta_and_flags(store, official_files, tmp_path):
    root = K.write_v30(tmp_path / "ds", _episodes(official_files[:1]), per_file=2)
    kit = tmp_path / "kit"
    shutil.copytree(root, kit)
    (kit / "meta/tasks.parquet").unlink()
    with pytest.raises(UserError, match=r"meta/tasks\.parquet: missing"):
        import_demos.run(store, [kit])
    (root / "videos/observation.images.image/chunk-000/file-001.mp4").unlink()
    with pytest.raises(
        UserError, match=r"file-001\.mp4: missing \(the observation\.images\.image video of episode 2\)"
    ):
        import_demos.run(store, [root])
    with pytest.raises(UserError, match=r"^--image-key: 'front' is no feature of"):
        import_demos.run(store, [root], lerobot=import_demos.LeRobotOptions(image_key="front"))
    with pytest.raises(UserError, match=r"^--wrist-key: 'observation\.images\.image' is also the third-person camera"):
        import_demos.run(store, [root], lerobot=import_demos.LeRobotOptions(wrist_key=K.IMAGE))
    with pytest.raises(UserError, match="^--orientation: unknown 'sideways'"):
        import_demos.LeRobotOptions(orientation="sideways")
    with pytest.raises(UserError, match="^--suite: unknown suite 'libero_90'"):
        import_demos.LeRobotOptions(suite="libero_90")
    with pytest.raises(UserError, match="import it alone"):
        import_demos.run(store, [root, official_files[0]])
    with pytest.raises(UserError, match="read a LeRobot dataset folder .* drop them for HDF5 files"):
        import_demos.run(store, official_files, lerobot=import_demos.LeRobotOptions(suite="libero_object"))
    assert not list(store.artifacts())
