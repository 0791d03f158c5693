"""`fit-head`: trains both heads on tiny cached features, resumes to the identical result, and
keeps DistributedDataParallel ranks in lockstep."""

from __future__ import annotations

import os
import socket

import numpy as np
import pytest
import torch

from conftest import make_official_file, plane_camera
from savla_cli.features import FeatureReader
from savla_cli.heads_io import load_head
from stages import cache_features, fit_head, import_demos

C_WS = [0.0, 0.0, 0.9]
TINY = {"depth": 1, "c0": 16, "c1": 16, "heads": 2, "horizon": 4, "ffn_mult": 1.0,
        "groot_heads": 2, "groot_head_dim": 8, "groot_mlp_hidden": 16, "groot_future_tokens": 2}


@pytest.fixture
def features(store, tmp_path):
    d = tmp_path / "official"
    d.mkdir()
    demos = import_demos.run(store, [make_official_file(d / "a_demo.hdf5", demos=2, steps=6, seed=1)])
    geometry = [{"c_ws": C_WS, "camera": plane_camera(16, C_WS).to_dict()}]
    return cache_features.run(store, demos, backbone="tiny", geometry=geometry, rows_per_part=8, batch_size=4,
                              progress=False, bench_batches=1)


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
    assert (art.path / "loss.png").stat().st_size > 0 and not (art.path / "resume.pt").exists()
    head, meta, norm = load_head(art.path)
    assert meta["head"] == kind and meta["features"] == features.id and meta["backbone"]["name"] == "tiny"
    assert meta["image_size"] == 16
    again = fit_head.run(store, features, head=kind, config=TINY, train_config=tc, progress=False)
    assert again.cached and again.id == art.id
    from savla_cli.errors import UserError
    from stages.evaluate import head_folder

    early, _, _ = load_head(head_folder(art, 10))  # what eval --checkpoint 10 runs
    assert not torch.equal(_weights(early), _weights(head))
    with pytest.raises(UserError, match=r"no checkpoint at step 11; it has \[10, 60\]"):
        head_folder(art, 11)


def test_savla_training_batches_carry_reference_points(features):
    r = FeatureReader(features.path)
    data = fit_head.TrainingData(r, "savla", fit_head.fit_normalizer(r, "savla"))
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
    full = fit_head.train(r, "savla", cfg, fit_head.TrainConfig(steps=12, batch=4, save_every=4), tmp_path / "a",
                          progress=False)
    out = tmp_path / "b"
    out.mkdir()

    def interrupt(step, loss):
        if step == 10:  # between resume states: steps 9-10 are lost and redone
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_head.train(r, "savla", cfg, fit_head.TrainConfig(steps=12, batch=4, save_every=4), out, progress=False,
                       on_step=interrupt)
    resumed = fit_head.train(r, "savla", cfg, fit_head.TrainConfig(steps=12, batch=4, save_every=4), out,
                             progress=False)
    assert resumed["state"]["step"] == 12
    assert torch.equal(_weights(full["head"]), _weights(resumed["head"]))


def _ddp_rank(rank: int, world: int, port: int, features_path: str, out: str) -> None:
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    r = FeatureReader(features_path)
    cfg = fit_head.head_config(r, TINY)
    res = fit_head.train(r, "groot", cfg, fit_head.TrainConfig(steps=3, batch=2), None, rank=rank, world=world,
                         progress=False)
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
    feats = cache_features.run(store, demos, backbone="tiny", rows_per_part=8, batch_size=4, progress=False,
                               bench_batches=1, augment_warped=1, seed=1,
                               geometry=[{"c_ws": C_WS, "camera": plane_camera(16, C_WS).to_dict()}])
    r = FeatureReader(feats.path)
    r.rows["theta_hat"] = r.rows["theta"].astype(np.float32)  # a perfect canonicalizer
    norm = fit_head.fit_normalizer(r, "groot")
    canon = fit_head.TrainingData(r, "groot", norm, canonical_frame=True)
    plain = fit_head.TrainingData(r, "groot", norm, canonical_frame=False)
    copies = np.flatnonzero(r.rows["copy"] == 1)
    originals = np.array([np.flatnonzero((r.rows["copy"] == 0) & (r.rows["step"] == r.rows["step"][i]))[0]
                          for i in copies])
    assert np.abs(r.rows["theta"][copies]).min() > 0
    a, b = canon.batch(copies, 4), plain.batch(originals, 4)
    for k in ("s_vec", "s_sca", "a_vec", "a_sca"):
        assert torch.allclose(a[k], b[k], atol=1e-5), k
    assert not torch.allclose(plain.batch(copies, 4)["s_vec"], b["s_vec"], atol=1e-3)
