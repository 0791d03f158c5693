"""Hostile input, in-process: malformed demo files and bad flag values end in one or two lines
on stderr and exit code 2, never a traceback; builds killed at random points leave a store that
`verify` and `gc` put right and a rerun completes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import cli_result, make_official_file


def run_cli(args, capsys) -> tuple[int, str]:
    """(exit code, stderr) of `savla ARGS` in-process; an exception escaping main fails the test."""
    code, _, err = cli_result(args, capsys)
    return code, err


def assert_one_line_error(args, capsys) -> str:
    code, err = run_cli(args, capsys)
    assert "Traceback" not in err, (args, err)
    assert code == 2, (args, code, err)
    assert 1 <= len(err.strip().splitlines()) <= 2, (args, err)
    return err


# --- malformed demo files ----------------------------------------------------------------------


def _edit(fn):
    def make(path: Path) -> Path:
        make_official_file(path, demos=2, steps=4, size=8)
        with h5py.File(path, "r+") as f:
            fn(f)
        return path

    return make


def _replace(key, value):
    def fn(f):
        del f[key]
        f[key] = value

    return fn


def _raw(content: bytes):
    def make(path: Path) -> Path:
        path.write_bytes(content)
        return path

    return make


def _truncated(path: Path) -> Path:
    make_official_file(path, demos=2, steps=4, size=8)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


MALFORMED = {
    "empty": _raw(b""),
    "not hdf5": _raw(b"demo,action\n1,2\n"),
    "hdf5 magic then garbage": _raw(b"\x89HDF\r\n\x1a\n" + b"\x00" * 64),
    "truncated": _truncated,
    "no data group": _edit(lambda f: f.move("data", "other")),
    "data is a dataset": _edit(lambda f: (f.move("data", "d"), f.create_dataset("data", data=[1]))),
    "no problem_info": _edit(lambda f: f["data"].attrs.__delitem__("problem_info")),
    "problem_info not json": _edit(lambda f: f["data"].attrs.__setitem__("problem_info", "{oops")),
    "problem_info an int": _edit(lambda f: f["data"].attrs.__setitem__("problem_info", 7)),
    "no demos": _edit(lambda f: [f["data"].move(k, "x" + k) for k in list(f["data"].keys())]),
    "demo is a dataset": _edit(_replace("data/demo_0", np.zeros(3))),
    "no actions": _edit(lambda f: f.__delitem__("data/demo_0/actions")),
    "actions is a group": _edit(
        lambda f: (f.__delitem__("data/demo_0/actions"), f.create_group("data/demo_0/actions"))
    ),
    "actions as strings": _edit(_replace("data/demo_0/actions", np.array([b"a", b"b", b"c", b"d"]))),
    "actions 1-d": _edit(_replace("data/demo_0/actions", np.zeros(4))),
    "actions 3 wide": _edit(_replace("data/demo_0/actions", np.zeros((4, 3)))),
    "actions empty": _edit(_replace("data/demo_0/actions", np.zeros((0, 7)))),
    "actions nan": _edit(_replace("data/demo_0/actions", np.full((4, 7), np.nan))),
    "states inf": _edit(_replace("data/demo_0/states", np.full((4, 20), np.inf))),
    "states too short": _edit(_replace("data/demo_0/states", np.zeros((2, 20)))),
    "no obs": _edit(lambda f: f.__delitem__("data/demo_0/obs")),
    "obs is a dataset": _edit(_replace("data/demo_0/obs", np.zeros(3))),
    "no agentview": _edit(lambda f: f.__delitem__("data/demo_0/obs/agentview_rgb")),
    "agentview float": _edit(_replace("data/demo_0/obs/agentview_rgb", np.zeros((4, 8, 8, 3)))),
    "agentview 0x0": _edit(_replace("data/demo_0/obs/agentview_rgb", np.zeros((4, 0, 0, 3), np.uint8))),
    "agentview 2 channels": _edit(_replace("data/demo_0/obs/agentview_rgb", np.zeros((4, 8, 8, 2), np.uint8))),
    "agentview sizes differ": _edit(_replace("data/demo_1/obs/agentview_rgb", np.zeros((5, 4, 4, 3), np.uint8))),
    "ee_pos nan": _edit(_replace("data/demo_0/obs/ee_pos", np.full((4, 3), np.nan))),
    "ee_pos strings": _edit(_replace("data/demo_0/obs/ee_pos", np.array([[b"x"] * 3] * 4))),
    "gripper 0 wide": _edit(_replace("data/demo_0/obs/gripper_states", np.zeros((4, 0)))),
}


@pytest.fixture(scope="module")
def malformed_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("malformed")
    return {case: make(d / f"{case.replace(' ', '_')}_demo.hdf5") for case, make in MALFORMED.items()}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_demo_file_is_refused_in_one_line(tmp_path, capsys, malformed_files, case):
    data = tmp_path / "data"
    err = assert_one_line_error(["import-demos", str(malformed_files[case]), "--data-dir", str(data)], capsys)
    assert malformed_files[case].name in err, err
    assert not data.exists() or not any(data.rglob("manifest.json"))


# --- bad flag values ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory):
    d = tmp_path_factory.mktemp("store")
    f = make_official_file(d / "a_demo.hdf5", demos=2, steps=4, size=16)
    from savla_cli.infra.store import Store
    from stages import import_demos

    data = d / "data"
    import_demos.run(Store(data), [f], name="demos")
    return data


BAD_FLAGS = [
    ["cache-features", "--demos", "demos", "--c-ws", "nan,0,0"],
    ["cache-features", "--demos", "demos", "--c-ws", "1,2"],
    ["cache-features", "--demos", "demos", "--c-ws", "inf,0,0"],
    ["cache-features", "--demos", "demos", "--threads", "-1"],
    ["cache-features", "--demos", "demos", "--threads", "0"],
    ["cache-features", "--demos", "demos", "--backbone", "tiny", "--image-size", "64"],
    ["cache-features", "--demos", "demos", "--image-size", "100"],
    ["cache-features", "--demos", "demos", "--image-size", "0"],
    ["cache-features", "--demos", "demos", "--image-size", "-14"],
    ["cache-features", "--demos", "demos", "--backbone", "nope"],
    ["cache-features", "--demos", "demos", "--backbone", "eagle"],
    ["cache-features", "--demos", "demos", "--batch-size", "0"],
    ["cache-features", "--demos", "demos", "--augment-warped", "-1"],
    ["cache-features", "--demos", "demos", "--augment-seed", "-1"],
    ["cache-features", "--demos", "demos", "--dtype", "int8"],
    ["cache-features", "--demos", "demos", "--recipe", "magic"],
    ["cache-features", "--demos", "absent"],
    ["fit-canon", "--demos", "demos", "--lr", "nan"],
    ["fit-canon", "--demos", "demos", "--lr", "-1"],
    ["fit-canon", "--demos", "demos", "--steps", "0"],
    ["fit-canon", "--demos", "demos", "--batch", "0"],
    ["fit-canon", "--demos", "demos", "--threads", "0"],
    ["fit-canon", "--demos", "demos", "--rendered-frac", "2"],
    ["fit-canon", "--demos", "demos", "--rendered-frac", "nan"],
    ["fit-canon", "--demos", "demos", "--lam", "-1"],
    ["fit-canon", "--demos", "demos", "--lam", "inf"],
    ["fit-canon", "--demos", "demos", "--image-size", "0"],
    ["fit-canon", "--demos", "demos", "--passes", "0"],
    ["fit-canon", "--demos", "demos", "--disk", "2"],
    ["fit-canon", "--demos", "demos", "--cal-deg", "nan"],
    ["fit-canon", "--demos", "demos", "--n-eval", "51"],
    ["fit-canon", "--demos", "demos", "--n-cal", "0"],
    ["fit-canon", "--demos", "demos", "--max-frames", "0"],
    ["fit-canon", "--demos", "demos", "--seed", "-1"],
    ["fit-canon", "--demos", "demos", "--eval-task", "5"],
    ["fit-canon", "--demos", "demos", "--rendered", "demos"],
    ["collect", "--suite", "libero_object", "--tasks", "0-1000000000"],
    ["collect", "--suite", "libero_object", "--tasks", "10"],
    ["collect", "--suite", "libero_object", "--tasks", "-1"],
    ["collect", "--suite", "libero_object", "--tasks", "x"],
    ["collect", "--suite", "libero_object", "--image-size", "0"],
    ["collect", "--suite", "libero_object", "--demos-per-task", "0"],
    ["collect", "--suite", "libero_object", "--seed", "-3"],
    ["collect", "--suite", "libero_nope"],
    ["rerender", "--demos", "demos", "--random-deg", "nan"],
    ["rerender", "--demos", "demos", "--random-deg", "-5"],
    ["rerender", "--demos", "demos", "--rotations", "1:2"],
    ["rerender", "--demos", "demos", "--seed", "-1"],
    ["subset", "--demos", "demos", "--fraction", "nan"],
    ["subset", "--demos", "demos", "--fraction", "0"],
    ["subset", "--demos", "demos", "--fraction", "2"],
    ["fit-head", "--features", "demos"],
    ["show", "abcdef0123"],
    ["verify", "ab"],
    ["import-demos", "/no/such_demo.hdf5"],
]


@pytest.mark.parametrize("args", BAD_FLAGS, ids=[" ".join(a[i] for i in (0, -2, -1)) for a in BAD_FLAGS])
def test_bad_flag_values_give_one_line_before_any_work(demo_store, capsys, args):
    before = sorted(p.relative_to(demo_store) for p in demo_store.rglob("manifest.json"))
    assert_one_line_error([*args, "--data-dir", str(demo_store)], capsys)
    assert sorted(p.relative_to(demo_store) for p in demo_store.rglob("manifest.json")) == before
    assert not [p for p in demo_store.rglob(".tmp-*")], "a temporary build folder was left"


def test_import_demos_of_a_folder_is_refused(tmp_path, capsys):
    assert_one_line_error(["import-demos", str(tmp_path), "--data-dir", str(tmp_path / "data")], capsys)


# --- builds killed at random points ------------------------------------------------------------

_CHILD = r"""
import sys
sys.path[:0] = [{root!r}, {tests!r}]
from pathlib import Path
from savla_cli.infra.store import Store
store = Store({data!r})
kind = {kind!r}
if kind == "import":
    from stages import import_demos
    print("go", flush=True)
    import_demos.run(store, [Path({src!r})], force=True)
else:
    import torch
    torch.set_num_threads(1)
    from savla_cli.infra.store import Store
    from stages import fit_head
    from test_fit_head import TINY
    feats = store.get({feats!r})
    tc = fit_head.TrainConfig(steps=40, batch=4, lr=3e-3, log_every=10, save_every=5)
    print("go", flush=True)
    fit_head.run(store, feats, head="savla", config=TINY, train_config=tc, progress=False)
"""


def _kill_at_random(code: str, delay: float) -> int:
    """Start `code` in a fresh interpreter, SIGKILL it `delay` s after it says "go"; its return code."""
    p = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    try:
        assert p.stdout.readline().strip() == "go"
        time.sleep(delay)
        p.send_signal(signal.SIGKILL)
        return p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def _store_is_sound(data: Path, capsys) -> None:
    """Every complete-looking artifact verifies; gc then leaves no temporary folder or swapped copy."""
    code, err = run_cli(["verify", "--data-dir", str(data)], capsys)
    assert code == 0, err
    code, err = run_cli(["gc", "--yes", "--data-dir", str(data)], capsys)
    assert code == 0, err
    assert not [p for p in data.rglob(".tmp-*") if p.is_dir()] and not list(data.rglob(".old-*"))


@pytest.mark.parametrize("seed", range(3))
def test_import_demos_killed_at_random_points_leaves_a_sound_store(tmp_path, capsys, seed):
    from savla_cli.infra.store import Store
    from stages import import_demos

    src = make_official_file(tmp_path / "big_demo.hdf5", demos=4, steps=60, size=64, seed=seed)
    data = tmp_path / "data"
    first = import_demos.run(Store(data), [src])  # a complete artifact that every --force rerun swaps out
    code = _CHILD.format(
        root=str(Path(__file__).parents[1]),
        tests=str(Path(__file__).parent),
        data=str(data),
        kind="import",
        src=str(src),
        feats="",
    )
    rng = np.random.default_rng(seed)
    for delay in rng.uniform(0.0, 0.4, 3):
        _kill_at_random(code, float(delay))
        _store_is_sound(data, capsys)
        store = Store(data)
        (art,) = store.artifacts()  # the artifact survives a kill anywhere in its --force rebuild
        assert art.id == first.id and store.verify(art) == []
    again = import_demos.run(Store(data), [src], force=True)
    assert Store(data).verify(again) == []


@pytest.mark.parametrize("seed", range(2))
def test_fit_head_killed_at_random_points_resumes_to_a_sound_artifact(tmp_path, capsys, seed):
    from savla_cli.infra.store import Store
    from stages import cache_features, fit_head, import_demos
    from test_fit_head import C_WS, TINY

    from conftest import plane_camera

    data = tmp_path / "data"
    store = Store(data)
    demos = import_demos.run(store, [make_official_file(tmp_path / "a_demo.hdf5", demos=2, steps=6, seed=1)])
    geometry = [{"c_ws": C_WS, "camera": plane_camera(16, C_WS).to_dict()}]
    feats = cache_features.run(
        store, demos, backbone="tiny", geometry=geometry, rows_per_part=8, batch_size=4, progress=False, bench_batches=1
    )
    code = _CHILD.format(
        root=str(Path(__file__).parents[1]),
        tests=str(Path(__file__).parent),
        data=str(data),
        kind="head",
        src="",
        feats=feats.id,
    )
    delay = float(np.random.default_rng(seed).uniform(0.2, 2.5))
    _kill_at_random(code, delay)
    code_v, err = run_cli(["verify", "--data-dir", str(data)], capsys)
    assert code_v == 0, err
    if seed % 2:  # gc first: the rerun starts afresh; otherwise it resumes the killed build's folder
        _store_is_sound(data, capsys)
    tc = fit_head.TrainConfig(steps=40, batch=4, lr=3e-3, log_every=10, save_every=5)
    art = fit_head.run(store, feats, head="savla", config=TINY, train_config=tc, progress=False)
    assert store.verify(art) == [] and art.metrics["steps"] == 40
    _store_is_sound(data, capsys)
