"""The canonicalizer: plane homography and warp conventions, reference points, the scorer, fit-canon.

Fast tests use a synthetic camera over a procedurally textured plane, rendered exactly (no
resampling of a source image), so every geometric claim can be checked against ground truth.
Tests marked slow render LIBERO through `savla_cli.sim`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from savla_cli.canon import homography as G
from savla_cli.infra import trainstate
from savla_cli.canon import scorer as S
from savla_cli.geometry.rotations import rz


def look_at_camera(position=(0.9, 0.0, 0.65), target=(0.0, 0.0, 0.0), size=128, fovy_deg=45.0, plane_z=0.0):
    """A LIBERO-agentview-like camera: OpenCV axes, pixel centres at integers."""
    p, c = np.asarray(position, float), np.asarray(target, float)
    z = (c - p) / np.linalg.norm(c - p)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    f = 0.5 * size / math.tan(math.radians(fovy_deg) / 2)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    return G.PlaneCamera(
        K=K,
        R_wc=np.stack([x, y, z], 1),
        position=p,
        plane_z=plane_z,
        c_ws=np.array([c[0], c[1], plane_z]),
        width=size,
        height=size,
    )


class PlaneScene:
    """A textured support plane seen by `camera` at scene rotation theta, rendered analytically.

    The texture has a fixed orientation cue (planks, a 'robot' patch) shared by all layouts and
    per-layout blobs, so 'canonical' is learnable across layouts as it is in LIBERO."""

    def __init__(self, camera: G.PlaneCamera, layout: int = 0):
        rng = np.random.default_rng(layout)
        self.camera = camera
        self.blobs = rng.uniform(-0.35, 0.35, (6, 2)), rng.uniform(0, 1, (6, 3))

    def texture(self, q: np.ndarray) -> np.ndarray:
        """RGB in [0, 1] at plane coordinates q (..., 2) relative to c_ws."""
        x, y = q[..., 0], q[..., 1]
        planks = 0.5 + 0.25 * np.sin(2 * np.pi * x / 0.12) + 0.1 * np.sin(2 * np.pi * (x + 0.3 * y) / 0.05)
        rgb = np.stack([0.6 * planks, 0.45 * planks, 0.3 * planks + 0.1], -1)
        robot = np.exp(-(((x + 0.45) / 0.12) ** 2 + ((y - 0.05) / 0.06) ** 2))[..., None]  # fixed, off-centre
        rgb = rgb * (1 - robot) + robot * np.array([0.9, 0.9, 0.95])
        centres, colours = self.blobs
        for cc, col in zip(centres, colours):
            w = np.exp(-np.sum((q - cc) ** 2, -1) / 0.03**2)[..., None]
            rgb = rgb * (1 - w) + w * col
        return np.clip(rgb, 0, 1)

    def render(self, theta: float, supersample: int = 2) -> np.ndarray:
        """Upright uint8 image at scene rotation theta (radians): a plane point q appears where the
        canonical camera sees Rz(theta) q."""
        cam, s = self.camera, supersample
        off = (np.arange(s) + 0.5) / s - 0.5
        acc = 0.0
        for dv in off:
            for du in off:
                X = cam.back_project(cam.pixel_grid() + np.array([du, dv]))
                q = ((X - cam.c_ws) @ rz(-theta).T)[..., :2]  # the canonical plane point seen here
                acc = acc + np.nan_to_num(self.texture(q))
        return np.round(255 * acc / s**2).astype(np.uint8)


@pytest.fixture(scope="module")
def cam():
    return look_at_camera()


def _normalized(H):
    return H / H[..., 2:3, 2:3]


# --- geometry ----------------------------------------------------------------------------------


def test_h0_is_identity_and_h_composes_like_rotations(cam):
    np.testing.assert_allclose(_normalized(cam.homography(0.0)), np.eye(3), atol=1e-12)
    rng = np.random.default_rng(0)
    for a, b in rng.uniform(-math.pi, math.pi, (10, 2)):
        np.testing.assert_allclose(
            _normalized(cam.homography(a) @ cam.homography(b)), _normalized(cam.homography(a + b)), atol=1e-9
        )
        np.testing.assert_allclose(
            _normalized(np.linalg.inv(cam.homography(a))), _normalized(cam.homography(-a)), atol=1e-9
        )
    # batched over theta
    assert cam.homography(np.zeros((4, 2))).shape == (4, 2, 3, 3)


def test_h_maps_plane_points_to_their_rotated_images(cam):
    """u_theta ~ H(theta) u_0, with the scene rotated counter-clockwise about +z through c_ws."""
    rng = np.random.default_rng(1)
    X = np.c_[rng.uniform(-0.4, 0.4, (50, 2)), np.zeros(50)] + cam.c_ws
    u0 = cam.project(X)
    for theta in np.radians([-45, -30, -5, 10, 30, 90]):
        u_t = cam.project(cam.c_ws + (X - cam.c_ws) @ rz(theta).T)
        h = np.c_[u0, np.ones(len(u0))] @ cam.homography(theta).T
        assert (h[:, 2] > 0).all()  # natural scale: w > 0 on visible plane points
        np.testing.assert_allclose(h[:, :2] / h[:, 2:], u_t, atol=1e-8)
    # counter-clockwise seen from above: a point on +x goes toward +y
    np.testing.assert_allclose(cam.c_ws + np.array([0.1, 0, 0]) @ rz(math.pi / 2).T, cam.c_ws + [0, 0.1, 0], atol=1e-12)


def test_warp_maps_a_rotated_view_back_to_canonical_and_torch_matches_cv2(cam):
    scene = PlaneScene(cam)
    x0 = scene.render(0.0).astype(float)
    for theta in np.radians([-30, -15, 15, 30]):
        xt = scene.render(theta)
        back = G.warp(xt, cam.homography(theta)).astype(float)
        inside = G.warp(np.full(xt.shape[:2], 255, np.uint8), cam.homography(theta)) == 255
        err = np.abs(back - x0)[inside].mean()
        wrong = np.abs(G.warp(xt, cam.homography(-theta)).astype(float) - x0)[inside].mean()
        assert err < 4.0 and wrong > 4 * err, (err, wrong)
        # warp(x_0, H(theta)^-1) synthesises x_theta
        synth = G.warp(scene.render(0.0), np.linalg.inv(cam.homography(theta))).astype(float)
        ok = G.warp(np.full(xt.shape[:2], 255, np.uint8), np.linalg.inv(cam.homography(theta))) == 255
        assert np.abs(synth - xt)[ok].mean() < 4.0
        # torch grid_sample (align_corners=False, integer pixel centres) == cv2 WARP_INVERSE_MAP, up to
        # cv2's 1/32-pixel fixed-point weights (a half-pixel slip would cost tens of levels here)
        xt_t = torch.from_numpy(xt).permute(2, 0, 1)[None].double()
        tw = G.warp_torch(xt_t, torch.from_numpy(cam.homography(theta))[None])[0].permute(1, 2, 0).numpy()
        diff = np.abs(tw - G.warp(xt.astype(np.float64), cam.homography(theta)))[inside]
        assert diff.mean() < 0.3 and diff.max() < 2.0, (diff.mean(), diff.max())  # half a pixel off: 5 | 49


def test_resized_camera_is_the_same_geometry_at_another_size(cam):
    small = cam.resized(48)
    X = np.array([[0.1, -0.2, 0.0], [-0.3, 0.25, 0.0]])
    np.testing.assert_allclose(small.project(X), (cam.project(X) + 0.5) * 48 / 128 - 0.5, atol=1e-9)
    np.testing.assert_allclose(small.back_project(small.project(X)), X, atol=1e-9)


def test_patch_centres_follow_the_backbone_grid():
    c = G.patch_centres((128, 128), 224, 14)
    assert c.shape == (256, 2)
    # first patch: input pixels 0..13 -> centre 7 input-pixel edges -> 7*128/224 - 0.5 image pixels
    np.testing.assert_allclose(c[0], [7 * 128 / 224 - 0.5] * 2)
    np.testing.assert_allclose(c[1] - c[0], [14 * 128 / 224, 0])  # row-major: u advances first
    np.testing.assert_allclose(c[16] - c[0], [0, 14 * 128 / 224])
    np.testing.assert_allclose(c.mean(0), [63.5, 63.5])  # symmetric grid about the image centre
    cropped = G.patch_centres((128, 128), 112, 14, crop=(6.4, 6.4, 115.2, 115.2))  # a 0.9 centre crop
    np.testing.assert_allclose(cropped.mean(0), [63.5, 63.5])
    assert np.ptp(cropped[:, 0]) < np.ptp(G.patch_centres((128, 128), 112, 14)[:, 0])


def test_reference_points_land_on_the_plane_within_a_pixel_footprint(cam):
    rng = np.random.default_rng(2)
    X = np.c_[rng.uniform(-0.4, 0.4, (40, 2)), np.zeros(40)] + cam.c_ws
    uv = np.rint(cam.project(X))  # the pixel each known plane point falls in
    xi0 = G.reference_points(cam, uv)
    assert np.abs(xi0[:, 2]).max() < 1e-12
    footprint = np.linalg.norm(cam.back_project(uv + [1, 0]) - cam.back_project(uv), axis=1) + np.linalg.norm(
        cam.back_project(uv + [0, 1]) - cam.back_project(uv), axis=1
    )
    assert (np.linalg.norm(xi0 - (X - cam.c_ws), axis=1) < footprint).all()
    # Eq. anchors: xi(theta) = Rz(theta) xi0, batched over theta
    th = np.array([0.3, -1.0])
    xi = G.rotate_reference_points(xi0, th)
    assert xi.shape == (2, 40, 3)
    np.testing.assert_allclose(xi[1], xi0 @ rz(-1.0).T, atol=1e-12)
    # a ray above the horizon has no plane point: the zero vector
    up = look_at_camera(position=(0.9, 0, 0.3), target=(0, 0, 0.25))
    assert np.all(G.reference_points(up, np.array([[63.5, 0.0]])) == 0)


def test_disk_mask_is_rotation_invariant(cam):
    r = G.max_disk_radius(cam)
    assert 0.2 < r < 2
    m = G.plane_disk_mask(cam, r)
    for theta in (0.7, 2.5):  # the disk's image maps into itself: all of it is sampled in view
        H = cam.homography(theta)
        uv = cam.pixel_grid()[m]
        h = np.c_[uv, np.ones(len(uv))] @ H.T
        src = h[:, :2] / h[:, 2:]
        assert (src >= -0.5).all() and (src <= 127.5).all()


# --- the scorer --------------------------------------------------------------------------------


def test_scorer_has_the_papers_0_09_m_parameters():
    s = S.Scorer()
    n = S.count_params(s)
    conv = sum(p.numel() for k, p in s.named_parameters() if k.startswith("features"))
    print(f"scorer parameters: {n:,} (conv + BN {conv:,}, head {n - conv})")
    assert conv == 93_696  # the equi_gr00t canonicalizer's conv layers (docs/facts.md, "Equivariant canonicalizer")
    assert abs(n - 90_000) / 90_000 < 0.10


def test_circular_mean_is_exact_for_one_hot_and_smooth_for_von_mises():
    th = S.candidate_thetas(8)
    for k in range(8):
        p = torch.zeros(8, dtype=torch.float64)
        p[k] = 1
        assert abs(float(S.wrap(S.circular_mean(p, th) - th[k]))) < 1e-12
    # Why 8 candidates can give a continuous estimate: with p_k ~ exp(kappa cos(theta - theta_k))
    # only harmonics 1, -7, 9, ... survive the sum over candidates, so the mean tracks theta.
    theta = torch.linspace(-math.pi, math.pi, 73, dtype=torch.float64)
    for kappa, tol in ((1.0, 1e-3), (3.0, 0.1), (5.0, 1.0)):  # max error in degrees
        p = torch.softmax(kappa * torch.cos(theta[:, None] - th[None]), -1)
        err = S.wrap(S.circular_mean(p, th) - theta).abs().max()
        assert float(err) < math.radians(tol), (kappa, math.degrees(float(err)))
    p = torch.softmax(30 * torch.cos(theta[:, None] - th[None]), -1)  # too peaked: snaps to candidates
    assert float(S.wrap(S.circular_mean(p, th) - theta).abs().max()) > math.radians(10)


def test_fit_gain_recovers_a_shrinkage():
    true = np.radians(np.linspace(-45, 45, 12))
    assert S.fit_gain(0.8 * true, true) == pytest.approx(1.25)


def _synthetic_frames(cam, n_layouts, size, thetas=None):
    imgs, ts = [], []
    for i in range(n_layouts):
        scene = PlaneScene(cam, layout=i)
        t = 0.0 if thetas is None else thetas[i]
        imgs.append(scene.render(t, supersample=1))
        ts.append(t)
    return S.prepare(np.stack(imgs), size), np.array(ts)


def test_short_training_on_synthetic_warps_beats_chance(cam):
    """Trained on warps of canonical frames only, the scorer estimates rendered rotations of unseen
    layouts. With the disk refinement: the paper's unmasked recipe learns the black wedges that
    warp(x, H(D)^-1) leaves and fails on renders, which have none (about 85 deg here, measured)."""
    torch.manual_seed(0)
    cfg = S.CanonConfig(image_size=32, steps=100, batch=16, lr=1e-3, disk=0.95)
    model = S.Canonicalizer(cfg)
    frames, _ = _synthetic_frames(cam, 12, 32)
    rng = np.random.default_rng(5)
    test_theta = rng.uniform(-math.pi, math.pi, 16)
    test = np.stack([PlaneScene(cam, layout=100 + i).render(t, supersample=1) for i, t in enumerate(test_theta)])

    def err_deg():
        return float(np.degrees(np.abs(S.wrap(model.theta_hat(test, cam) - test_theta))).mean())

    before = err_deg()
    losses = S.train(model, frames, [cam], np.zeros(len(frames), int), seed=0)
    after = err_deg()
    print(
        f"synthetic: mean abs error {before:.1f} -> {after:.1f} deg (chance 90), loss {losses[0]:.3f} -> "
        f"{np.mean(losses[-10:]):.3f}"
    )
    assert after < 25.0 and after < before / 2
    model.config.passes = 2  # re-centred candidates, same weights
    assert err_deg() < 25.0


def test_training_interrupted_and_resumed_gives_the_uninterrupted_weights(cam, tmp_path):
    """fit-canon's resume: a run stopped after its step-4 save and resumed from the file ends with
    the uninterrupted run's weights, BatchNorm statistics and per-step losses, and with pairs in
    the batches (both generators' draws resume where they stopped)."""
    cfg = S.CanonConfig(image_size=32, steps=6, batch=4, lr=1e-3)
    rng = np.random.default_rng(7)
    delta = rng.uniform(-math.pi, math.pi, 6)
    x0, _ = _synthetic_frames(cam, 6, 32)
    xd, _ = _synthetic_frames(cam, 6, 32, thetas=delta)
    pairs = {"x0": x0, "xd": xd, "delta": delta, "camera": np.zeros(6, int)}
    args = (x0, [cam], np.zeros(6, int))

    whole = S.Canonicalizer(cfg)
    want = S.train(whole, *args, seed=3, pairs=pairs)

    class Stop(Exception):
        pass

    def stop_at_5(step, loss, stats):
        if step == 4:
            raise Stop

    path = tmp_path / "resume.safetensors"
    with pytest.raises(Stop):
        S.train(S.Canonicalizer(cfg), *args, seed=3, pairs=pairs, resume_path=path, save_every=2, on_step=stop_at_5)
    assert trainstate.load(path)["step"] == 4
    resumed = S.Canonicalizer(cfg)
    got = S.train(resumed, *args, seed=3, pairs=pairs, resume_path=path, save_every=2)
    assert got == want
    for k, v in whole.scorer.state_dict().items():
        torch.testing.assert_close(resumed.scorer.state_dict()[k], v, rtol=0, atol=0)


def test_training_on_rendered_pairs_needs_no_disk(cam):
    """Not the paper: pairs (canonical frame, its render at a known rotation) in place of warps.
    Renders have no black wedges, so the unmasked scorer learns the scene, not the border, and
    estimates rotations of unseen layouts (the paper's unmasked recipe on warps: ~85 deg here)."""
    torch.manual_seed(0)
    cfg = S.CanonConfig(image_size=32, steps=100, batch=16, lr=1e-3)
    model = S.Canonicalizer(cfg)
    rng = np.random.default_rng(7)
    delta = rng.uniform(-math.pi, math.pi, 24)
    x0, _ = _synthetic_frames(cam, 24, 32)
    xd, _ = _synthetic_frames(cam, 24, 32, thetas=delta)
    pairs = {"x0": x0, "xd": xd, "delta": delta, "camera": np.zeros(24, int)}
    test_theta = rng.uniform(-math.pi, math.pi, 16)
    test = np.stack([PlaneScene(cam, layout=100 + i).render(t, supersample=1) for i, t in enumerate(test_theta)])

    def err_deg():
        return float(np.degrees(np.abs(S.wrap(model.theta_hat(test, cam) - test_theta))).mean())

    before = err_deg()
    S.train(model, x0, [cam], np.zeros(len(x0), int), seed=0, pairs=pairs, pair_frac=1.0)
    after = err_deg()
    print(f"rendered pairs: mean abs error {before:.1f} -> {after:.1f} deg (chance 90)")
    assert after < 25.0 and after < before / 2


def test_theta_hat_api_shapes_and_canonical_view(cam):
    model = S.Canonicalizer(S.CanonConfig(image_size=32))
    img = PlaneScene(cam).render(0.2, supersample=1)
    t1 = model.theta_hat(img, cam)
    tb = model.theta_hat(np.stack([img, img]), cam)
    assert np.ndim(t1) == 0 and tb.shape == (2,) and abs(tb[0] - t1) < 1e-5
    view = model.canonical_view(img, 0.2, cam)
    assert view.shape == img.shape and view.dtype == np.uint8
    with pytest.raises(ValueError, match="pass camera.resized"):
        model.theta_hat(img[:64, :64], cam)


def test_save_load_round_trip(tmp_path, cam):
    model = S.Canonicalizer(S.CanonConfig(image_size=32), gain=1.1)
    S.save(model, tmp_path, {"libero_object/0": cam}, {"1": 1.1, "2": 0.97})
    m2, cams = S.load(tmp_path)
    img = PlaneScene(cam).render(0.3, supersample=1)
    assert m2.gain == 1.1 and m2.config == model.config
    np.testing.assert_allclose(cams["libero_object/0"].K, cam.K)
    model.eval()
    assert abs(m2.theta_hat(img, cam) - model.theta_hat(img, cam)) < 1e-6
    m3, _ = S.load(tmp_path, passes=2)
    assert m3.gain == 0.97 and m3.config.passes == 2


# --- the stage -----------------------------------------------------------------------------------


class SyntheticViews:
    """fit-canon's Views over PlaneScene: layouts ('cal', i) / ('eval', i) are distinct seeds."""

    def __init__(self, cam):
        self.cam = cam
        self.renders = 0

    def cameras(self, tasks):
        return [self.cam] * len(tasks)

    def eval_camera(self):
        return self.cam

    def render(self, layout, theta_deg):
        self.renders += 1
        seed = (1000 if layout[0] == "cal" else 2000) + layout[1]
        return PlaneScene(self.cam, layout=seed).render(math.radians(theta_deg), supersample=1)


def _tiny_demos(store, tmp_path, cam):
    """A demos artifact whose third-person frames are synthetic canonical renders (bottom-up)."""
    from savla_cli.formats import demos as D

    def work(tmp, ctx):
        path = tmp / "task_demo.hdf5"
        info = {"problem_name": "p", "language_instruction": "pick up the soup"}
        with D.LiberoFileWriter(
            path,
            env_name="x",
            problem_info=info,
            bddl_file_name="libero_object/a.bddl",
            bddl_file_content="",
            env_args={},
        ) as w:
            for d in range(2):
                imgs = np.stack([PlaneScene(cam, layout=10 * d + t).render(0.0, supersample=1) for t in range(4)])
                n = len(imgs)
                w.add_demo(
                    f"demo_{d}",
                    obs={
                        "agentview_rgb": imgs[:, ::-1],
                        "eye_in_hand_rgb": imgs[:, ::-1],
                        "ee_pos": np.zeros((n, 3)),
                        "ee_ori": np.zeros((n, 3)),
                        "ee_states": np.zeros((n, 6)),
                        "gripper_states": np.zeros((n, 2)),
                        "joint_states": np.zeros((n, 7)),
                    },
                    actions=np.zeros((n, 7)),
                    states=np.zeros((n, 5)),
                )
        info = D.validate_demo_file(path)
        D.write_demos_index(tmp, [D.task_entry(info, path.name, suite="libero_object", task_index=0)])
        return {}

    return store.build("import-demos", version=1, kind="demos", params={"t": 1}, inputs={}, work=work)


def test_fit_canon_stage_writes_weights_report_and_plot(store, tmp_path, cam):
    from stages import fit_canon

    demos = _tiny_demos(store, tmp_path, cam)
    views = SyntheticViews(cam)
    cfg = S.CanonConfig(image_size=32, steps=4, batch=4)
    steps = []
    art = fit_canon.run(
        store, demos, config=cfg, n_cal=6, n_eval=1, views=views, on_step=lambda s, loss, st: steps.append(loss)
    )
    assert len(steps) == 4 and not art.cached
    for f in ("weights.safetensors", "canon.json", "accuracy.png", "metrics.json"):
        assert art.file(f).is_file(), f
    m = art.metrics
    assert m["params"] == 93_825 and m["frames"] == 8
    rep = m["report"]
    assert set(rep["passes"]) == {"1", "2"}
    angles = [r["true_deg"] for r in rep["passes"]["1"]["per_angle"]]
    assert set(range(-45, 50, 5)) | set(range(-180, 180, 30)) == set(angles) and angles == sorted(angles)
    for key in ("pm30", "pm45", "circle"):
        for stage in ("raw", "cal"):
            assert set(rep["passes"]["1"]["summary"][key][stage]) == {"mean_abs_deg", "max_abs_deg"}
    assert views.renders == 6 + 28
    cal = rep["calibration"]  # the gain is fitted over the evaluation range -30..30 by default
    assert cal["range_deg"] == [-30.0, 30.0] and len(cal["angles_deg"]) == 6
    assert max(map(abs, cal["angles_deg"])) <= 30.0
    model, cams = S.load(art.path)
    assert model.gain == rep["passes"]["1"]["gain"] and "libero_object/0" in cams
    again = fit_canon.run(store, demos, config=cfg, n_cal=6, n_eval=1, views=views)
    assert again.cached and again.id == art.id


def test_fit_canon_killed_mid_training_resumes_to_the_uninterrupted_weights(store, tmp_path, cam, monkeypatch):
    """The stage saves its training state every SAVE_EVERY steps (here 5): a build stopped at
    step 7 resumes at 5 and lands the uninterrupted build's id and weights, without the state file."""
    from savla_cli.infra.store import Store
    from stages import fit_canon

    monkeypatch.setattr(fit_canon, "SAVE_EVERY", 5)
    cfg = S.CanonConfig(image_size=32, steps=8, batch=2)
    kw = dict(config=cfg, n_cal=2, n_eval=1, views=SyntheticViews(cam))
    whole = fit_canon.run(Store(tmp_path / "whole"), _tiny_demos(Store(tmp_path / "whole"), tmp_path / "w", cam), **kw)

    class Killed(Exception):
        pass

    def kill_at_7(step, loss, stats):
        if step == 7:
            raise Killed

    demos = _tiny_demos(store, tmp_path, cam)
    with pytest.raises(Killed):
        fit_canon.run(store, demos, on_step=kill_at_7, **kw)
    seen = []
    art = fit_canon.run(store, demos, on_step=lambda s, loss, st: seen.append(s), **kw)
    assert seen == [5, 6, 7] and art.id == whole.id
    assert not art.file(fit_canon.RESUME).exists() and fit_canon.RESUME not in art.manifest["files"]
    assert art.file("weights.safetensors").read_bytes() == whole.file("weights.safetensors").read_bytes()


def _tiny_rerender(store, demos, cam, max_deg=40.0):
    """A random-angle rerender artifact (stages/rerender.py's layout) of _tiny_demos: each frame
    "re-rendered" by PlaneScene at its own rerender.frame_angle."""
    import json

    import h5py

    from savla_cli.formats import demos as D
    from stages.rerender import frame_angle

    def work(tmp, ctx):
        (tmp / "tasks").mkdir()
        (td,) = D.load_demos(store, demos)
        with h5py.File(tmp / "tasks/t_rerender.hdf5", "w") as f:
            for d in range(2):
                deg = np.array([frame_angle(0, td.file.name, f"demo_{d}", t, max_deg) for t in range(4)])
                imgs = np.stack(
                    [
                        PlaneScene(cam, layout=10 * d + t).render(math.radians(a), supersample=1)
                        for t, a in enumerate(deg)
                    ]
                )
                g = f.create_group(f"data/demo_{d}")
                g["agentview_rgb"], g["theta_deg"] = imgs[None, :, ::-1], deg[None]
        (tmp / "index.json").write_text(
            json.dumps(
                {
                    "kind": "rerender",
                    "parent": demos.id,
                    "rotations_deg": [],
                    "mode": "random",
                    "random_deg": max_deg,
                    "seed": 0,
                    "tasks": [{"file": "tasks/t_rerender.hdf5", "source": td.file.name, "demos": ["demo_0", "demo_1"]}],
                }
            )
        )
        return {}

    return store.build("rerender", version=1, kind="rerender", params={"t": 1}, inputs={"demos": demos}, work=work)


def test_fit_canon_trains_on_rendered_pairs_when_given(store, tmp_path, cam):
    from savla_cli.formats import demos as D
    from savla_cli.infra.errors import UserError
    from stages import fit_canon
    from stages.rerender import frame_angle

    demos = _tiny_demos(store, tmp_path, cam)
    rr = _tiny_rerender(store, demos, cam)
    tasks = D.load_demos(store, demos)
    pairs = fit_canon.rendered_pairs(tasks, rr, 100, 32)
    assert len(pairs["x0"]) == 8 and (pairs["camera"] == 0).all()
    want = [math.radians(frame_angle(0, tasks[0].file.name, f"demo_{d}", t, 40.0)) for d in range(2) for t in range(4)]
    np.testing.assert_allclose(pairs["delta"], want, rtol=0, atol=1e-12)
    render = PlaneScene(cam, layout=11).render(pairs["delta"][5], supersample=1)  # demo_1, t = 1
    np.testing.assert_array_equal(pairs["xd"][5], S.prepare(render[None], 32)[0])
    np.testing.assert_array_equal(
        pairs["x0"][5], S.prepare(PlaneScene(cam, layout=11).render(0.0, supersample=1)[None], 32)[0]
    )
    cfg = S.CanonConfig(image_size=32, steps=3, batch=4)
    art = fit_canon.run(store, demos, config=cfg, n_cal=2, n_eval=1, views=SyntheticViews(cam), rendered=rr)
    assert art.metrics["rendered_pairs"] == 8 and art.params["rendered_frac"] == 0.5
    assert art.inputs["rendered"] == rr.id
    paper = fit_canon.run(store, demos, config=cfg, n_cal=2, n_eval=1, views=SyntheticViews(cam))
    assert "rendered_frac" not in paper.params and paper.id != art.id and paper.metrics["rendered_pairs"] == 0
    with pytest.raises(UserError, match="--rendered: .* not a rerender"):
        fit_canon.run(store, demos, config=cfg, views=SyntheticViews(cam), rendered=demos)
    with pytest.raises(UserError, match="--rendered-frac"):
        fit_canon.run(store, demos, config=cfg, views=SyntheticViews(cam), rendered=rr, rendered_frac=0.0)


def test_fit_canon_cli_rejects_a_bad_reference(tmp_path, capsys):
    from savla_cli.cli import main

    with pytest.raises(SystemExit) as e:
        main(["fit-canon", "--demos", "nope", "--data-dir", str(tmp_path / "data")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --demos") and "\n" not in err
    with pytest.raises(SystemExit) as e:
        main(["fit-canon", "--demos", "nope", "--threads", "0", "--data-dir", str(tmp_path / "data")])
    assert e.value.code == 2 and capsys.readouterr().err.startswith("error: --threads")


def test_fit_canon_rejects_out_of_range_eval_task(store, tmp_path, cam):
    from savla_cli.infra.errors import UserError
    from stages import fit_canon

    demos = _tiny_demos(store, tmp_path, cam)
    with pytest.raises(UserError, match="--eval-task"):
        fit_canon.run(store, demos, eval_task=3, views=SyntheticViews(cam))
    with pytest.raises(UserError, match="--cal-deg"):
        fit_canon.run(store, demos, cal_deg=0.0, views=SyntheticViews(cam))


def test_calibration_range_sets_the_angles_and_the_identity(store, tmp_path, cam):
    """A wider --cal-deg draws wider calibration angles (same seed: the same draws, scaled) and is
    part of the artifact's identity."""
    from stages import fit_canon

    demos = _tiny_demos(store, tmp_path, cam)
    cfg = S.CanonConfig(image_size=32, steps=2, batch=4)
    a = fit_canon.run(store, demos, config=cfg, n_cal=4, n_eval=1, views=SyntheticViews(cam))
    b = fit_canon.run(store, demos, config=cfg, n_cal=4, n_eval=1, views=SyntheticViews(cam), cal_deg=60.0)
    assert a.id != b.id and b.params["cal_deg"] == 60.0
    ca, cb = a.metrics["report"]["calibration"], b.metrics["report"]["calibration"]
    assert cb["range_deg"] == [-60.0, 60.0]
    np.testing.assert_allclose(np.array(cb["angles_deg"]), 2 * np.array(ca["angles_deg"]), atol=2e-3)


# --- LIBERO renders (slow) -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def object_env():
    import libero.libero  # noqa: F401  (a declared dependency: a missing install fails, never skips)
    from savla_cli.sim import make_env

    env = make_env("libero_object", 0, init_state=0)
    yield env
    env.close()


def _render_at(env, theta_deg):
    """agentview at scene rotation theta, the canonical camera pose restored afterwards."""
    from savla_cli.sim.rotation import RotatedScene

    RotatedScene(env, theta_deg)
    img = env.render("agentview")
    RotatedScene(env, 0.0)
    return img


def _plane_pixels(env, cam):
    """Upright (H, W) bool: pixels whose rendered depth is the support plane's (floor, not objects),
    and the rendered world point of each pixel."""
    _, depth = env.sim.render(camera_name="agentview", width=cam.width, height=cam.height, depth=True)
    m = env.sim.model
    near, far = m.vis.map.znear * m.stat.extent, m.vis.map.zfar * m.stat.extent
    z = near / (1 - depth[::-1] * (1 - near / far))  # metric depth along the optical axis
    uv = cam.pixel_grid()
    rays = np.concatenate([uv, np.ones_like(uv[..., :1])], -1) @ np.linalg.inv(cam.K).T  # z = 1
    X = cam.position + (rays * z[..., None]) @ cam.R_wc.T
    return np.abs(X[..., 2] - cam.plane_z) < 0.003, X


@pytest.mark.slow
def test_homography_warp_beats_naive_rotation_on_libero_renders(object_env):
    import cv2

    env = object_env
    env.reset(0)
    cam = G.PlaneCamera.from_geometry(env.camera_geometry())
    x0 = _render_at(env, 0.0).astype(float)
    floor, _ = _plane_pixels(env, cam)
    full = np.full(x0.shape[:2], 255, np.uint8)
    for theta in (-30.0, -15.0, 15.0, 30.0):
        xt = _render_at(env, theta)
        H = cam.homography(math.radians(theta))
        ok = floor & (G.warp(full, H) == 255)
        e_warp = np.abs(G.warp(xt, H).astype(float) - x0)[ok].mean()
        e_naive = []
        for sign in (1, -1):  # an in-plane rotation about the image centre, either direction
            A = cv2.getRotationMatrix2D(((x0.shape[1] - 1) / 2, (x0.shape[0] - 1) / 2), sign * theta, 1.0)
            okr = floor & (cv2.warpAffine(full, A, full.shape[::-1]) == 255)
            e_naive.append(np.abs(cv2.warpAffine(xt, A, full.shape[::-1]).astype(float) - x0)[okr].mean())
        print(
            f"theta {theta:+.0f}: floor mean abs error, homography warp {e_warp:.2f} vs best naive rotation "
            f"{min(e_naive):.2f}"
        )
        assert e_warp < 0.6 * min(e_naive)


@pytest.mark.slow
def test_reference_points_match_rendered_plane_points(object_env):
    """Back-projected patch centres vs the renderer's depth on floor pixels: the plane depth that
    the geometry predicts at an integer pixel centre is the depth MuJoCo rendered there. A half-pixel
    slip of the convention moves the plane point by a sizeable part of a pixel footprint."""
    env = object_env
    env.reset(0)
    cam = G.PlaneCamera.from_geometry(env.camera_geometry())
    floor, X = _plane_pixels(env, cam)
    centres = G.patch_centres((cam.width, cam.height), 224, 14)
    px = np.rint(centres).astype(int)
    keep = floor[px[:, 1], px[:, 0]]
    assert keep.sum() > 50
    uv = px[keep].astype(float)
    truth = X[px[keep, 1], px[keep, 0]] - cam.c_ws

    def ratio(offset):
        xi0 = G.reference_points(cam, uv + offset)
        foot = np.linalg.norm(cam.back_project(uv + [1, 0]) - cam.back_project(uv), axis=1)
        return np.linalg.norm(xi0 - truth, axis=1) / foot

    ok, slipped = ratio(0.0), ratio(np.array([0.0, 0.5]))
    print(
        f"reference points vs rendered floor: error / pixel footprint median {np.median(ok):.3f}, max "
        f"{ok.max():.3f}; with a half-pixel slip median {np.median(slipped):.3f}"
    )
    assert ok.max() < 0.25 and np.median(slipped) > 0.3
