"""Rebuilding an artifact of one id gives the same bytes: fit-canon, fit-head and cache-features
built twice with --force write bit-identical weights and tokens, also on 1 and 2 torch threads."""

from __future__ import annotations

import hashlib

import pytest
import torch

from conftest import make_official_file, plane_camera


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def threads():
    """Set torch's thread count for a build, restoring the test's own afterwards."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


def test_fit_canon_rebuilds_bit_identically_with_force_and_on_other_thread_counts(store, tmp_path, threads):
    from savla_cli.canon import scorer as S
    from stages import fit_canon
    from test_canon import SyntheticViews, _tiny_demos, look_at_camera

    cam = look_at_camera()
    demos = _tiny_demos(store, tmp_path, cam)
    cfg = S.CanonConfig(image_size=32, steps=3, batch=4)
    digests = []
    for n_threads in (1, 1, 2):
        threads(n_threads)
        torch.manual_seed(len(digests))  # whatever the global generators hold, the build must not care
        art = fit_canon.run(store, demos, config=cfg, n_cal=2, n_eval=1, views=SyntheticViews(cam), force=True)
        digests.append((art.id, _sha(art.file("weights.safetensors")), _sha(art.file("canon.json"))))
    assert digests[0] == digests[1], "two --force builds at 1 thread differ"
    assert digests[0] == digests[2], "1 and 2 torch threads give different weights"


def test_scorer_training_is_a_function_of_its_seed(tmp_path):
    import numpy as np

    from savla_cli.canon import scorer as S
    from test_canon import PlaneScene, look_at_camera

    cam = look_at_camera(size=32)
    frames = np.stack([PlaneScene(cam, layout=i).render(0.0, supersample=1) for i in range(4)])
    cfg = S.CanonConfig(image_size=16, steps=2, batch=2)
    weights = []
    for seed in (0, 0, 1):
        model = S.Canonicalizer(cfg)  # built from torch's (unseeded) global generator
        S.train(model, frames, [cam], np.zeros(4, int), seed=seed)
        weights.append(torch.cat([p.detach().flatten() for p in model.scorer.parameters()]))
    assert torch.equal(weights[0], weights[1]) and not torch.equal(weights[0], weights[2])


@pytest.fixture
def demos(store, tmp_path):
    from stages import import_demos

    d = tmp_path / "official"
    d.mkdir()
    return import_demos.run(store, [make_official_file(d / "a_demo.hdf5", demos=2, steps=6, seed=1)])


C_WS = [0.0, 0.0, 0.9]


def _features(store, demos, threads: int, force: bool):
    from stages import cache_features

    geometry = [{"c_ws": C_WS, "camera": plane_camera(16, C_WS).to_dict()}]
    return cache_features.run(
        store,
        demos,
        backbone="tiny",
        geometry=geometry,
        rows_per_part=8,
        batch_size=4,
        augment_warped=1,
        progress=False,
        bench_batches=1,
        threads=threads,
        force=force,
    )


def _data_files(art) -> dict[str, str]:
    return {f["path"]: f["sha256"] for f in art.manifest["files"] if f["path"] != "metrics.json"}


def test_cache_features_rebuilds_bit_identically(store, demos, threads):
    a = _features(store, demos, 1, force=False)
    first = _data_files(a)
    b = _features(store, demos, 1, force=True)
    c = _features(store, demos, 2, force=True)
    assert a.id == b.id == c.id and first == _data_files(b) == _data_files(c)


@pytest.mark.parametrize("kind", ["savla", "groot"])
def test_fit_head_rebuilds_bit_identically_with_force(store, demos, threads, kind):
    """At one thread count (1, then 2) every --force rebuild writes the same head."""
    from stages import fit_head
    from test_fit_head import TINY

    feats = _features(store, demos, 1, force=False)
    tc = fit_head.TrainConfig(steps=6, batch=4, lr=3e-3, log_every=3, save_every=3)
    for n_threads in (1, 2):
        threads(n_threads)
        digests = []
        for i in range(2):
            torch.manual_seed(i)  # whatever the global generators hold, the build must not care
            art = fit_head.run(store, feats, head=kind, config=TINY, train_config=tc, progress=False, force=True)
            digests.append((art.id, _sha(art.file("head.safetensors")), _sha(art.file("head.json"))))
        assert digests[0] == digests[1], (n_threads, digests)


@pytest.mark.parametrize("kind", ["savla", "groot"])
def test_fit_head_weights_do_not_depend_on_the_thread_count(store, demos, threads, kind):
    """1 and 2 torch threads give the same head: the training step runs on one thread (at 2 threads
    the weight gradients of LayerNorm and of linear maps over many rows otherwise round differently)."""
    from stages import fit_head
    from test_fit_head import TINY

    feats = _features(store, demos, 1, force=False)
    tc = fit_head.TrainConfig(steps=6, batch=4, lr=3e-3, log_every=3, save_every=3)
    digests = []
    for n_threads in (1, 2):
        threads(n_threads)
        art = fit_head.run(store, feats, head=kind, config=TINY, train_config=tc, progress=False, force=True)
        digests.append((art.id, _sha(art.file("head.safetensors")), art.metrics["loss_curve"]))
        assert torch.get_num_threads() == n_threads  # the build restores the caller's thread count
    assert digests[0] == digests[1], "1 and 2 torch threads give different weights"
