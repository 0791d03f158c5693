"""The warp's wedge and its treatments (`savla_cli.policy.treatments`), on a synthetic oblique camera: the
coverage is the warp's own, tokens are masked by it, and every fill leaves the covered pixels
as the warp made them and fills the wedge."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import plane_camera
from savla_cli.policy import treatments as T
from savla_cli.canon.homography import warp

SIZE = 64


@pytest.fixture(scope="module")
def cam():
    return plane_camera(SIZE)


def _image(seed=0):
    rng = np.random.default_rng(seed)
    return (64 + rng.integers(0, 128, (SIZE, SIZE, 3))).astype(np.uint8)  # no black pixel of its own


def test_coverage_is_one_at_zero_and_the_wedge_is_a_mirror_image_under_minus_theta(cam):
    assert np.allclose(T.coverage(cam, 0.0), 1.0)
    pos, neg = T.coverage(cam, np.radians(25)), T.coverage(cam, np.radians(-25))
    assert 0.05 < (pos < 0.5).mean() < 0.6  # a wedge, not the whole view
    assert abs((pos < 0.5).mean() - (neg < 0.5).mean()) < 0.02  # the same area on either side
    img = _image()
    v = warp(img, cam.homography(np.radians(25)))
    assert (v[pos == 0] == 0).all() and (v[pos == 1] > 0).all()  # coverage is where the warp filled


def test_token_coverage_averages_each_patch(cam):
    valid = np.zeros((SIZE, SIZE), np.float32)
    valid[:, : SIZE // 2] = 1.0  # the left half covered
    centers = np.array([[7.5, 7.5], [SIZE - 8.5, 7.5], [SIZE / 2 - 0.5, 30.0]])
    cov = T.token_coverage(valid, centers, np.array([16.0, 16.0]))
    assert np.allclose(cov, [1.0, 0.0, 0.5])
    assert list(T.token_keep("mask-wedge", cov)) == [True, False, True]
    assert T.token_keep("none", cov) is None and T.token_keep("fill-telea", cov) is None


@pytest.mark.parametrize("treatment", T.TREATMENTS)
def test_each_treatment_keeps_what_the_warp_covered_and_fills_the_wedge(cam, treatment):
    theta = np.radians(-20)
    img, true_view = _image(1), _image(2)
    view = warp(img, cam.homography(theta))
    valid = T.coverage(cam, theta)
    out = T.treat_view(treatment, view, valid, image=img, camera=cam, theta_hat=theta, true_view=true_view)
    assert out.dtype == np.uint8 and out.shape == view.shape
    inside, wedge = valid == 1.0, valid == 0.0
    if treatment == "wedge-only":
        assert (out[inside] == true_view[inside]).all() and (out[wedge] == 0).all()
        return
    assert (out[inside] == view[inside]).all()  # (telea: the hole is valid < 0.5 only)
    if treatment in ("none", "mask-wedge"):
        assert (out[wedge] == 0).all()
    elif treatment == "fill-true":
        assert (out[wedge] == true_view[wedge]).all()
    else:  # image-only fills: no black left in the wedge
        assert out[wedge].min() > 0


def test_bad_treatments_are_refused(cam):
    view, valid = _image(), np.ones((SIZE, SIZE), np.float32)
    with pytest.raises(ValueError, match="treatment must be one of"):
        T.treat_view("blur", view, valid)
    with pytest.raises(ValueError, match="needs the true canonical render"):
        T.treat_view("fill-true", view, valid)
    with pytest.raises(ValueError, match="needs the source image"):
        T.treat_view("fill-replicate", view, valid)
