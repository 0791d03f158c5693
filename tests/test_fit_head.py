"""`fit-head`: trains both heads on tiny cached features, resumes to the identical result, and
keeps DistributedDataParallel ranks in lockstep."""

from __future__ import annotations

import os
import socket

import numpy as np
import pytest
import torch

from conftest import make_official_file, plane_camera
from savla_cli.infra.errors import UserError
from savla_cli.formats.features import FeatureReader
from savla_cli.policy.heads_io import load_head
from stages import cache_features, fit_head, import_demos
from savla_cli.train.data import TrainingData, fit_normalizer, holdout
from savla_cli.train.validation import Validator

from evalkit import C_WS, TINY  # the tiny head config and scene origin the test stages share


@pytest.fixture
def features(store, tmp_path):
    d = tmp_path / "official"
    d.mkdir()
    demos = import_demos.run(store, [make_official_file(d / "a_demo.hdf5", demos=2, steps=6, seed=1)])
    geometry = [{"c_ws": C_WS, "camera": plane_camera(16, C_WS).to_dict()}]
    return cache_features.run(
        store, demos, backbone="tiny", geometry=geometry, rows_per_part=8, batch_size=4, progress=False, bench_batches=1
    )


@pytest.mark.parametrize("kind", ["savla", "groot"])
def test_fit_head_trains_writes_checkpoints_and_is_cached(store, features, kind):
    tc = fit_head.TrainConfig(steps=60, batch=8, lr=3e-3, checkpoints=[10], log_every=10, save_every=10)
    art = fit_head.run(store, features, head=kind, config=TINY, train_config=tc, progress=False)
    m = art.metrics
    assert m["head"] == kind and m["steps"] == 60 and len(m["loss_curve"]) == 6
    losses = [v for _, v in m["loss_curve"]]
    assert np.mean(losses[-2:]) < 0.95 * losses[0]  # it learns something (random demo actions: a high floor)
    assert 0 < m["compute_fraction"] <= 1
    assert m["checkpoints"] == ["step_0000010", "step_0000060"]
    assert (art.path / "loss.png").stat().st_size > 0 and not (art.path / fit_head.RESUME).exists()
    head, meta, norm = load_head(art.path)
    assert meta["head"] == kind and meta["features"] == features.id and meta["backbone"]["name"] == "tiny"
    assert meta["image_size"] == 16
    again = fit_head.run(store, features, head=kind, config=TINY, train_config=tc, progress=False)
    assert again.cached and again.id == art.id
    from stages.evaluate import head_folder

    early, _, _ = load_head(head_folder(art, 10))  # what eval --checkpoint 10 runs
    assert not torch.equal(_weights(early), _weights(head))
    with pytest.raises(UserError, match=r"no checkpoint at step 11; it has \[10, 60\]"):
        head_folder(art, 11)


def test_savla_training_batches_carry_reference_points(features):
    r = FeatureReader(features.path)
    data = TrainingData(r, "savla", fit_normalizer(r, "savla"))
    b = data.batch(np.arange(4), horizon=4)
    tp = data.tp_index
    assert b["c_vec"].shape == (4, r.layout.n_tokens, 3)
    assert b["c_vec"][:, tp].abs().sum() > 0  # third-person tokens carry xi0 (theta_hat = 0 here)
    others = np.setdiff1d(np.arange(r.layout.n_tokens), tp)
    assert b["c_vec"][:, others].abs().sum() == 0  # wrist and language tokens carry the zero vector
    assert torch.allclose(b["c_vec"][0, tp, 2], torch.zeros(len(tp)))  # on the plane: z relative to c_ws is 0


def _weights(head) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in head.parameters()])


def test_resumed_training_equals_uninterrupted(store, features, tmp_path):
    r = FeatureReader(features.path)
    cfg = fit_head.head_config(r, TINY)
    (tmp_path / "a").mkdir()
    full = fit_head.train(
        r, "savla", cfg, fit_head.TrainConfig(steps=12, batch=4, save_every=4), tmp_path / "a", progress=False
    )
    out = tmp_path / "b"
    out.mkdir()

    def interrupt(step, loss):
        if step == 10:  # between resume states: steps 9-10 are lost and redone
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_head.train(
            r,
            "savla",
            cfg,
            fit_head.TrainConfig(steps=12, batch=4, save_every=4),
            out,
            progress=False,
            on_step=interrupt,
        )
    resumed = fit_head.train(
        r, "savla", cfg, fit_head.TrainConfig(steps=12, batch=4, save_every=4), out, progress=False
    )
    assert resumed["state"]["step"] == 12
    assert torch.equal(_weights(full["head"]), _weights(resumed["head"]))
    # the loss-curve point of the interrupted window (steps 1-10: 1-8 before the step-8 resume
    # state, 9-10 redone) averages the same per-step losses as the uninterrupted run's
    assert [s for s, _ in full["state"]["losses"]] == [10, 12]
    assert resumed["state"]["losses"] == full["state"]["losses"]


class _Payload:
    """Unpickling this runs code: it creates the file `marker` (a stand-in for any payload)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_pickle_as_resume_state_is_refused_and_never_run(features, tmp_path):
    """A resume state arrives from elsewhere (an in-flight export, `savla import`): a pickle in its
    place must not run when the next fit-head resumes (savla before trainstate ran it)."""
    r = FeatureReader(features.path)
    cfg = fit_head.head_config(r, TINY)
    marker = tmp_path / "payload-ran"
    torch.save({"model": _Payload(marker)}, tmp_path / fit_head.RESUME)
    with pytest.raises(UserError, match=r"is a pickle .* never loaded") as e:
        fit_head.train(r, "savla", cfg, fit_head.TrainConfig(steps=4, batch=4), tmp_path, progress=False)
    assert not marker.exists() and "\n" not in str(e.value)


def _ddp_rank(rank: int, world: int, port: int, features_path: str, out: str) -> None:
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    r = FeatureReader(features_path)
    cfg = fit_head.head_config(r, TINY)
    res = fit_head.train(
        r, "groot", cfg, fit_head.TrainConfig(steps=3, batch=2), None, rank=rank, world=world, progress=False
    )
    torch.save(_weights(res["head"]), os.path.join(out, f"rank{rank}.pt"))
    dist.destroy_process_group()


def test_ddp_ranks_hold_identical_weights(features, tmp_path):
    import torch.multiprocessing as tmp_mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tmp_mp.spawn(_ddp_rank, args=(2, port, str(features.path), str(tmp_path)), nprocs=2, join=True)
    w0, w1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    from savla_cli.models import GrootHead

    torch.manual_seed(0)  # the initial weights of TrainConfig(seed=0)
    init = _weights(GrootHead(fit_head.head_config(FeatureReader(features.path), TINY)))
    assert torch.equal(w0, w1)  # gradients were all-reduced: the ranks stayed in lockstep
    assert not torch.equal(w0, init)  # and they did train


def test_canonical_state_frame_undoes_the_row_rotation(store, tmp_path):
    """Baseline with the full wrapper: a row whose front end estimated theta_hat = theta exactly is
    trained on the recorded (unrotated) state and actions."""
    d = tmp_path / "aug"
    d.mkdir()
    demos = import_demos.run(store, [make_official_file(d / "a_demo.hdf5", demos=1, steps=6, seed=4)])
    feats = cache_features.run(
        store,
        demos,
        backbone="tiny",
        rows_per_part=8,
        batch_size=4,
        progress=False,
        bench_batches=1,
        augment_warped=1,
        seed=1,
        geometry=[{"c_ws": C_WS, "camera": plane_camera(16, C_WS).to_dict()}],
    )
    r = FeatureReader(feats.path)
    r.rows["theta_hat"] = r.rows["theta"].astype(np.float32)  # a perfect canonicalizer
    norm = fit_normalizer(r, "groot")
    canon = TrainingData(r, "groot", norm, canonical_frame=True)
    plain = TrainingData(r, "groot", norm, canonical_frame=False)
    copies = np.flatnonzero(r.rows["copy"] == 1)
    originals = np.array(
        [np.flatnonzero((r.rows["copy"] == 0) & (r.rows["step"] == r.rows["step"][i]))[0] for i in copies]
    )
    assert np.abs(r.rows["theta"][copies]).min() > 0
    a, b = canon.batch(copies, 4), plain.batch(originals, 4)
    for k in ("s_vec", "s_sca", "a_vec", "a_sca"):
        assert torch.allclose(a[k], b[k], atol=1e-5), k
    assert not torch.allclose(plain.batch(copies, 4)["s_vec"], b["s_vec"], atol=1e-3)


# --- validation on held-out demos --------------------------------------------------------------


@pytest.fixture
def two_task_features(store, tmp_path):
    """Task 0 with 4 demos, task 1 with a single demo (which cannot be held out)."""
    d = tmp_path / "two"
    d.mkdir()
    files = [
        make_official_file(d / "a_demo.hdf5", demos=4, steps=6, seed=1),
        make_official_file(
            d / "b_demo.hdf5", demos=1, steps=6, seed=2, language="pick up the ketchup and place it in the basket"
        ),
    ]
    demos = import_demos.run(store, files)
    geometry = [{"c_ws": C_WS, "camera": plane_camera(16, C_WS).to_dict()}] * 2
    return cache_features.run(
        store,
        demos,
        backbone="tiny",
        geometry=geometry,
        rows_per_part=16,
        batch_size=8,
        progress=False,
        bench_batches=1,
    )


def test_holdout_is_seeded_per_task_and_separates_rows(two_task_features):
    r = FeatureReader(two_task_features.path)
    split = holdout(r, 0.3, seed=0)  # round(1.2) = 1 of task 0's 4 demos; task 1 keeps its only one
    assert [(x["task"], len(x["demos"])) for x in split["demos"]] == [(0, 1)]
    assert split["demos"] == holdout(r, 0.3, seed=0)["demos"]
    assert len({tuple(holdout(r, 0.3, seed=s)["demos"][0]["demos"]) for s in range(8)}) > 1
    assert holdout(r, 0.9, seed=0)["demos"][0]["demos"].__len__() == 3  # never all of a task's demos
    rows_ep = r.steps["episode"][r.rows["step"]]
    val, train = split["val_rows"], split["train_rows"]
    assert len(val) and len(train) and np.intersect1d(val, train).size == 0 and len(val) + len(train) == len(r)
    held = {r.episodes["demo"][e] for e in rows_ep[val]}
    assert held == set(split["demos"][0]["demos"]) and set(r.episodes["task"][rows_ep[val]]) == {0}


def test_validation_curve_is_logged_plotted_and_changes_the_id(store, two_task_features):
    tc = fit_head.TrainConfig(
        steps=10, batch=4, lr=3e-3, log_every=5, save_every=5, val_frac=0.3, val_every=4, val_frames=5
    )
    art = fit_head.run(store, two_task_features, head="groot", config=TINY, train_config=tc, progress=False)
    m = art.metrics
    assert [p["step"] for p in m["val_curve"]] == [0, 4, 8, 10]
    assert all(np.isfinite(p["val_err"]) and p["zero_err"] > 0 and p["mean_err"] > 0 for p in m["val_curve"])
    assert len({p["zero_err"] for p in m["val_curve"]}) == 1  # the same frames every time
    assert len({p["val_err"] for p in m["val_curve"]}) > 1  # the head moved
    assert m["val"]["frames"] == 5 and m["val"]["val_demos"] == 1 and m["val"]["train_demos"] == 4
    held = m["val"]["demos"]
    assert held == holdout(FeatureReader(two_task_features.path), 0.3, 0)["demos"]
    _, meta, _ = load_head(art.path)
    assert meta["val_demos"] == held
    assert (art.path / "curves.png").stat().st_size > 0
    assert art.manifest["params"]["train"]["val_frac"] == 0.3
    off = fit_head.run(
        store,
        two_task_features,
        head="groot",
        config=TINY,
        progress=False,
        train_config=fit_head.TrainConfig(steps=10, batch=4, lr=3e-3, log_every=5, save_every=5),
    )
    assert off.id != art.id and "val_frac" not in off.manifest["params"]["train"]  # the id of a run before validation
    assert "val_curve" not in off.metrics and not (off.path / "curves.png").exists()


def test_validation_error_matches_a_direct_computation(two_task_features):
    """The logged error is mean |denormalised sample - demo chunk| over the steps inside the episode."""
    r = FeatureReader(two_task_features.path)
    cfg = fit_head.head_config(r, TINY)
    tc = fit_head.TrainConfig(steps=3, batch=4, val_frac=0.3, val_every=3, val_frames=4)
    res = fit_head.train(r, "savla", cfg, tc, None, progress=False)
    split = holdout(r, 0.3, 0)
    data = TrainingData(r, "savla", fit_normalizer(r, "savla", split["train_episodes"]))
    v = Validator(data, split, tc, cfg, "cpu")
    assert np.isin(v.rows, split["val_rows"]).all() and len(v.rows) == 4
    head = res["head"].eval()
    b = data.batch(v.rows, cfg.horizon, targets=True)
    a_vec, a_sca = head.sample(b["s_vec"], b["s_sca"], b["c_sca"], b["c_vec"], b["c_mask"], noise=v.noise)
    from savla_cli.geometry.state_action import untyped_action

    pred = untyped_action(
        data.norm.invert("a_vec", a_vec.double()).numpy(), data.norm.invert("a_sca", a_sca.double()).numpy()
    )
    m = b["a_mask"]
    want = np.abs(pred - b["a_raw"])[m].mean()
    assert res["state"]["val_curve"][-1]["val_err"] == pytest.approx(want, rel=1e-6)
    assert res["state"]["val_curve"][-1]["zero_err"] == pytest.approx(np.abs(b["a_raw"])[m].mean(), rel=1e-9)
    err = np.abs(pred - b["a_raw"])[m]  # (rows inside episodes, 7)
    for part, cols in {"xyz": [0, 1, 2], "rot": [3, 4, 5], "grip": [6]}.items():
        assert res["state"]["val_curve"][-1][f"val_err_{part}"] == pytest.approx(err[:, cols].mean(), rel=1e-6)
    assert not m.all()  # chunks running past the episode end are masked (horizon 4, short demos)


def test_resumed_training_reproduces_the_validation_curve(two_task_features, tmp_path):
    r = FeatureReader(two_task_features.path)
    cfg = fit_head.head_config(r, TINY)
    tc = lambda: fit_head.TrainConfig(steps=12, batch=4, save_every=4, val_frac=0.3, val_every=3)  # noqa: E731
    (tmp_path / "a").mkdir()
    full = fit_head.train(r, "groot", cfg, tc(), tmp_path / "a", progress=False)
    out = tmp_path / "b"
    out.mkdir()

    def interrupt(step, loss):
        if step == 10:  # the step-8 resume state holds points 0, 3, 6: point 9 is redone
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_head.train(r, "groot", cfg, tc(), out, progress=False, on_step=interrupt)
    resumed = fit_head.train(r, "groot", cfg, tc(), out, progress=False)
    assert [p["step"] for p in full["state"]["val_curve"]] == [0, 3, 6, 9, 12]
    assert resumed["state"]["val_curve"] == full["state"]["val_curve"]
    assert torch.equal(_weights(full["head"]), _weights(resumed["head"]))


def test_validation_leaves_training_unchanged_apart_from_the_split(two_task_features):
    """Validation points sample the head but draw on no training RNG: the weights after training with
    val_every 1 equal those with val_every 1000 (the same held-out split)."""
    r = FeatureReader(two_task_features.path)
    cfg = fit_head.head_config(r, TINY)
    w = [
        _weights(
            fit_head.train(
                r, "groot", cfg, fit_head.TrainConfig(steps=4, batch=4, val_frac=0.3, val_every=e), None, progress=False
            )["head"]
        )
        for e in (1, 1000)
    ]
    assert torch.equal(w[0], w[1])


# --- loud failures -----------------------------------------------------------------------------


def test_nan_loss_fails_in_one_line_and_stores_nothing(store, features):
    import h5py

    with h5py.File(features.path / "features.h5", "r+") as f:  # a corrupted features file
        f["rows/state_sca"][1, 0] = np.nan
    from savla_cli.infra.errors import UserError

    with pytest.raises(UserError, match=r"the training loss became nan at step \d+ of 5") as e:
        fit_head.run(
            store,
            features,
            head="savla",
            config=TINY,
            progress=False,
            train_config=fit_head.TrainConfig(steps=5, batch=4),
        )
    assert "\n" not in e.value.message
    assert sorted(a.stage for a in store.artifacts()) == ["cache-features", "import-demos"]
    leftovers = [p for p in (store.root / "fit-head").rglob("*") if p.is_file() and not p.name.startswith(".lock")]
    assert leftovers == []  # no resume state either: a rerun would only diverge again


BAD_FLAGS = {
    "lr nan": (["--lr", "nan"], "--lr: nan must be a finite number above 0"),
    "lr 0": (["--lr", "0"], "--lr: 0.0 must be"),
    "warmup 1": (["--warmup", "1"], r"--warmup: 1.0 must be a fraction of the steps in \[0, 1\)"),
    "warmup inf": (["--warmup", "inf"], "--warmup: inf"),
    "weight decay": (["--weight-decay", "-1e-3"], "--weight-decay: -0.001 must be a finite number of at least 0"),
    "horizon 0": (["--horizon", "0"], "--horizon: 0 must be 1-256"),
    "horizon huge": (["--horizon", "100000"], "--horizon: 100000 must be 1-256"),
    "heads": (["--preset", "cpu", "--heads", "3"], r"--heads 3 must divide both --c0 \(128\) and --c1 \(128\)"),
    "heads c1": (
        ["--c0", "16", "--c1", "12", "--heads", "8"],
        r"--heads 8 must divide both --c0 \(16\) and --c1 \(12\)",
    ),
    "device foo": (["--device", "foo"], "--device: 'foo' must be cpu, cuda or cuda:<index>"),
    "val frac": (["--val-frac", "1"], r"--val-frac: 1.0 must be a fraction"),
    "dropout": (["--head", "groot", "--dropout", "1"], r"--dropout: 1.0 must be a probability in \[0, 1\)"),
    "vl layers": (["--head", "groot", "--vl-layers", "-1"], "--vl-layers: -1 must be at least 0"),
    "action norm": (["--action-norm", "minmax"], "--action-norm minmax is for the groot head"),
    "action norm name": (["--head", "groot", "--action-norm", "zscore"], "--action-norm: 'zscore' must be one of"),
    "match scope": (["--head", "groot", "--match-scope", "half"], "--match-scope: 'half' must be one of total, trunk"),
}


@pytest.mark.parametrize("case", sorted(BAD_FLAGS))
def test_bad_flags_fail_in_one_line_before_any_work(case, tmp_path, capsys):
    from savla_cli.cli import main

    args, message = BAD_FLAGS[case]
    data = tmp_path / "data"
    with pytest.raises(SystemExit) as e:  # --features names nothing: the flag's check comes first
        main(["fit-head", "--features", "absent", *args, "--data-dir", str(data)])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.count("\n") == 0, err
    import re

    assert re.search(message, err), err
    assert not data.exists() or not any(data.rglob("manifest.json"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_cuda_is_refused(store, features):
    from savla_cli.infra.errors import UserError

    with pytest.raises(UserError, match="--device cuda: this machine has no CUDA device"):
        fit_head.run(
            store,
            features,
            head="savla",
            config=TINY,
            device="cuda",
            progress=False,
            train_config=fit_head.TrainConfig(steps=1, batch=2),
        )


# --- one reference-point path for training and evaluation -------------------------------------


def test_training_batch_and_policy_build_the_same_condition(store, tmp_path):
    """One frame's condition through the training data (TrainingData.batch) and through the
    closed-loop Policy (oracle view: no warp, theta_hat = the given angle): reference points, state
    and mask identical bit for bit; the tokens equal to float32 round-off."""
    from savla_cli.backbones import get_backbone
    from savla_cli.models import SavlaHead
    from savla_cli.policy.closed_loop import Policy

    d = tmp_path / "one"
    d.mkdir()
    path = make_official_file(d / "a_demo.hdf5", demos=2, steps=6, seed=3)
    demos = import_demos.run(store, [path])
    camera = plane_camera(16, C_WS)
    feats = cache_features.run(
        store,
        demos,
        backbone="tiny",
        geometry=[{"c_ws": C_WS, "camera": camera.to_dict()}],
        rows_per_part=8,
        batch_size=4,
        progress=False,
        bench_batches=1,
        token_dtype="float32",
    )
    r = FeatureReader(feats.path)
    row, theta = 5, 0.375  # exact in float32, as rows/theta_hat is stored
    r.rows["theta_hat"] = np.zeros(len(r), np.float32)
    r.rows["theta_hat"][row] = theta
    norm = fit_normalizer(r, "savla")
    b = TrainingData(r, "savla", norm).batch(np.array([row]), horizon=4)

    torch.manual_seed(0)
    head = SavlaHead(fit_head.head_config(r, TINY))
    seen = {}
    hook = lambda name: lambda m, args: seen.__setitem__(name, args[0])  # noqa: E731
    head.cond_ln.register_forward_pre_hook(hook("c_sca"))
    head.cond_V.register_forward_pre_hook(hook("c_vec"))
    head.state_h.register_forward_pre_hook(hook("s_sca"))
    head.state_V.register_forward_pre_hook(hook("s_vec"))
    policy = Policy(head, "savla", get_backbone("tiny", **r.backbone_options), norm, canon_mode="oracle-view")
    policy.bind_task(r.language[0], camera, np.asarray(C_WS))
    ep = r.steps["episode"][r.rows["step"][row]]
    demo, t = r.episodes["demo"][ep], int(r.steps["t"][r.rows["step"][row]])
    import h5py

    with h5py.File(path, "r") as f:  # the frame as cache-features read it: upright
        tp, wr = (f[f"data/{demo}/obs/{k}"][t][::-1] for k in ("agentview_rgb", "eye_in_hand_rgb"))
    policy.act(np.ascontiguousarray(tp), np.ascontiguousarray(wr), r.rows["state_raw"][row], theta_true=theta)
    assert torch.equal(seen["c_vec"][..., 0], b["c_vec"])  # cond_V sees c_vec (B, N, 3, 1)
    assert b["c_vec"].abs().sum() > 0 and not torch.equal(
        b["c_vec"], TrainingData(r, "savla", norm).batch(np.array([row - 1]), horizon=4)["c_vec"]
    )  # theta moved these points
    assert torch.equal(seen["s_vec"].transpose(-1, -2), b["s_vec"]) and torch.equal(seen["s_sca"], b["s_sca"])
    assert seen["c_sca"].shape == b["c_sca"].shape and torch.allclose(seen["c_sca"], b["c_sca"], atol=1e-5)


def test_action_norm_rms_for_the_baseline(features):
    """--action-norm rms gives the baseline SAVLA's action-vector targets; the default stays min-max."""
    from savla_cli.policy.normalize import Normalizer

    r = FeatureReader(features.path)
    groot, rms, savla = (
        fit_normalizer(r, k, action_norm=a) for k, a in (("groot", None), ("groot", "rms"), ("savla", None))
    )
    np.testing.assert_array_equal(rms.scale["a_vec"], savla.scale["a_vec"])
    assert not rms.shift["a_vec"].any() and groot.shift["a_vec"].any()
    np.testing.assert_array_equal(rms.scale["s_vec"], groot.scale["s_vec"])  # states keep the baseline's rule
    np.testing.assert_array_equal(rms.scale["a_sca"], groot.scale["a_sca"])
    assert fit_normalizer(r, "groot", action_norm="minmax").to_dict() == groot.to_dict()
    with pytest.raises(ValueError, match="equivariance|rotations"):
        Normalizer.fit("savla", *(np.ones((2,) + s) for s in ((4, 3), (2,), (2, 3), (1,))), action_norm="minmax")


def test_action_norm_and_fair_preset_through_run(store, features):
    """A non-default --action-norm is hashed (another id) and reaches the head's normalizer; the
    cpu-fair preset's scope widens the baseline over the cpu preset's."""
    from savla_cli.cli.head import PRESETS

    tc = fit_head.TrainConfig(steps=2, batch=2)
    base = fit_head.run(store, features, head="groot", config=TINY, train_config=tc, progress=False)
    rms = fit_head.run(store, features, head="groot", config=TINY, train_config=tc, progress=False, action_norm="rms")
    same = fit_head.run(
        store, features, head="groot", config=TINY, train_config=tc, progress=False, action_norm="minmax"
    )
    assert rms.id != base.id and same.id == base.id and rms.manifest["params"]["action_norm"] == "rms"
    assert not load_head(rms.path)[2].shift["a_vec"].any() and rms.metrics["action_norm"] == "rms"
    tiny = {k: v for k, v in TINY.items() if k != "groot_head_dim"}
    cpu, fair = (
        fit_head.run(store, features, head="groot", config={**PRESETS[p], **tiny}, train_config=tc, progress=False)
        for p in ("cpu", "cpu-fair")
    )
    dim = lambda a: a.manifest["params"]["config"]["groot_head_dim"]  # noqa: E731
    assert dim(fair) > dim(cpu) and "match_scope" not in fair.manifest["params"]["config"]
    split = fair.metrics["param_split"]
    savla = fit_head.head_config(FeatureReader(features.path), {**PRESETS["cpu"], **tiny})
    from savla_cli.models import SavlaHead, param_split

    assert split["trunk"] >= param_split(SavlaHead, savla)["trunk"] > cpu.metrics["param_split"]["trunk"]
