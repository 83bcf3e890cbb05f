"""The GG-CNN / GR-ConvNet rows decode their maps with upstream's post-processing (Gaussian sigma 2 / 2 / 1)."""

import numpy as np
import pytest

from fsg_jax import baselines
from fsg_jax.data.decode import argmax_pixel
from fsg_jax.inference import baseline_maps_of
from fsg_jax.models import baseline_maps
from fsg_jax.models.baseline_maps import WIDTH_SCALE_MM

N = 24


def kernel(sigma: float) -> np.ndarray:
    """skimage's gaussian, truncate 4: exp(-x^2 / 2 sigma^2) over |x| <= 4 sigma, normalised."""
    x = np.arange(-int(4 * sigma + 0.5), int(4 * sigma + 0.5) + 1)
    k = np.exp(-x ** 2 / (2 * sigma ** 2))
    return k / k.sum()


def raw_maps():
    pos = np.zeros((1, N, N), np.float32)
    pos[0, 12, 10] = 1.0  # one spike, 12 px from the edges: no border effect for sigma 2 (radius 8)
    theta = np.full((1, N, N), 0.3, np.float32)
    cos, sin = np.cos(2 * theta), np.sin(2 * theta)
    sin[0, 12, 10] = -sin[0, 12, 10]  # one pixel at -0.3 rad
    width = np.full((1, N, N), 40.0 / 150.0, np.float32)
    width[0, 5, 5] = 100.0 / 150.0
    logits = np.zeros((1, N, N, 2), np.float32)
    logits[0, 8:17, 6:15, 1] = 3.0  # few-shot mask: rows 8..16, columns 6..14
    return {"pos": pos, "cos": cos, "sin": sin, "width": width, "fss_logits": logits}


def test_baseline_rows_are_post_processed_as_upstream():
    raw = raw_maps()
    out = baseline_maps_of(raw)
    k2, k1 = kernel(2.0), kernel(1.0)
    assert WIDTH_SCALE_MM == baselines.WIDTH_SCALE_PX  # mm here, px upstream: the same 1 / 150 map
    # Q: the spike becomes the separable kernel around it
    np.testing.assert_allclose(out["quality"][0, 12 - 8:12 + 9, 10 - 8:10 + 9], np.outer(k2, k2), rtol=1e-5)
    # angle: 0.3 everywhere except the smoothed dip at the pixel that said -0.3
    assert out["angle_rad"][0, 12, 10] == pytest.approx(0.3 - 0.6 * k2[8] ** 2, rel=1e-5)
    assert out["angle_rad"][0, 0, 23] == pytest.approx(0.3, rel=1e-6)
    # width: 40 mm, plus 60 mm x the sigma-1 kernel around (5, 5)
    assert out["width_mm"][0, 5, 5] == pytest.approx(40 + 60 * k1[4] ** 2, rel=1e-5)
    assert out["width_mm"][0, 5, 7] == pytest.approx(40 + 60 * k1[4] * k1[6], rel=1e-5)
    q, a, w = baseline_maps.post_process(raw["pos"][0], raw["cos"][0], raw["sin"][0], raw["width"][0])
    for got, want in ((out["quality"], q), (out["angle_rad"], a), (out["width_mm"], w)):
        np.testing.assert_allclose(got[0], want, rtol=1e-6, atol=1e-7)
    # the score is the smoothed Q inside the few-shot mask, -inf outside; its argmax is the spike
    assert np.isneginf(out["score"][0, 0, 0]) and out["fss_mask"][0, 8:17, 6:15].all()
    assert out["fss_mask"].sum() == 81 and np.isfinite(out["score"]).sum() == 81
    assert argmax_pixel(out["score"][0]) == (10, 12)
