"""`import-demos` validation of the official LIBERO layout, and `subset`."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import make_official_file
from savla_cli.formats import demos as D
from savla_cli.infra.errors import UserError
from stages import import_demos, subset


def test_import_accepts_official_layout_and_is_content_addressed(store, official_files, tmp_path):
    art = import_demos.run(store, official_files)
    assert art.kind == "demos" and art.metrics["tasks"] == 2 and art.metrics["demos"] == 14
    tasks = D.load_demos(store, art)
    assert [t.language for t in tasks] == [
        "pick up the alphabet soup and place it in the basket",
        "pick up the ketchup and place it in the basket",
    ]
    assert tasks[1].demos == [f"demo_{i}" for i in range(10)]  # numeric, not lexicographic, order
    assert tasks[0].suite == "libero_object" and tasks[0].lengths["demo_2"] == 7
    # LIBERO's task index, looked up from the BDDL file name (alphabet soup is Object task 0)
    from savla_cli.sim.env import task_index_of, task_info, libero_task

    assert tasks[0].task_index == 0 and isinstance(tasks[1].task_index, int)
    assert task_info("libero_object", tasks[1].task_index).bddl_file.endswith(
        "pick_up_the_ketchup_and_place_it_in_the_basket.bddl"
    )
    assert task_index_of("libero_object", "x/not_a_task.bddl") is None and task_index_of(None, "a.bddl") is None
    from stages.fit_canon import _with_task_index

    tasks[1].task_index = None  # an artifact from before the lookup: the stages look it up themselves
    assert libero_task(tasks[1]) == ("libero_object", task_index_of("libero_object", tasks[1].bddl_file_name))
    assert _with_task_index(tasks[1]).task_index == libero_task(tasks[1])[1]
    with tasks[0].open() as f:
        assert f["data/demo_0/obs/agentview_rgb"].dtype == np.uint8
    # the same contents under another path is the same artifact
    moved = tmp_path / "moved"
    moved.mkdir()
    copies = []
    for p in official_files:
        (moved / p.name).write_bytes(p.read_bytes())
        copies.append(moved / p.name)
    again = import_demos.run(store, list(reversed(copies)))
    assert again.id == art.id and again.cached
    assert store.verify(art) == []


def _corrupt(path: Path, edit) -> Path:
    with h5py.File(path, "a") as f:
        edit(f)
    return path


CORRUPTIONS = {
    "missing obs key": (lambda f: f.__delitem__("data/demo_1/obs/ee_pos"), "data/demo_1/obs is missing 'ee_pos'"),
    "missing actions": (lambda f: f.__delitem__("data/demo_0/actions"), "data/demo_0 is missing 'actions'"),
    "missing obs group": (lambda f: f.__delitem__("data/demo_2/obs"), "data/demo_2 is missing group 'obs'"),
    "wrong action width": (
        lambda f: (
            f.__delitem__("data/demo_0/actions"),
            f.create_dataset("data/demo_0/actions", data=np.zeros((5, 6))),
        ),
        r"data/demo_0/actions has shape \(5, 6\), expected \(T, 7\)",
    ),
    "float images": (
        lambda f: (
            f.__delitem__("data/demo_0/obs/agentview_rgb"),
            f.create_dataset("data/demo_0/obs/agentview_rgb", data=np.zeros((5, 16, 16, 3))),
        ),
        "agentview_rgb has dtype float64, expected uint8",
    ),
    "inconsistent length": (
        lambda f: (
            f.__delitem__("data/demo_1/obs/joint_states"),
            f.create_dataset("data/demo_1/obs/joint_states", data=np.zeros((3, 7))),
        ),
        "joint_states has 3 steps but actions has 6",
    ),
    "empty demo": (
        lambda f: (
            f.__delitem__("data/demo_0/actions"),
            f.create_dataset("data/demo_0/actions", data=np.zeros((0, 7))),
        ),
        r"data/demo_0/actions is empty",
    ),
    "no demos": (lambda f: [f.__delitem__(f"data/demo_{i}") for i in range(3)], "data has no demo_<i> groups"),
    "no data group": (lambda f: f.move("data", "stuff"), "missing group 'data'"),
    "bad problem_info": (
        lambda f: f["data"].attrs.__setitem__("problem_info", "not json"),
        "problem_info' is not JSON",
    ),
    "nan action": (
        lambda f: f["data/demo_1/actions"].__setitem__((2, 3), np.nan),
        r"demo demo_1: data/demo_1/actions has 1 NaN or inf value\(s\) \(first at index \(2, 3\)\)",
    ),
    "inf state": (
        lambda f: f["data/demo_2/states"].__setitem__((0, 0), -np.inf),
        "demo demo_2: data/demo_2/states has 1 NaN or inf",
    ),
    "nan observation": (
        lambda f: f["data/demo_0/obs/ee_pos"].__setitem__((4, 1), np.nan),
        "demo demo_0: data/demo_0/obs/ee_pos has 1 NaN or inf",
    ),
    "nan robot_states": (
        lambda f: f["data/demo_0/robot_states"].__setitem__((1, 1), np.nan),
        "demo demo_0: data/demo_0/robot_states has 1 NaN or inf",
    ),
    "0x0 images": (
        lambda f: (
            f.__delitem__("data/demo_0/obs/eye_in_hand_rgb"),
            f.create_dataset("data/demo_0/obs/eye_in_hand_rgb", data=np.zeros((5, 0, 0, 3), np.uint8)),
        ),
        r"data/demo_0/obs/eye_in_hand_rgb has empty images \(shape \(5, 0, 0, 3\)\)",
    ),
    "zero-width states": (
        lambda f: (f.__delitem__("data/demo_0/states"), f.create_dataset("data/demo_0/states", data=np.zeros((5, 0)))),
        r"data/demo_0/states has zero width \(shape \(5, 0\)\)",
    ),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_import_rejects_each_malformed_file_with_one_line(store, tmp_path, kind):
    edit, message = CORRUPTIONS[kind]
    bad = _corrupt(make_official_file(tmp_path / "bad_demo.hdf5"), edit)
    with pytest.raises(UserError, match=message) as e:
        import_demos.run(store, [bad])
    assert str(bad) in e.value.message and "\n" not in e.value.message
    assert store.artifacts() == []


def test_import_rejects_non_hdf5_and_missing_files(store, tmp_path):
    txt = tmp_path / "notes_demo.hdf5"
    txt.write_text("hello")
    with pytest.raises(UserError, match="not an HDF5 file"):
        import_demos.run(store, [txt])
    with pytest.raises(UserError, match="no such file"):
        import_demos.run(store, [tmp_path / "absent.hdf5"])
    with pytest.raises(UserError, match="is a folder"):
        import_demos.run(store, [tmp_path])


def test_subset_is_deterministic_per_task_nested_and_keeps_one(store, official_files):
    full = import_demos.run(store, official_files)
    s10 = subset.run(store, full, fraction=0.1, seed=0)
    s25 = subset.run(store, full, fraction=0.25, seed=0)
    s50 = subset.run(store, full, fraction=0.5, seed=0)
    again = subset.run(store, full, fraction=0.25, seed=0)
    assert again.id == s25.id and again.cached
    t_full, t10, t25, t50 = (D.load_demos(store, a) for a in (full, s10, s25, s50))
    assert [len(t.demos) for t in t10] == [1, 1]  # round(0.4) = 0 -> at least 1; round(1.0) = 1
    assert [len(t.demos) for t in t25] == [1, 3]  # round(1.0) = 1; round(2.5) = 3 (halves up)
    assert [len(t.demos) for t in t50] == [2, 5]
    for a, b, c, f in zip(t10, t25, t50, t_full):
        assert set(a.demos) <= set(b.demos) <= set(c.demos) <= set(f.demos)
        assert a.file == f.file  # no data copied: the subset reads the parent's file
    other_seed = D.load_demos(store, subset.run(store, full, fraction=0.5, seed=1))
    assert [t.demos for t in other_seed] != [t.demos for t in t50]
    # a subset of a subset is a demos artifact like any other
    nested = D.load_demos(store, subset.run(store, s50, fraction=0.5, seed=0))
    assert all(set(n.demos) <= set(p.demos) for n, p in zip(nested, t50))
    with pytest.raises(UserError, match="--fraction"):
        subset.run(store, full, fraction=0.0)
    with pytest.raises(UserError, match="--fraction"):
        subset.run(store, full, fraction=1.5)


def test_keep_count_rounds_half_up():
    assert [subset.keep_count(0.1, n) for n in (1, 4, 5, 15, 50)] == [1, 1, 1, 2, 5]
    assert [subset.keep_count(0.25, n) for n in (2, 6, 10, 50)] == [1, 2, 3, 13]
