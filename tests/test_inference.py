"""Predictor and grasp decoding: hand-made maps, padded partial batches, no recompilation, cached support."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.inference import Predictor, angle_bin_centres, decode_grasp, decode_maps, normalize_rgb
from fsg_jax.models import torch_import
from fsg_jax.models.fsgnet import normalize_depth
from fsg_jax.testing.random_variables import random_like

K = np.array([[600.0, 0.0, 10.0], [0.0, 610.0, 8.0], [0.0, 0.0, 1.0]], np.float32)


def _one_hot(shape, index, n):
    x = np.zeros(shape + (n,), np.float32)
    x[..., index] = 1.0
    return x


def test_decode_grasp_on_hand_made_maps():
    h, w = 12, 16
    q = np.zeros((2, h, w, 1), np.float32)
    q[0, 5, 7] = 0.9
    q[0, 2, 2] = 5.0          # higher, but depth is missing there -> not a valid pixel
    q[1, 3, 4] = 0.4
    depth = np.full((2, h, w), 800.0, np.float32)
    depth[0, 2, 2] = 0.0
    ang = _one_hot((2, h, w), 3, 18)
    wid = _one_hot((2, h, w), 4, 15)
    wid[1] = _one_hot((h, w), 14, 15)
    maps = decode_maps(jnp.asarray(q), jnp.asarray(ang), jnp.asarray(wid))
    g = jax.tree.map(np.asarray, decode_grasp(maps, jnp.asarray(depth), jnp.asarray(np.stack([K, K]))))
    np.testing.assert_array_equal(g["u"], [7, 4])
    np.testing.assert_array_equal(g["v"], [5, 3])
    np.testing.assert_allclose(g["angle_rad"], -np.pi / 2 + 3.5 * np.pi / 18, rtol=1e-6)
    np.testing.assert_allclose(g["width_mm"], [45.0, 145.0])
    np.testing.assert_allclose(g["width_px"], [0.045 * 600 / 0.8, 0.145 * 600 / 0.8], rtol=1e-6)
    np.testing.assert_allclose(g["point_m"][0], [(7 - 10) * 0.8 / 600, (5 - 8) * 0.8 / 610, 0.8], rtol=1e-6)
    np.testing.assert_allclose(g["quality"], [0.9, 0.4])


def test_decode_grasp_without_valid_depth_falls_back_to_all_pixels():
    q = np.zeros((1, 4, 4, 1), np.float32)
    q[0, 1, 2] = 1.0
    maps = decode_maps(jnp.asarray(q), jnp.asarray(_one_hot((1, 4, 4), 0, 18)), jnp.asarray(_one_hot((1, 4, 4), 0, 15)))
    g = decode_grasp(maps, jnp.zeros((1, 4, 4)), jnp.asarray(K[None]))
    assert (int(g["u"][0]), int(g["v"][0])) == (2, 1)
    assert np.isnan(float(g["width_px"][0]))


def test_bin_centres_and_normalisations():
    c = np.asarray(angle_bin_centres(18))
    assert np.isclose(c[0], np.deg2rad(-85.0)) and np.isclose(c[-1], np.deg2rad(85.0))
    np.testing.assert_allclose(normalize_depth(np.array([512.0, 0.0])), [2.0, 0.0])
    np.testing.assert_allclose(normalize_rgb(np.array([0.485, 0.456, 0.406]) * 255.0), 0.0, atol=1e-6)


SIZE, SHOTS, BATCH = 33, 2, 3


@pytest.fixture(scope="module")
def predictor():
    small = dict(fss="prototype_fss", fss_overrides={"filters": 8}, internal_size=27,
                 backbone={"filters": (2, 4, 8, 16, 32)}, angle={"filters": (2, 4, 8, 16, 32)},
                 width={"filters": (2, 4, 8, 16, 32)})
    model = models.build("fsgnet", **small)
    s = SIZE
    # Compiling model.init takes minutes on a small CPU; eval_shape + numpy draws is instant.
    template, _ = torch_import.template("fsgnet", model)
    variables = random_like(template, seed=0)
    return Predictor.from_config({"name": "fsgnet", **small}, variables, batch_size=BATCH)


@pytest.fixture(scope="module")
def data():
    r = np.random.default_rng(0)
    n = 5
    depth = r.uniform(400, 1200, size=(n, SIZE, SIZE)).astype(np.float32)
    depth[:, :3] = 0.0  # missing depth rows
    return dict(
        rgb=r.uniform(0, 255, size=(n, SIZE, SIZE, 3)).astype(np.float32), depth=depth,
        supports=r.uniform(0, 255, size=(SHOTS, SIZE, SIZE, 3)).astype(np.float32),
        masks=(r.random((SHOTS, SIZE, SIZE)) > 0.5).astype(np.float32))


def test_partial_batches_match_full_batch_and_never_recompile(predictor, data):
    code = predictor.encode_support(data["supports"], data["masks"])
    full = predictor.predict(data["rgb"][:3], data["depth"][:3], code, K)        # exactly one batch
    part = predictor.predict(data["rgb"][:2], data["depth"][:2], code, K)        # padded with a mask
    many = predictor.predict(data["rgb"], data["depth"], code, K)                # 3 + 2 (padded)
    for key, value in full["grasp"].items():
        np.testing.assert_array_equal(part["grasp"][key], value[:2], err_msg=key)
        np.testing.assert_array_equal(many["grasp"][key][:3], value, err_msg=key)
    np.testing.assert_array_equal(part["maps"]["quality"], full["maps"]["quality"][:2])
    assert many["maps"]["quality"].shape == (5, SIZE, SIZE)
    predictor.encode_support(data["supports"], data["masks"])
    assert predictor.trace_counts["predict"] == 1
    assert predictor.trace_counts["encode_support"] == 1
    if hasattr(predictor._predict, "_cache_size"):  # jax's own compilation cache agrees
        assert predictor._predict._cache_size() == 1
    # The grasp is the argmax of the returned Q over pixels with depth.
    for i in range(5):
        q = np.where(data["depth"][i] > 0, many["maps"]["quality"][i], -np.inf)
        v, u = np.unravel_index(np.argmax(q), q.shape)
        assert (many["grasp"]["u"][i], many["grasp"]["v"][i]) == (u, v)
        z = data["depth"][i, v, u] / 1000
        np.testing.assert_allclose(many["grasp"]["point_m"][i], [(u - K[0, 2]) * z / K[0, 0],
                                                                 (v - K[1, 2]) * z / K[1, 1], z], rtol=1e-5)


def test_full_episode_equals_cached_support(predictor, data):
    code = predictor.encode_support(data["supports"], data["masks"])
    cached = predictor.predict(data["rgb"][:2], data["depth"][:2], code, K)
    n = 2
    episodes = predictor.predict_episodes(
        data["rgb"][:n], data["depth"][:n], np.repeat(data["supports"][None], n, 0),
        np.repeat(data["masks"][None], n, 0), np.zeros((n, SHOTS, 5, 2), np.int32), K)
    np.testing.assert_allclose(episodes["maps"]["quality"], cached["maps"]["quality"], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(episodes["grasp"]["u"], cached["grasp"]["u"])
    assert predictor.trace_counts["episode"] == 1


def test_bad_inputs_are_named(predictor, data):
    code = predictor.encode_support(data["supports"], data["masks"])
    with pytest.raises(ValueError, match="camera_k"):
        predictor.predict(data["rgb"][:1], data["depth"][:1], code, np.eye(4))
    with pytest.raises(ValueError, match="query_depth_mm"):
        predictor.predict(data["rgb"][:1], data["depth"][:2], code, K)
