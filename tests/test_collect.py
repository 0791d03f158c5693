"""`collect` and `rerender` end to end on one tiny task (slow: runs LIBERO)."""

from __future__ import annotations

import numpy as np
import pytest

import libero.libero  # noqa: E402,F401  (a declared dependency: a missing install fails, never skips)

from savla_cli.formats import demos as D  # noqa: E402
from savla_cli.infra.errors import UserError  # noqa: E402
from savla_cli.infra.store import Store  # noqa: E402


def test_collect_rejects_tasks_the_expert_does_not_cover(tmp_path, monkeypatch):
    from savla_cli.sim import expert
    from stages import collect

    monkeypatch.setitem(expert.COVERED, "libero_goal", (1, 2))
    with pytest.raises(UserError, match="does not cover libero_goal task"):
        collect.run(Store(tmp_path), suite="libero_goal", tasks=[0], demos_per_task=1)
    with pytest.raises(UserError, match="unknown suite"):
        collect.run(Store(tmp_path), suite="libero_nope", tasks=[0], demos_per_task=1)


def test_the_expert_tag_keeps_the_pick_place_artifact_ids():
    """Tasks the pick-and-place expert made before the skills keep collect's params (same demos,
    bench/expert_equality.py); any other task gets the skills' tag."""
    from savla_cli.sim.expert import covered, expert_tag

    assert expert_tag("libero_spatial", [0, 4, 9]) == expert_tag("libero_object", [3]) == "pick-place-v2"
    # Object 1 and Spatial 5 moved to the skills' grasping: any collection with them is skills-v3
    assert expert_tag("libero_spatial", range(10)) == expert_tag("libero_object", [1]) == "skills-v3"
    assert expert_tag("libero_goal", [1, 2, 4, 6, 8, 9]) == "pick-place-v2"
    assert expert_tag("libero_goal", [0, 1]) == expert_tag("libero_10", [0]) == "skills-v3"
    assert all(
        covered(s, t) for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10") for t in range(10)
    )


@pytest.mark.slow
def test_collected_file_has_the_official_layout_and_rerenders(tmp_path):
    from stages import collect, rerender

    store = Store(tmp_path)
    art = collect.run(store, suite="libero_object", tasks=[3], demos_per_task=1, seed=0, image_size=32)
    assert art.kind == "demos" and art.metrics["per_task"]["3"]["successes"] == 1
    (td,) = D.load_demos(store, art)
    info = D.validate_demo_file(td.file)
    assert info.suite == "libero_object" and info.image_size == (32, 32)
    with td.open() as f:
        data = f["data"]
        for a in ("env_name", "problem_info", "bddl_file_name", "bddl_file_content", "env_args", "num_demos", "total"):
            assert a in data.attrs
        g = data["demo_0"]
        T = g["actions"].shape[0]
        for k, shape in {
            "agentview_rgb": (32, 32, 3),
            "eye_in_hand_rgb": (32, 32, 3),
            "ee_pos": (3,),
            "ee_ori": (3,),
            "ee_states": (6,),
            "gripper_states": (2,),
            "joint_states": (7,),
        }.items():
            assert g["obs"][k].shape == (T, *shape)
        assert g["obs/agentview_rgb"].dtype == np.uint8 and g["actions"].dtype == np.float64
        assert g["states"].shape == (T, 110) and g["dones"][-1] == 1
        assert g.attrs["num_samples"] == T and "model_file" in g.attrs
        frame0 = g["obs/agentview_rgb"][0]
        ee0 = g["obs/ee_pos"][0]
    # a resumed or repeated call is a cache hit
    assert collect.run(store, suite="libero_object", tasks=[3], demos_per_task=1, seed=0, image_size=32).cached

    rr = rerender.run(store, art, rotations=[0.0, 20.0])
    assert rr.kind == "rerender" and rr.metrics["frames"] == T
    import h5py

    with h5py.File(rr.path / "tasks" / (td.file.stem.removesuffix("_demo") + "_rerender.hdf5")) as f:
        d = f["data/demo_0"]
        assert d["agentview_rgb"].shape == (2, T, 32, 32, 3)
        np.testing.assert_array_equal(d["agentview_rgb"][0, 0], frame0)  # theta = 0 is the original render
        assert not np.array_equal(d["agentview_rgb"][1, 0], frame0)
        np.testing.assert_allclose(d["states8"][0, 0, :3], ee0, atol=1e-12)
        c = f.attrs["c_ws"]
        R = np.array([[np.cos(0.349066), -np.sin(0.349066), 0], [np.sin(0.349066), np.cos(0.349066), 0], [0, 0, 1]])
        np.testing.assert_allclose(d["states8"][1, 0, :3], c + R @ (ee0 - c), atol=1e-5)

    # random angles: one render per frame at its own angle; frame 0 equals a swept render there
    rnd = rerender.run(store, art, rotations=[], random_deg=30.0, seed=3)
    assert rnd.metrics["renders"] == T and rnd.params["random_deg"] == 30.0
    name = td.file.stem.removesuffix("_demo") + "_rerender.hdf5"
    with h5py.File(rnd.path / "tasks" / name) as f:
        d = f["data/demo_0"]
        angles = d["theta_deg"][0]
        assert d["agentview_rgb"].shape == (1, T, 32, 32, 3) and angles.shape == (T,)
        assert np.abs(angles).max() <= 30.0 and len(np.unique(angles)) == T
        img0, s80, a0 = d["agentview_rgb"][0, 0], d["states8"][0, 0], d["actions"][0]
    one = rerender.run(store, art, rotations=[float(angles[0])])
    with h5py.File(one.path / "tasks" / name) as f:
        d = f["data/demo_0"]
        np.testing.assert_array_equal(d["agentview_rgb"][0, 0], img0)
        np.testing.assert_allclose(d["states8"][0, 0], s80, atol=1e-9)
        np.testing.assert_allclose(d["actions"][0, 0], a0[0], atol=1e-12)
    with pytest.raises(UserError, match="--random-deg"):
        rerender.run(store, art, rotations=[], random_deg=0.0)


def test_collect_killed_while_rendering_resumes_without_the_half_written_file(tmp_path, monkeypatch):
    """A kill during a task file's rendering leaves `.<file>.tmp-<pid>` in the build folder; the
    resumed build redoes that task and the finished artifact neither lists nor contains it."""
    from conftest import make_official_file
    from stages import collect

    def states(suite, task_index, n, seed, **kw):
        return [{"actions": np.zeros((5, 7)), "layout_distance": 0.1}], {
            "attempts": 1,
            "successes": 1,
            "outcomes": {"success": 1},
            "seconds_states": 0.1,
            "seconds_per_demo_states": 0.1,
        }

    calls = []

    def write(path, suite, task_index, kept, image_size, progress=None, workers=1):
        calls.append(path.name)
        if len(calls) == 1:  # the first attempt dies mid-write, as under SIGKILL
            path.parent.mkdir(parents=True, exist_ok=True)
            path.with_name(f".{path.name}.tmp-31337").write_bytes(b"\x89HDF half")
            raise KeyboardInterrupt
        make_official_file(path, demos=1, steps=5)
        return 0.1

    monkeypatch.setattr(collect, "collect_states", states)
    monkeypatch.setattr(collect, "write_task_file", write)
    store = Store(tmp_path)
    args = dict(suite="libero_object", tasks=[3], demos_per_task=1, seed=0, image_size=16)
    with pytest.raises(KeyboardInterrupt):
        collect.run(store, **args)
    art = collect.run(store, **args)
    assert len(calls) == 2 and art.manifest["resumed"] is True
    listed = {f["path"] for f in art.manifest["files"]}
    assert not [p for p in listed if ".tmp" in p], listed
    assert not list(art.path.rglob("*.tmp-*")) and store.verify(art) == []


def test_a_resumed_rerender_counts_its_rate_over_what_it_rendered(tmp_path, monkeypatch):
    """A rerender killed after its first task keeps that task's file; the resumed run renders the
    second task only, and its rate divides that run's renders by that run's seconds."""
    import time

    from conftest import make_official_file
    from stages import import_demos, rerender

    files = [
        make_official_file(tmp_path / "a_demo.hdf5", demos=2, steps=5, size=16, seed=1),
        make_official_file(
            tmp_path / "b_demo.hdf5",
            demos=1,
            steps=7,
            size=16,
            seed=2,
            language="pick up the ketchup and place it in the basket",
        ),
    ]
    store = Store(tmp_path / "data")
    demos = import_demos.run(store, files)
    calls = []

    def render(td, suite, task_index, rotations, out, **kw):
        calls.append(out.name)
        if len(calls) == 2:  # killed while rendering the second task
            raise KeyboardInterrupt
        time.sleep(0.5)  # long enough for the rate to be measured
        out.write_bytes(b"rendered")

    monkeypatch.setattr(rerender, "rerender_task", render)
    with pytest.raises(KeyboardInterrupt):
        rerender.run(store, demos, rotations=[0.0, 20.0])
    art = rerender.run(store, demos, rotations=[0.0, 20.0])
    m, (a, b) = art.metrics, [sum(td.lengths.values()) for td in D.load_demos(store, demos)]
    assert len(calls) == 3 and calls[1] == calls[2] != calls[0] and art.manifest["resumed"]
    assert m["frames"] == a + b and m["renders"] == 2 * m["frames"]
    assert m["renders_this_run"] == 2 * b and m["resumed_tasks"] == 1
    assert m["seconds"] >= 0.5 and m["renders_per_s"] == pytest.approx(2 * b / m["seconds"], rel=0.2)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--tasks", "0-1000000000"], "libero_object has 10 tasks (0-9)"),
        (["--tasks", "12"], "libero_object has 10 tasks (0-9)"),
        (["--image-size", "0"], "--image-size: 0 must be 8-1024"),
        (["--image-size", "100000"], "--image-size: 100000 must be 8-1024"),
        (["--demos-per-task", "0"], "--demos-per-task: 0 must be"),
        (["--seed", "-1"], "--seed: -1 must be"),
    ],
)
def test_collect_flags_are_checked_before_any_work(tmp_path, capsys, monkeypatch, args, message):
    from savla_cli.cli import main
    from stages import collect

    def no_work(*a, **k):
        raise AssertionError("rollouts started")

    monkeypatch.setattr(collect, "collect_states", no_work)
    data = tmp_path / "data"
    with pytest.raises(SystemExit) as e:
        main(["collect", "--suite", "libero_object", "--tasks", "3", *args, "--data-dir", str(data)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and err.count("\n") == 1, err
    assert not data.exists()


def test_collect_suite_lists_and_ranges(tmp_path, monkeypatch):
    """`--suite` takes a list, indices and ranges of them, or all; one collect per suite."""
    from savla_cli.cli import main
    from savla_cli.cli.collect import suite_list
    from stages import collect

    assert suite_list("libero_10,libero_goal") == ["libero_goal", "libero_10"]
    assert suite_list("2-3") == ["libero_goal", "libero_10"]
    assert suite_list("all") == suite_list("0-3") == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    with pytest.raises(UserError, match="unknown suite 'libero_nope'"):
        suite_list("libero_goal,libero_nope")
    with pytest.raises(UserError, match="4 suites"):
        suite_list("4")
    calls = []
    monkeypatch.setattr(
        collect,
        "run",
        lambda store, opts, **kw: (calls.append((opts.suite, opts.tasks, kw["name"])), _fake_art(opts.suite))[1],
    )
    monkeypatch.setattr("savla_cli.cli.collect.report", lambda art, store: None)
    main(
        [
            "collect",
            "--suite",
            "libero_goal,libero_10",
            "--tasks",
            "0,7",
            "--name",
            "x",
            "--data-dir",
            str(tmp_path / "data"),
        ]
    )
    assert calls == [("libero_goal", [0, 7], "x-libero_goal"), ("libero_10", [0, 7], "x-libero_10")]


def _fake_art(suite):
    from types import SimpleNamespace

    return SimpleNamespace(
        metrics={
            "demos": 1,
            "attempts": 1,
            "tasks": 2,
            "demos_per_hour_states_only": 1.0,
            "demos_per_hour_with_rendering": 1.0,
        }
    )


@pytest.mark.slow
def test_collect_workers_write_the_same_demos_as_one_process(tmp_path):
    """`--workers` is an execution knob: two processes collecting one task each write the same
    states, actions and renders as one process doing both (and the same artifact id), and two
    processes splitting one task's rendering pass render the same frames."""
    import h5py

    from stages import collect

    args = dict(suite="libero_object", tasks=[3, 4], demos_per_task=1, seed=0, image_size=32)
    one = collect.run(Store(tmp_path / "one"), **args)
    two = collect.run(Store(tmp_path / "two"), workers=2, **args)
    assert one.id == two.id and two.metrics["demos"] == 2
    for a, b in zip(D.load_demos(Store(tmp_path / "one"), one), D.load_demos(Store(tmp_path / "two"), two)):
        with h5py.File(a.file) as fa, h5py.File(b.file) as fb:
            for k in ("actions", "states", "obs/agentview_rgb", "obs/eye_in_hand_rgb"):
                np.testing.assert_array_equal(fa[f"data/demo_0/{k}"][()], fb[f"data/demo_0/{k}"][()])
    # one task left and two workers: its rendering pass is split over two processes. Rendered from
    # the saved states of the file above (no rollouts), both demos must give the file's frames.
    from savla_cli.sim import make_env

    with h5py.File(D.load_demos(Store(tmp_path / "one"), one)[0].file) as f:
        g = f["data/demo_0"]
        demo = {"model_file": g.attrs["model_file"], "states": g["states"][()]}
        want = {k: g[f"obs/{k}"][()] for k in ("agentview_rgb", "eye_in_hand_rgb")}
    with make_env("libero_object", 3, image_size=32, render=False) as env:
        outs = list(collect.rendered_demos(env, [demo, demo], "libero_object", 3, 32, workers=2))
    assert len(outs) == 2
    for obs in outs:
        for k, v in want.items():
            np.testing.assert_array_equal(obs[k], v)
