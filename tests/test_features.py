"""`cache-features` and the features format: documented layout, cache hit, resume after an
interruption, exact rotation of augmented states and actions, and the random-batch reader."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from conftest import make_official_file, plane_camera
from savla_cli.formats import features as F
from savla_cli.backbones import LANGUAGE, THIRD_PERSON, WRIST, get_backbone
from savla_cli.formats.features import FeatureReader
from savla_cli.geometry.rotations import rz
from savla_cli.geometry.state_action import rotate_raw_action, rotate_raw_state, typed_state
from stages import cache_features, import_demos

C_WS = [0.0, 0.0, 0.9]
KW = dict(backbone="tiny", c_ws=C_WS, rows_per_part=5, batch_size=4, progress=False, bench_batches=1)


@pytest.fixture
def demos(store, tmp_path):
    """2 tasks x 2 demos x 6-7 frames of 32 x 32 images."""
    d = tmp_path / "official"
    d.mkdir()
    files = [
        make_official_file(d / "a_demo.hdf5", demos=2, steps=6, size=32, seed=1),
        make_official_file(
            d / "b_demo.hdf5",
            demos=2,
            steps=6,
            size=32,
            seed=2,
            language="pick up the ketchup and place it in the basket",
        ),
    ]
    return import_demos.run(store, files)


def test_writes_documented_layout_and_reader_matches_backbone(store, demos):
    art = cache_features.run(store, demos, **KW)
    assert art.kind == "features" and not art.cached
    m = art.metrics
    assert m["frames"] == m["steps"] == 2 * (6 + 7) and m["parts"] == 6 and m["frames_this_run"] == 26
    for k in (
        "seconds",
        "frames_per_s",
        "raw_frames_per_s",
        "throughput_ratio",
        "forward_s",
        "raw_bench_frames_per_s",
        "s_per_10k_frames",
    ):
        assert m[k] > 0
    with h5py.File(art.path / F.MAIN, "r") as f:
        assert f.attrs["format"] == F.FORMAT and f.attrs["backbone"] == "tiny"
        N, nf = 26, 32
        shapes = {
            "layout/kinds": (40,),
            "layout/patch_centers": (16, 2),
            "tasks/tokens": (2, 8, 16),
            "tasks/mask": (2, 8),
            "tasks/c_ws": (2, 3),
            "tasks/language": (2,),
            "tasks/camera": (2,),
            "episodes/start": (4,),
            "episodes/length": (4,),
            "episodes/task": (4,),
            "episodes/demo": (4,),
            "steps/state_raw": (N, 8),
            "steps/action_raw": (N, 7),
            "rows/step": (N,),
            "rows/theta": (N,),
            "rows/theta_hat": (N,),
            "rows/state_vec": (N, 4, 3),
            "rows/state_sca": (N, 2),
            "rows/action_vec": (N, 2, 3),
            "rows/action_sca": (N, 1),
            "rows/state_raw": (N, 8),
            "rows/action_raw": (N, 7),
            "stats/state_raw/mean": (8,),
            "stats/action_raw/q99": (7,),
            "stats/state_vec_rms": (4,),
            "stats/action_vec_rms": (2,),
            "stats/action_sca/min": (1,),
        }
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
    tasks = __import__("savla_cli.formats.demos", fromlist=["load_demos"]).load_demos(store, demos)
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
    from savla_cli.infra.store import Store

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
    from savla_cli.infra.store import Store
    from savla_cli.formats import demos as D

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


class _PlaneEnv:
    """Just enough of a LiberoEnv for RotatedScene's frame maps (no simulator)."""

    c_ws = np.array(C_WS)

    def camera_home(self, camera):
        return np.zeros(3), np.array([1.0, 0, 0, 0])

    def place_camera(self, camera, pos, quat):
        pass


def hand_rerender(store, demos, rotations, *, sign=1.0, random_deg=None):
    """A rerender artifact in the layout `stages/rerender.py` documents, built by hand: states
    and actions mapped by RotatedScene itself (sign=-1: the opposite convention, to be rejected),
    "renders" = the recording warped to theta by the plane homography (exact on the plane).
    random_deg: the random-angle layout instead (one render per frame at rerender.frame_angle)."""
    from stages.rerender import frame_angle
    import json

    from savla_cli.formats import demos as D
    from savla_cli.canon.homography import warp
    from savla_cli.sim.rotation import RotatedScene

    cam = plane_camera()

    def work(tmp, ctx):
        entries = []
        for td in D.load_demos(store, demos):
            rel = f"tasks/{td.file.stem}_rerender.hdf5"
            (tmp / "tasks").mkdir(exist_ok=True)
            with td.open() as src, h5py.File(tmp / rel, "w") as f:
                f.attrs.update(
                    rotations_deg=np.asarray(rotations, float), c_ws=np.array(C_WS), image_size=32, source=td.file.name
                )
                for key in td.demos:
                    o = src[f"data/{key}/obs"]
                    up = o["agentview_rgb"][()][:, ::-1]
                    state = np.concatenate([o["ee_pos"][()], o["ee_ori"][()], o["gripper_states"][()]], -1)
                    actions = src[f"data/{key}/actions"][()]
                    imgs, s8, acts = [], [], []
                    if random_deg is not None:
                        angles = np.array([frame_angle(0, td.file.name, key, t, random_deg) for t in range(len(up))])
                        one = [(RotatedScene(_PlaneEnv(), sign * a), np.radians(a)) for a in angles]
                        imgs = [
                            [warp(np.ascontiguousarray(x), cam.homography(-th))[::-1] for x, (_, th) in zip(up, one)]
                        ]
                        s8 = [np.stack([sc.state_to_policy(s_) for s_, (sc, _) in zip(state, one)])]
                        acts = [np.stack([sc.action_to_policy(a_) for a_, (sc, _) in zip(actions, one)])]
                        g = f.create_group(f"data/{key}")
                        g["agentview_rgb"], g["states8"], g["actions"] = (
                            np.asarray(imgs, np.uint8),
                            s8[0][None],
                            acts[0][None],
                        )
                        g["theta_deg"] = angles[None]
                        continue
                    for deg in rotations:
                        scene = RotatedScene(_PlaneEnv(), sign * deg)
                        th = np.radians(deg)
                        imgs.append([warp(np.ascontiguousarray(x), cam.homography(-th))[::-1] for x in up])
                        s8.append(scene.state_to_policy(state))
                        acts.append(scene.action_to_policy(actions))
                    g = f.create_group(f"data/{key}")
                    g["agentview_rgb"], g["states8"], g["actions"] = (
                        np.asarray(imgs, np.uint8),
                        np.stack(s8),
                        np.stack(acts),
                    )
                entries.append(
                    {
                        "file": rel,
                        "source": td.file.name,
                        "suite": td.suite,
                        "task_index": 0,
                        "language": td.language,
                        "demos": list(td.demos),
                    }
                )
        index = {"kind": "rerender", "parent": demos.id, "rotations_deg": list(rotations), "tasks": entries}
        if random_deg is not None:
            index.update(rotations_deg=[], mode="random", random_deg=random_deg, seed=0)
        (tmp / "index.json").write_text(json.dumps(index))

    return store.build(
        "rerender",
        version=1,
        kind="rerender",
        params={"rotations_deg": list(rotations), "sign": sign, "random_deg": random_deg},
        inputs={"demos": demos},
        work=work,
    )


def rerender_arrays(art, task_file, demo, *, with_angles=False):
    """(agentview_rgb, states8, actions[, theta_deg or None]) of one demo in a rerender artifact."""
    import json

    index = json.loads((art.path / "index.json").read_text())
    rel = next(e["file"] for e in index["tasks"] if e["source"] == task_file.name)
    with h5py.File(art.path / rel, "r") as f:
        g = f[f"data/{demo}"]
        out = g["agentview_rgb"][()], g["states8"][()], g["actions"][()]
        return (*out, g["theta_deg"][()][0] if "theta_deg" in g else None) if with_angles else out


def check_rows_match_rerender(r, rr, tasks, horizon=4):
    """Every re-rendered row: the reader's state and action chunk are rerender's stored arrays
    (its index along rotations_deg from rows/theta), the recorded rows are the recording's."""
    rot = list(rr.params["rotations_deg"]) if "rotations_deg" in rr.params else None
    rows = np.arange(len(r))
    b = r.batch(rows, horizon=horizon)
    for i in rows:
        s = r.rows["step"][i]
        e = r.steps["episode"][s]
        ti, t, demo = r.episodes["task"][e], r.steps["t"][s], r.episodes["demo"][e]
        _, s8, acts, angles = rerender_arrays(rr, tasks[ti].file, demo, with_angles=True)
        deg = np.degrees(r.rows["theta"][i])
        if angles is not None:  # random-angle rerender: one render per frame, at its own angle
            ri = 0
            assert r.rows["copy"][i] == 0 or abs(angles[t] - deg) < 1e-9
        else:
            ri = int(np.argmin(np.abs(np.asarray(rot) - deg)))
            assert abs(rot[ri] - deg) < 1e-9
        T = len(s8[0])
        idx = np.minimum(np.arange(t, t + horizon), T - 1)
        if r.rows["copy"][i] == 0:
            assert r.rows["theta"][i] == 0 and np.array_equal(b["state_raw"][i], r.steps["state_raw"][s])
            c = r.c_ws[ti]  # the recording vs rerender's observed state: same pose, axis-angle may flip near pi
            for x, y in zip(typed_state(b["state_raw"][i], c), typed_state(s8[ri, t], c)):
                if angles is None:  # (a random-angle rerender has no 0 degree render)
                    np.testing.assert_allclose(x, y, atol=1e-4)
        else:
            assert np.array_equal(b["state_raw"][i], s8[ri, t])
        if angles is None or r.rows["copy"][i]:
            np.testing.assert_allclose(
                b["action_raw"][i],
                acts[ri, idx] if angles is None else _rotated_chunk(acts[0], angles, t, idx),
                rtol=0,
                atol=1e-12,
            )


def _rotated_chunk(acts, angles, t, idx):
    """A random-angle rerender's chunk: every action of it in frame t's rotated frame (the
    reader rotates the whole chunk by the row's theta; rerender stored each frame at its own)."""
    from savla_cli.geometry.rotations import rz
    from savla_cli.geometry.state_action import rotate_raw_action

    raw = rotate_raw_action(acts[idx], rz(-np.radians(angles[idx])))  # back to the recording's frame
    return rotate_raw_action(raw, rz(np.radians(angles[t])))


def test_rerendered_rows_carry_rerenders_image_state_and_actions(store, demos):
    from savla_cli.formats import demos as D

    rr = hand_rerender(store, demos, [0.0, 20.0, -30.0])
    art = cache_features.run(store, demos, **KW, rerendered=rr)
    assert art.inputs["rerendered"] == rr.id and "recipe" not in art.params
    r = FeatureReader(art.path)
    assert len(r) == 3 * 26 and r.attrs["rerendered"] == rr.id and r.attrs["recipe"] == "paper"
    copy, theta = r.rows["copy"], r.rows["theta"]
    assert (theta[copy == 0] == 0).all()  # the recording stays in; rerender's 0 deg is that frame
    assert np.array_equal(np.unique(np.round(np.degrees(theta[copy > 0]), 9)), [-30.0, 20.0])
    assert np.isnan(r.rows["theta_hat"]).all()
    assert art.metrics["rerender_action_max_dev"] <= 1e-12 and art.metrics["copies_per_step"] == 2
    tasks = D.load_demos(store, demos)
    check_rows_match_rerender(r, rr, tasks)
    # tokens: the re-rendered image as is (no warp, no front end), the recording's wrist image
    i = int(np.flatnonzero((r.rows["step"] == 14) & (copy == 2))[0])  # task 1, demo_0, t = 1, -30 deg
    imgs, _, _ = rerender_arrays(rr, tasks[1].file, "demo_0")
    with tasks[1].open() as f:
        wr = f["data/demo_0/obs/eye_in_hand_rgb"][1][::-1]
    tok = get_backbone("tiny").encode(np.ascontiguousarray(imgs[2, 1][::-1]), wr, tasks[1].language).frame_tokens[0]
    assert np.allclose(r.frame_tokens([i])[0][0].astype(np.float32), tok.numpy(), atol=2e-3)
    # the recorded rows are exactly the plain features' rows
    plain = FeatureReader(cache_features.run(store, demos, **KW).path)
    rec = np.flatnonzero(copy == 0)
    assert np.array_equal(r.frame_tokens(rec)[0], plain.frame_tokens(np.arange(26))[0])


def test_random_angle_rerender_gives_one_copy_per_step_at_its_frames_angle(store, demos):
    from savla_cli.formats import demos as D

    rr = hand_rerender(store, demos, [], random_deg=30.0)
    art = cache_features.run(store, demos, **KW, rerendered=rr)
    r = FeatureReader(art.path)
    copy, theta = r.rows["copy"], r.rows["theta"]
    assert len(r) == 2 * 26 and art.metrics["copies_per_step"] == 1
    assert (theta[copy == 0] == 0).all() and np.abs(np.degrees(theta[copy == 1])).max() <= 30.0
    assert len(np.unique(theta[copy == 1])) == 26  # every frame its own angle
    assert r.attrs["rerendered_random_deg"] == 30.0 and art.metrics["rerender_action_max_dev"] <= 1e-12
    tasks = D.load_demos(store, demos)
    check_rows_match_rerender(r, rr, tasks)
    i = int(np.flatnonzero((r.rows["step"] == 14) & (copy == 1))[0])  # task 1, demo_0, t = 1
    imgs, _, _ = rerender_arrays(rr, tasks[1].file, "demo_0")
    with tasks[1].open() as f:
        wr = f["data/demo_0/obs/eye_in_hand_rgb"][1][::-1]
    tok = get_backbone("tiny").encode(np.ascontiguousarray(imgs[0, 1][::-1]), wr, tasks[1].language).frame_tokens[0]
    assert np.allclose(r.frame_tokens([i])[0][0].astype(np.float32), tok.numpy(), atol=2e-3)


def test_rerendered_with_the_opposite_rotation_sign_is_rejected(store, demos):
    from savla_cli.infra.errors import UserError

    rr = hand_rerender(store, demos, [0.0, 20.0], sign=-1.0)
    with pytest.raises(UserError, match="rotation convention"):
        cache_features.run(store, demos, **KW, rerendered=rr)
    with pytest.raises(UserError, match="not a rerender artifact"):
        cache_features.run(store, demos, **KW, rerendered=demos)


def random_canon(store, cam):
    from savla_cli.canon import Canonicalizer
    from savla_cli.canon.scorer import save

    import torch

    torch.manual_seed(0)
    model = Canonicalizer()
    return store.build(
        "fit-canon",
        version=1,
        kind="canon",
        params={"test": 1},
        inputs={},
        work=lambda tmp, ctx: save(model, tmp, {"agentview": cam}),
    )


def eval_policy(store, canon, cam, mode, language):
    """The Policy eval runs (any head: only its front end and backbone are used here)."""
    import torch

    from savla_cli.canon import load
    from savla_cli.policy.closed_loop import Policy

    canonicalizer = load(canon.path)[0] if canon is not None else None
    p = Policy(torch.nn.Identity(), "savla", get_backbone("tiny"), None, canonicalizer=canonicalizer, canon_mode=mode)
    p.bind_task(language, cam, np.array(C_WS))
    return p


def check_consistent_rows_are_evals_front_end(r, policy, rows, image_of):
    """Row tokens = backbone(warp(x_theta, H(theta_hat))) with theta_hat and the warp from the
    Policy's own front end, x_theta the re-rendered view (`image_of(row)`: upright view, wrist)."""
    for i in rows:
        x, wr = image_of(i)
        theta = float(r.rows["theta"][i])
        th = policy.estimate_theta(x, theta)
        assert abs(r.rows["theta_hat"][i] - th) < 1e-6
        view = policy.canonical_image(x, th)
        tok = policy.backbone.encode(view, wr, policy.task.instruction).frame_tokens[0].numpy()
        assert np.allclose(r.frame_tokens([i])[0][0].astype(np.float32), tok, atol=2e-3)


@pytest.mark.parametrize("angle", ["estimated", "true"])
def test_consistent_recipe_features_are_evals_front_end_on_the_rerendered_view(store, demos, angle):
    from savla_cli.formats import demos as D

    cam = plane_camera()
    rr = hand_rerender(store, demos, [0.0, 20.0, -30.0])
    canon = random_canon(store, cam) if angle == "estimated" else None
    geometry = [{"c_ws": C_WS, "camera": cam.to_dict()}] * 2
    art = cache_features.run(
        store,
        demos,
        **dict(
            KW, c_ws=None, geometry=geometry, canon=canon, rerendered=rr, recipe="consistent", consistent_angle=angle
        ),
    )
    assert art.params["recipe"] == "consistent" and art.params["consistent_angle"] == angle
    assert art.inputs["rerendered"] == rr.id
    r = FeatureReader(art.path)
    assert r.attrs["recipe"] == "consistent" and len(r) == 3 * 26 and np.isfinite(r.rows["theta_hat"]).all()
    if angle == "true":
        assert np.array_equal(r.rows["theta_hat"], r.rows["theta"].astype(np.float32))
    tasks = D.load_demos(store, demos)
    check_rows_match_rerender(r, rr, tasks)  # states and actions as in the re-rendered baseline
    policy = eval_policy(store, canon, cam, "learned" if canon else "oracle-angle", tasks[1].language)

    def image_of(i):
        s = r.rows["step"][i]
        e, t = r.steps["episode"][s], r.steps["t"][s]
        imgs, _, _ = rerender_arrays(rr, tasks[1].file, r.episodes["demo"][e])
        with tasks[1].open() as f:
            o = f[f"data/{r.episodes['demo'][e]}/obs"]
            wr = o["eye_in_hand_rgb"][t][::-1]
            rec = o["agentview_rgb"][t][::-1]
        k = r.rows["copy"][i]
        return np.ascontiguousarray(imgs[k, t][::-1] if k else rec), wr  # copy k = rotations_deg[k] here

    rows = np.flatnonzero(r.row_task == 1)[:6]  # steps 13, 14 of task 1 at 0, 20, -30 deg
    check_consistent_rows_are_evals_front_end(r, policy, rows, image_of)


def test_recipe_flags_are_checked(store, demos):
    from savla_cli.infra.errors import UserError

    rr = hand_rerender(store, demos, [0.0, 20.0])
    canon = random_canon(store, plane_camera())
    with pytest.raises(UserError, match="--rerendered"):
        cache_features.run(store, demos, **KW, recipe="consistent")
    with pytest.raises(UserError, match="--recipe consistent"):
        cache_features.run(store, demos, **KW, rerendered=rr, canon=canon)
    with pytest.raises(UserError, match="--canon"):
        cache_features.run(store, demos, **KW, rerendered=rr, recipe="consistent")
    with pytest.raises(UserError, match="pick one"):
        cache_features.run(store, demos, **KW, rerendered=rr, augment_warped=1)
    with pytest.raises(UserError, match="--recipe"):
        cache_features.run(store, demos, **KW, recipe="nope")


def test_cli_cache_features(store, demos, capsys):
    from savla_cli.cli import main

    args = [
        "cache-features",
        "--demos",
        demos.id[:10],
        "--backbone",
        "tiny",
        "--c-ws",
        "0,0,0.9",
        "--data-dir",
        str(store.root),
        "--name",
        "feat",
    ]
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


def test_cli_rerendered_takes_its_demos_and_the_consistent_recipe(store, demos, capsys):
    from savla_cli.cli import main

    rr = hand_rerender(store, demos, [0.0, 15.0])
    base = [
        "cache-features",
        "--rerendered",
        rr.id[:10],
        "--backbone",
        "tiny",
        "--c-ws",
        "0,0,0.9",
        "--data-dir",
        str(store.root),
    ]
    try:
        main(base + ["--name", "rr"])
    except SystemExit as e:
        assert (e.code or 0) == 0
    assert "52 frames x 40 tokens" in capsys.readouterr().out
    feats = store.resolve("rr")
    assert feats.inputs["demos"] == demos.id and feats.inputs["rerendered"] == rr.id
    with pytest.raises(SystemExit) as e:
        main(base + ["--recipe", "consistent"])
    assert e.value.code == 2 and "--canon" in capsys.readouterr().err


def test_canon_feeds_the_canonical_view_and_stores_theta_hat(store, demos):
    from savla_cli.canon import Canonicalizer
    from savla_cli.canon.homography import warp
    from savla_cli.canon.scorer import save

    cam = plane_camera()
    import torch

    torch.manual_seed(0)
    model = Canonicalizer()
    canon = store.build(
        "fit-canon",
        version=1,
        kind="canon",
        params={"test": 1},
        inputs={},
        work=lambda tmp, ctx: save(model, tmp, {"agentview": cam}),
    )
    geometry = [{"c_ws": C_WS, "camera": cam.to_dict()}] * 2
    art = cache_features.run(store, demos, **dict(KW, c_ws=None, geometry=geometry, canon=canon))
    assert art.inputs["canon"] == canon.id
    r = FeatureReader(art.path)
    th = r.rows["theta_hat"]
    assert np.isfinite(th).all() and (r.rows["theta"] == 0).all()
    tasks = __import__("savla_cli.formats.demos", fromlist=["load_demos"]).load_demos(store, demos)
    with tasks[0].open() as f:
        o = f["data/demo_0/obs"]
        tp, wr = np.ascontiguousarray(o["agentview_rgb"][0][::-1]), o["eye_in_hand_rgb"][0][::-1]
    expect = float(model.theta_hat(tp, cam))
    assert abs(th[0] - expect) < 1e-5
    view = warp(tp, cam.homography(expect))
    tok = get_backbone("tiny").encode(view, wr, tasks[0].language).frame_tokens[0].numpy()
    assert np.allclose(r.frame_tokens([0])[0][0].astype(np.float32), tok, atol=2e-3)


@pytest.mark.slow
def test_consistent_recipe_on_a_real_rerender_is_evals_front_end(tmp_path):
    """Collect 1 demo in LIBERO, rerender it at 0 and 20 deg, cache consistent features: rows
    carry rerender's states/actions and the tokens eval's Policy computes from the same views."""
    import libero.libero  # noqa: F401  (a declared dependency: a missing install fails, never skips)
    from savla_cli.formats import demos as D
    from savla_cli.canon.homography import PlaneCamera
    from savla_cli.infra.store import Store
    from savla_cli.sim.env import task_geometry
    from stages import collect, rerender

    store = Store(tmp_path / "data")
    demos = collect.run(store, suite="libero_object", tasks=[3], demos_per_task=1, seed=0, image_size=32)
    rr = rerender.run(store, demos, rotations=[0.0, 20.0])
    (td,) = D.load_demos(store, demos)
    cam = PlaneCamera.from_dict(task_geometry(td, 32)["camera"])
    canon = random_canon(store, cam)
    art = cache_features.run(
        store,
        demos,
        backbone="tiny",
        rows_per_part=64,
        batch_size=8,
        progress=False,
        bench_batches=0,
        canon=canon,
        rerendered=rr,
        recipe="consistent",
    )
    r = FeatureReader(art.path)
    T = int(r.episodes["length"][0])
    assert len(r) == 2 * T and np.allclose(r.c_ws[0], cam.c_ws)
    assert art.metrics["rerender_action_max_dev"] <= 1e-12 and art.metrics["rerender_state_max_dev"] < 1e-4
    check_rows_match_rerender(r, rr, [td])
    imgs, _, _ = rerender_arrays(rr, td.file, "demo_0")
    policy = eval_policy(store, canon, r.camera(0), "learned", td.language)

    def image_of(i):
        t = r.steps["t"][r.rows["step"][i]]
        with td.open() as f:
            wr = f["data/demo_0/obs/eye_in_hand_rgb"][t][::-1]
        return np.ascontiguousarray(imgs[r.rows["copy"][i], t][::-1]), wr  # copy k = rotations_deg[k]

    rows = np.flatnonzero(r.rows["step"] == T // 2)  # a mid-episode frame at 0 and 20 deg
    check_consistent_rows_are_evals_front_end(r, policy, rows, image_of)
