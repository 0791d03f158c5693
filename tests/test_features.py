"""`cache-features` and the features format: documented layout, cache hit, resume after an
interruption, exact rotation of augmented states and actions, and the random-batch reader."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from conftest import make_official_file
from savla_cli import features as F
from savla_cli.backbones import LANGUAGE, THIRD_PERSON, WRIST, get_backbone
from savla_cli.features import FeatureReader
from savla_cli.geometry import rotate_raw_action, rotate_raw_state, rz, typed_state
from stages import cache_features, import_demos

C_WS = [0.0, 0.0, 0.9]
KW = dict(backbone="tiny", c_ws=C_WS, rows_per_part=5, batch_size=4, progress=False, bench_batches=1)


@pytest.fixture
def demos(store, tmp_path):
    """2 tasks x 2 demos x 6-7 frames of 32 x 32 images."""
    d = tmp_path / "official"
    d.mkdir()
    files = [make_official_file(d / "a_demo.hdf5", demos=2, steps=6, size=32, seed=1),
             make_official_file(d / "b_demo.hdf5", demos=2, steps=6, size=32, seed=2,
                                language="pick up the ketchup and place it in the basket")]
    return import_demos.run(store, files)


def plane_camera(size=32):
    """An oblique pinhole camera looking at c_ws on the plane z = 0.9 (fovy 45 deg)."""
    from savla_cli.canon.geometry import PlaneCamera

    pos, target = np.array([0.9, 0.0, 1.6]), np.array(C_WS)
    fwd = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    f = 0.5 * size / np.tan(np.radians(22.5))
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    return PlaneCamera(K=K, R_wc=np.stack([right, down, fwd], 1), position=pos, plane_z=0.9,
                       c_ws=np.array(C_WS), width=size, height=size)


def test_writes_documented_layout_and_reader_matches_backbone(store, demos):
    art = cache_features.run(store, demos, **KW)
    assert art.kind == "features" and not art.cached
    m = art.metrics
    assert m["frames"] == m["steps"] == 2 * (6 + 7) and m["parts"] == 6 and m["frames_this_run"] == 26
    for k in ("seconds", "frames_per_s", "raw_frames_per_s", "throughput_ratio", "forward_s",
              "raw_bench_frames_per_s", "s_per_10k_frames"):
        assert m[k] > 0
    with h5py.File(art.path / F.MAIN, "r") as f:
        assert f.attrs["format"] == F.FORMAT and f.attrs["backbone"] == "tiny"
        N, nf = 26, 32
        shapes = {"layout/kinds": (40,), "layout/patch_centers": (16, 2), "tasks/tokens": (2, 8, 16),
                  "tasks/mask": (2, 8), "tasks/c_ws": (2, 3), "tasks/language": (2,), "tasks/camera": (2,),
                  "episodes/start": (4,), "episodes/length": (4,), "episodes/task": (4,), "episodes/demo": (4,),
                  "steps/state_raw": (N, 8), "steps/action_raw": (N, 7), "rows/step": (N,), "rows/theta": (N,),
                  "rows/theta_hat": (N,), "rows/state_vec": (N, 4, 3), "rows/state_sca": (N, 2),
                  "rows/action_vec": (N, 2, 3), "rows/action_sca": (N, 1), "rows/state_raw": (N, 8),
                  "rows/action_raw": (N, 7), "stats/state_raw/mean": (8,), "stats/action_raw/q99": (7,),
                  "stats/state_vec_rms": (4,), "stats/action_vec_rms": (2,), "stats/action_sca/min": (1,)}
        for k, shape in shapes.items():
            assert f[k].shape == shape, k
        assert list(f["episodes/length"][()]) == [6, 7, 6, 7]
    with h5py.File(art.path / F.part_name(0), "r") as p:
        assert p["tokens"].dtype == np.float16 and p["tokens"].shape == (5, nf, 16)
        assert p["tokens"].chunks == (1, nf, 16) and p["tokens"].compression == "gzip"

    r = FeatureReader(art.path)
    assert len(r) == 26 and r.layout.n_tokens == 40 and r.backbone == "tiny"
    assert len(r.layout.indices(THIRD_PERSON)) == 16 and len(r.layout.indices(WRIST)) == 16
    assert len(r.layout.indices(LANGUAGE)) == 8
    assert r.language[1] == "pick up the ketchup and place it in the basket"
    # row 14 = task 1, demo_0, t = 1: its tokens are the backbone's on the upright images
    with h5py.File(art.path / F.MAIN, "r") as f:
        assert f["rows/step"][14] == 14 and f["steps/t"][14] == 1
    b = r.batch([14, 0], horizon=8)
    assert b["C0"].shape == (2, 40, 16) and b["action_raw"].shape == (2, 8, 7)
    tasks = __import__("savla_cli.demos", fromlist=["load_demos"]).load_demos(store, demos)
    with tasks[1].open() as f:
        o = f["data/demo_0/obs"]
        tp, wr = o["agentview_rgb"][1][::-1], o["eye_in_hand_rgb"][1][::-1]
        actions = f["data/demo_0/actions"][()]
        state = np.concatenate([o["ee_pos"][1], o["ee_ori"][1], o["gripper_states"][1]])
    cond = get_backbone("tiny").encode(tp, wr, tasks[1].language)
    assert np.allclose(b["C0"][0], cond.tokens()[0].numpy(), atol=2e-3)  # float16 storage
    assert (b["C0_mask"][0] == cond.mask()[0].numpy()).all()
    assert np.array_equal(b["state_raw"][0], state)
    s_vec, _ = typed_state(state, C_WS)
    assert np.allclose(b["state_vec"][0], s_vec, atol=1e-6)
    # the chunk runs to the episode end (t = 1 of 6 steps: 5 real actions), then repeats the last
    assert np.array_equal(b["action_raw"][0, :5], actions[1:6])
    assert b["action_mask"][0].tolist() == [True] * 5 + [False] * 3
    assert np.array_equal(b["action_raw"][0, 5], actions[5])
    assert np.isnan(b["theta_hat"]).all() and (b["theta"] == 0).all()
    pre = FeatureReader(art.path, preload=True).batch([14, 0], horizon=8)
    assert all(np.array_equal(pre[k], b[k], equal_nan=True) for k in b)


def test_second_run_is_a_cache_hit(store, demos):
    a = cache_features.run(store, demos, **KW)
    b = cache_features.run(store, demos, **KW)
    assert b.cached and b.id == a.id
    c = cache_features.run(store, demos, **dict(KW, token_dtype="float32"))
    assert c.id != a.id and FeatureReader(c.path).frame_tokens([0])[0].dtype == np.float32
    assert store.verify(a) == []


def test_interrupted_run_resumes_at_the_first_missing_part(store, demos, tmp_path, monkeypatch):
    from savla_cli.store import Store

    whole = cache_features.run(Store(tmp_path / "other"), demos_copy(store, demos, tmp_path), **KW)
    real = F.write_part
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # as if Ctrl-C arrived while part 2 was being written
        return real(*a, **k)

    monkeypatch.setattr(F, "write_part", flaky)
    with pytest.raises(KeyboardInterrupt):
        cache_features.run(store, demos, **KW)
    monkeypatch.setattr(F, "write_part", real)
    art = cache_features.run(store, demos, **KW)
    assert art.manifest["resumed"] and art.metrics["resumed_parts"] == 2
    assert art.metrics["frames_this_run"] == 26 - 10
    r1, r2 = FeatureReader(art.path), FeatureReader(whole.path)
    rows = np.arange(26)
    assert np.array_equal(r1.frame_tokens(rows)[0], r2.frame_tokens(rows)[0])


def demos_copy(store, demos, tmp_path):
    """The same demos imported into a second store (same content, same id)."""
    from savla_cli.store import Store
    from savla_cli import demos as D

    files = [t.file for t in D.load_demos(store, demos)]
    return import_demos.run(Store(tmp_path / "other"), files)


def test_warped_augmentation_rotates_states_and_actions_exactly(store, demos):
    cam = plane_camera().to_dict()
    geometry = [{"c_ws": C_WS, "camera": cam}] * 2
    art = cache_features.run(store, demos, **dict(KW, c_ws=None, geometry=geometry, augment_warped=2, seed=3))
    r = FeatureReader(art.path)
    assert len(r) == 3 * 26
    rows, steps = r.rows, r.steps
    copy, theta, step = rows["copy"], rows["theta"], rows["step"]
    assert (theta[copy == 0] == 0).all() and (np.abs(theta[copy > 0]) <= np.radians(30)).all()
    assert np.unique(theta[copy > 0]).size == 2 * 26  # a fresh angle per copy
    a, R = copy > 0, rz(theta[copy > 0])
    assert np.array_equal(rows["state_raw"][a], rotate_raw_state(steps["state_raw"][step[a]], R, C_WS))
    assert np.array_equal(rows["action_raw"][a], rotate_raw_action(steps["action_raw"][step[a]], R))
    assert np.array_equal(rows["state_raw"][~a], steps["state_raw"][step[~a]])  # recorded rows untouched
    assert np.array_equal(rows["action_raw"][~a], steps["action_raw"][step[~a]])
    s_vec, s_sca = typed_state(rows["state_raw"], C_WS)
    assert np.array_equal(rows["state_vec"], s_vec.astype(np.float32))
    # the chunk of an augmented row is its episode's next actions rotated by the same R
    aug = np.flatnonzero(copy == 1)[:4]
    b = r.batch(aug, horizon=3)
    for i, row in enumerate(aug):
        s = step[row]
        last = r.episodes["start"][steps["episode"][s]] + r.episodes["length"][steps["episode"][s]] - 1
        idx = np.minimum(np.arange(s, s + 3), last)
        assert np.array_equal(b["action_raw"][i], rotate_raw_action(steps["action_raw"][idx], rz(theta[row])))
    assert np.array_equal(b["action_raw"][:, 0], rows["action_raw"][aug])
    # the image is warped (third-person tokens change) but the wrist view is not
    tok = r.frame_tokens(np.arange(6))[0].astype(np.float32)  # rows 0-2: step 0, copies 0-2
    tp, wr = r.layout.indices(THIRD_PERSON), r.layout.indices(WRIST)
    assert np.array_equal(tok[0][wr], tok[1][wr]) and not np.allclose(tok[0][tp], tok[1][tp])
    assert r.camera(0) is not None and r.camera(0).width == 32


def test_rerendered_is_reported_not_silently_ignored(store, demos):
    from savla_cli.errors import UserError

    with pytest.raises(UserError, match="--rerendered"):
        cache_features.run(store, demos, **KW, rerendered=demos)


def test_cli_cache_features(store, demos, capsys):
    from savla_cli.cli import main

    args = ["cache-features", "--demos", demos.id[:10], "--backbone", "tiny", "--c-ws", "0,0,0.9",
            "--data-dir", str(store.root), "--name", "feat"]
    try:
        main(args)
    except SystemExit as e:
        assert (e.code or 0) == 0
    out = capsys.readouterr().out
    assert "26 frames x 40 tokens x 16" in out and "built" in out
    assert store.resolve("feat").kind == "features"
    with pytest.raises(SystemExit) as e:
        main(args[:-2] + ["--c-ws", "0,0"])
    assert e.value.code == 2 and "--c-ws" in capsys.readouterr().err


def test_canon_feeds_the_canonical_view_and_stores_theta_hat(store, demos):
    from savla_cli.canon import Canonicalizer
    from savla_cli.canon.geometry import warp
    from savla_cli.canon.scorer import save

    cam = plane_camera()
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    model = Canonicalizer()
    canon = store.build("fit-canon", version=1, kind="canon", params={"test": 1}, inputs={},
                        work=lambda tmp, ctx: save(model, tmp, {"agentview": cam}))
    geometry = [{"c_ws": C_WS, "camera": cam.to_dict()}] * 2
    art = cache_features.run(store, demos, **dict(KW, c_ws=None, geometry=geometry, canon=canon))
    assert art.inputs["canon"] == canon.id
    r = FeatureReader(art.path)
    th = r.rows["theta_hat"]
    assert np.isfinite(th).all() and (r.rows["theta"] == 0).all()
    tasks = __import__("savla_cli.demos", fromlist=["load_demos"]).load_demos(store, demos)
    with tasks[0].open() as f:
        o = f["data/demo_0/obs"]
        tp, wr = np.ascontiguousarray(o["agentview_rgb"][0][::-1]), o["eye_in_hand_rgb"][0][::-1]
    expect = float(model.theta_hat(tp, cam))
    assert abs(th[0] - expect) < 1e-5
    view = warp(tp, cam.homography(expect))
    tok = get_backbone("tiny").encode(view, wr, tasks[0].language).frame_tokens[0].numpy()
    assert np.allclose(r.frame_tokens([0])[0][0].astype(np.float32), tok, atol=2e-3)
