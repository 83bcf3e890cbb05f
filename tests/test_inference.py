"""Predictor and grasp decoding: hand-made maps, padded partial batches, no recompilation, cached support."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.data.bins import angle_bin_centres
from fsg_jax.data.decode import ViewGeometry, argmax_pixel, decode_grasp, support_seeds, support_views
from fsg_jax.inference import BoundProgram, Predictor
from fsg_jax.models import torch_import
from fsg_jax.models.fewshot_common import normalize_rgb
from fsg_jax.models.fsgnet import normalize_depth
from fsg_jax.testing.random_variables import random_like

K = np.array([[600.0, 0.0, 10.0], [0.0, 610.0, 8.0], [0.0, 0.0, 1.0]], np.float32)


def test_decode_grasp_on_hand_made_maps():
    """A view of 12 x 16 px cut at (top 4, left 6) of a 20 x 30 frame, scale 2: the argmax skips missing depth
    and the border, maps back to the frame, and takes the frame's depth there."""
    h, w = 12, 16
    score = np.zeros((h, w), np.float32)
    score[5, 7] = 0.9
    score[2, 2] = 5.0          # higher, but depth is missing there -> not a valid pixel
    score[0, 9] = 7.0          # higher, but on the 1 px border
    view_depth = np.full((h, w), 800.0, np.float32)
    view_depth[2, 2] = 0.0
    maps = {"score": score, "angle_rad": np.full((h, w), 0.25, np.float32), "width_mm": np.full((h, w), 45.0)}
    geom = ViewGeometry(top=4, left=6, crop=24, size=12)
    frame = np.full((40, 40), 700.0)
    g = decode_grasp(maps, geom, frame, K, view_depth, border_px=1)
    x, y = 6 + 7.5 * 2 - 0.5, 4 + 5.5 * 2 - 0.5
    assert (g["u"], g["v"], g["x"], g["y"]) == (7, 5, x, y)
    assert g["depth_m"] == 0.7 and g["theta"] == 0.25 and g["score"] == pytest.approx(0.9)
    assert g["width_px"] == pytest.approx(0.045 * 600 / 0.7) and g["jaw_px"] == pytest.approx(0.02 * 600 / 0.7)
    assert g["point_m"] == pytest.approx([(x - 10) * 0.7 / 600, (y - 8) * 0.7 / 610, 0.7])
    assert decode_grasp(maps, geom, frame, K, view_depth, border_px=0)["v"] == 0  # the border peak wins
    # no frame depth there: the view's; none at all: the frame's median
    assert decode_grasp(maps, geom, np.zeros((40, 40)), K, view_depth, 1)["depth_m"] == 0.8
    frame[:20] = 0.0
    frame[20:] = 600.0
    assert decode_grasp(maps, geom, frame, K, None, 1)["depth_m"] == 0.6


def test_decode_grasp_converts_a_px_width_map_with_the_view_scale():
    """A 'width_px' map (upstream's released heads) is in view pixels: x scale 2 in frame pixels, then mm with
    the frame's depth and fx; a maps dict must hold exactly one width map."""
    maps = {"score": np.ones((12, 12), np.float32), "angle_rad": np.zeros((12, 12)),
            "width_px": np.full((12, 12), 35.0, np.float32)}
    g = decode_grasp(maps, ViewGeometry(top=0, left=0, crop=24, size=12), np.full((30, 30), 700.0), K)
    assert g["width_px"] == pytest.approx(70.0) and g["width_mm"] == pytest.approx(70.0 * 0.7 / 600 * 1000)
    with pytest.raises(ValueError, match="one width map"):
        decode_grasp({**maps, "width_mm": maps["width_px"]}, ViewGeometry(0, 0, 12, 12), np.ones((12, 12)), K)


def test_decode_grasp_without_valid_depth_falls_back_to_all_pixels():
    score = np.zeros((4, 4), np.float32)
    score[1, 2] = 1.0
    maps = {"score": score, "angle_rad": np.zeros((4, 4)), "width_mm": np.full((4, 4), 5.0)}
    g = decode_grasp(maps, ViewGeometry(0, 0, 4, 4), np.zeros((4, 4)), K, np.zeros((4, 4)))
    assert (g["u"], g["v"], g["depth_m"]) == (2, 1, 1.0)  # 1 m when no depth is known
    nan = np.full((4, 4), np.nan)
    assert argmax_pixel(nan) == (0, 0) and argmax_pixel(score, np.zeros((4, 4), bool)) == (2, 1)


def test_support_seeds_and_views():
    from fsg_jax.data.seeds import feature_grid_size, place_seed_points

    masks = np.zeros((2, 57, 57), np.uint8)
    masks[0, 4:50, 6:52] = 1
    masks[1, 10:40, 20:44] = 1
    want = np.stack([place_seed_points(m, feature_grid_size(57), 5, avg_sp_area=8) for m in masks])
    np.testing.assert_array_equal(support_seeds(masks, 5, avg_sp_area=8), want)
    assert support_seeds(masks, 5, uses_seeds=False).shape == (2, 5, 2) and not support_seeds(masks, 5, False).any()
    corner = np.pad(np.ones((1, 4, 4), np.uint8), ((0, 0), (5, 31), (2, 94)))  # a 40 x 100 frame's left edge
    rgb, m = support_views(np.zeros((1, 40, 100, 3), np.uint8), corner, 20)
    assert rgb.shape == (1, 20, 20, 3) and m.sum() > 0


def test_bin_centres_and_normalisations():
    c = np.asarray(angle_bin_centres(18))
    assert np.isclose(c[0], np.deg2rad(-85.0)) and np.isclose(c[-1], np.deg2rad(85.0))
    np.testing.assert_allclose(normalize_depth(np.array([512.0, 0.0])), [2.0, 0.0])
    np.testing.assert_allclose(normalize_rgb(np.array([0.485, 0.456, 0.406]) * 255.0), 0.0, atol=1e-6)


def _bn_conv(variables, x, *, shift):
    """Eval BatchNorm (as models/batchnorm.py writes it), a 3x3 convolution and an integer table lookup."""
    v = variables["bn"]
    y = jax.nn.relu((x - v["mean"]) * (jax.lax.rsqrt(v["var"] + 1e-5) * v["scale"]) + v["bias"])
    y = jax.lax.conv_general_dilated(y, variables["kernel"], (1, 1), "SAME",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + shift, variables["table"][jnp.argmax(y, axis=-1)]


def test_bound_program_equals_jit_with_the_variables_packed():
    r = np.random.default_rng(3)
    c = 8
    variables = {"bn": {"mean": r.normal(size=c), "var": r.uniform(0.5, 2, c), "scale": r.normal(size=c),
                        "bias": r.normal(size=c)},
                 "kernel": r.normal(size=(3, 3, c, 5000)), "table": np.arange(5000, dtype=np.int32) * 3}
    variables = jax.tree.map(lambda a: jnp.asarray(a, jnp.int32 if a.dtype == np.int32 else jnp.float32), variables)
    x = jnp.asarray(r.normal(size=(2, 6, 6, c)), jnp.float32)
    bound = BoundProgram(_bn_conv, variables)
    # the four (8,) float vectors travel as one array; the kernel and the 5000-element table separately
    assert bound.num_inputs == 3
    got, want = bound(x, shift=1.5), jax.jit(_bn_conv)(variables, x, shift=1.5)
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[0], want[0], rtol=1e-6, atol=1e-5)
    # the BatchNorm by hand (float64), then the convolution: the packed values are the variables
    v = {k: np.asarray(a, np.float64) for k, a in variables["bn"].items()}
    y = np.maximum((np.asarray(x, np.float64) - v["mean"]) / np.sqrt(v["var"] + 1e-5) * v["scale"] + v["bias"], 0)
    ref = jax.lax.conv_general_dilated(jnp.asarray(y, jnp.float32), variables["kernel"], (1, 1), "SAME",
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"), precision="highest") + 1.5
    np.testing.assert_allclose(got[0], ref, rtol=1e-4, atol=1e-3)
    # one program per signature; its inputs: the pack, kernel and table, then x and shift
    bound(x, shift=1.5)
    assert bound._cache_size() == 1
    assert len(jax.tree.leaves(bound.lower(x, shift=1.5).args_info)) == 5


SIZE, SHOTS, BATCH = 33, 2, 3


@pytest.fixture(scope="module")
def predictor():
    small = dict(fss_name="prototype_fss", fss={"filters": 8}, internal_size=27,
                 backbone={"filters": (2, 4, 8, 16, 32)}, angle={"filters": (2, 4, 8, 16, 32)},
                 width={"filters": (2, 4, 8, 16, 32)})
    model = models.build("fsgnet", **small)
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
    # The grasp is the argmax of the returned Q over pixels with depth, 1 px inside the border (20 of 721 px).
    inner = np.zeros((SIZE, SIZE), bool)
    inner[1:-1, 1:-1] = True
    for i in range(5):
        q = np.where((data["depth"][i] > 0) & inner, many["maps"]["quality"][i], -np.inf)
        v, u = np.unravel_index(np.argmax(q), q.shape)
        g = {key: many["grasp"][key][i] for key in ("u", "v", "x", "y")}
        assert (g["u"], g["v"]) == (u, v) == (g["x"], g["y"])
        z = data["depth"][i, v, u] / 1000
        np.testing.assert_allclose(many["grasp"]["point_m"][i], [(u - K[0, 2]) * z / K[0, 0],
                                                                 (v - K[1, 2]) * z / K[1, 1], z], rtol=1e-6)
        assert many["grasp"]["score"][i] == q[v, u]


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


def test_bfloat16_predictor_grasps_close_to_float32(predictor, data):
    """Same variables, bfloat16 compute: Q maps close, and each bfloat16 grasp is (near-)best under f32's Q."""
    config = dict(fss_name="prototype_fss", fss={"filters": 8}, internal_size=27,
                  backbone={"filters": (2, 4, 8, 16, 32)}, angle={"filters": (2, 4, 8, 16, 32)},
                  width={"filters": (2, 4, 8, 16, 32)})
    half = Predictor.from_config({"name": "fsgnet", "dtype": "bfloat16", **config}, predictor.variables,
                                 batch_size=BATCH)
    n = BATCH
    out32 = predictor.predict(data["rgb"][:n], data["depth"][:n], predictor.encode_support(data["supports"],
                                                                                          data["masks"]), K)
    out16 = half.predict(data["rgb"][:n], data["depth"][:n], half.encode_support(data["supports"], data["masks"]), K)
    q32, q16 = out32["maps"]["quality"], out16["maps"]["quality"]
    assert q16.dtype == np.float32
    rel = np.linalg.norm(q16 - q32) / np.linalg.norm(q32)
    assert 0 < rel < 0.05, rel  # > 0: bfloat16 compute is in effect
    for i in range(n):
        u, v = out16["grasp"]["u"][i], out16["grasp"]["v"][i]
        assert data["depth"][i, v, u] > 0
        best = q32[i][1:-1, 1:-1][data["depth"][i][1:-1, 1:-1] > 0].max()  # the argmax skips a 1 px border
        assert q32[i, v, u] >= best - 0.05 * (best - q32[i].min()), i
    assert np.mean(out16["maps"]["angle_rad"] == out32["maps"]["angle_rad"]) > 0.9  # per-pixel argmax bins
    assert np.mean(out16["maps"]["width_mm"] == out32["maps"]["width_mm"]) > 0.9


def test_bad_inputs_are_named(predictor, data):
    code = predictor.encode_support(data["supports"], data["masks"])
    with pytest.raises(ValueError, match="camera_k"):
        predictor.predict(data["rgb"][:1], data["depth"][:1], code, np.eye(4))
    with pytest.raises(ValueError, match="query_depth_mm"):
        predictor.predict(data["rgb"][:1], data["depth"][:2], code, K)


# ------------------------------------------------------------------------- FSG-Net with the real ASGNet
# 57 x 57 -> 8 x 8 features: the smallest side where the FEM's 1/8 bin is non-empty. The 8 x 8 grid holds
# 64 cells, so upstream's 100 cells per superpixel would always give the MAP fallback: 8 gives 2..5 seeds.
ASG_SIZE, ASG_SHOTS, ASG_BATCH, ASG_AREA = 57, 2, 2, 8
TINY_HEADS = {"backbone": {"filters": (2, 4, 8, 16, 32)}, "angle": {"filters": (2, 4, 8, 16, 32)},
              "width": {"filters": (2, 4, 8, 16, 32)}}
ASG_CONFIG = dict(fss_name="asgnet", fss={"layers": (1, 1, 1, 1), "width": 8, "stem_width": 8,
                                               "reduce_dim": 16}, internal_size=27, **TINY_HEADS)


@pytest.fixture(scope="module")
def asg():
    from fsg_jax.data.seeds import place_seed_points_batch

    model = models.build("fsgnet", **ASG_CONFIG)
    template, _ = torch_import.template("fsgnet", model)
    variables = random_like(template, seed=1)
    r = np.random.default_rng(1)
    s, n = ASG_SIZE, 3
    masks = np.zeros((ASG_SHOTS, s, s), np.float32)
    masks[0, 4:50, 6:52] = 1           # big: 5 seeds
    masks[1, 10:40, 20:44] = 1         # smaller: 2..4 seeds
    depth = r.uniform(400, 1200, size=(n, s, s)).astype(np.float32)
    depth[:, :4] = 0.0
    data = dict(rgb=r.uniform(0, 255, size=(n, s, s, 3)).astype(np.float32), depth=depth,
                supports=r.uniform(0, 255, size=(ASG_SHOTS, s, s, 3)).astype(np.float32), masks=masks,
                seeds=place_seed_points_batch(masks, 8, avg_sp_area=ASG_AREA))
    predictor = Predictor.from_config({"name": "fsgnet", **ASG_CONFIG}, variables, batch_size=ASG_BATCH,
                                      seed_avg_sp_area=ASG_AREA)

    @jax.jit
    def both(v, rgb, depth, supports, masks, seeds):
        """The model's full call and predict_with_support(encode_support(...)), in one program."""
        full = model.apply(v, rgb, depth, supports, masks, seeds, train=False)
        code = model.apply(v, supports, masks, seeds, method=model.encode_support)
        return full, model.apply(v, rgb, depth, code, method=model.predict_with_support), code

    rep = lambda x: np.repeat(x[None], n, 0)  # noqa: E731
    direct = both(variables, normalize_rgb(data["rgb"]), normalize_depth(data["depth"])[..., None],
                  normalize_rgb(rep(data["supports"])), rep(data["masks"]), rep(data["seeds"]))
    return predictor, data, jax.tree.map(np.asarray, direct)


def test_fsgnet_asgnet_full_episode_equals_cached_support(asg):
    from fsg_jax.models.asgnet import seed_count

    _, data, (full, cached, code) = asg
    counts = np.asarray(seed_count(jnp.asarray(data["seeds"])))
    assert counts[0] == 5 and counts[1] >= 2  # real superpixel seeds, not the MAP fallback
    np.testing.assert_array_equal(code["valid"][0].reshape(ASG_SHOTS, 5).sum(-1), counts)
    assert set(full) == {"quality", "angle", "width", "backbone", "fss"}
    for key in full:
        assert full[key].shape[:3] == (3, ASG_SIZE, ASG_SIZE) and np.isfinite(full[key]).all(), key
        np.testing.assert_allclose(cached[key], full[key], rtol=1e-5, atol=1e-5, err_msg=key)
    assert full["fss"].std() > 0 and full["quality"].std() > 0


def test_predictor_computes_asgnet_seeds_and_decodes_the_models_q_argmax(asg):
    predictor, data, (full, _, _) = asg
    assert predictor.uses_seeds
    np.testing.assert_array_equal(predictor.seeds_for(data["masks"]), data["seeds"])
    code = predictor.encode_support(data["supports"], data["masks"])  # seeds computed on the host
    out = predictor.predict(data["rgb"], data["depth"], code, K)      # 2 + 1 (padded) rows
    np.testing.assert_allclose(out["maps"]["quality"], full["quality"][..., 0], rtol=1e-5, atol=1e-5)
    fg = 1 / (1 + np.exp(full["fss"][..., 0] - full["fss"][..., 1]))  # softmax of two logits
    np.testing.assert_allclose(out["maps"]["fss_fg"], fg, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(out["maps"]["fss_mask"], full["fss"][..., 1] > full["fss"][..., 0])
    inner = np.zeros((ASG_SIZE, ASG_SIZE), bool)
    inner[2:-2, 2:-2] = True  # upstream's 20 px of 721, at 57 px
    for i in range(3):
        q = np.where((data["depth"][i] > 0) & inner, full["quality"][i, ..., 0], -np.inf)
        v, u = np.unravel_index(np.argmax(q), q.shape)
        assert (out["grasp"]["u"][i], out["grasp"]["v"][i]) == (u, v)
    # the seeds matter: all-zero seeds (MAP prototypes) give another support code
    zero = predictor.encode_support(data["supports"], data["masks"], np.zeros((ASG_SHOTS, 5, 2), np.int32))
    assert np.asarray(zero["valid"]).sum() == ASG_SHOTS < np.asarray(code["valid"]).sum()
    # full episodes with host seeds give the same grasps
    n = 2
    ep = predictor.predict_episodes(data["rgb"][:n], data["depth"][:n], np.repeat(data["supports"][None], n, 0),
                                    np.repeat(data["masks"][None], n, 0), None, K)
    np.testing.assert_allclose(ep["maps"]["quality"], out["maps"]["quality"][:n], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(ep["grasp"]["u"], out["grasp"]["u"][:n])
    assert predictor.trace_counts == {"encode_support": 1, "predict": 1, "episode": 1}


@pytest.mark.parametrize("fss", ["pfenet", "scl"])
def test_fsgnet_with_pfenet_and_scl_traces_full_and_cached(fss):
    """Shapes only (eval_shape, nothing compiled): the composition's interface holds for PFENet and SCL;
    their cached-support numerics are checked at the few-shot level in tests/models/test_fewshot.py."""
    config = {**ASG_CONFIG, "fss_name": fss}
    model = models.build("fsgnet", **config)
    s, k = ASG_SIZE, 1
    sds = jax.ShapeDtypeStruct
    args = (sds((2, s, s, 3), jnp.float32), sds((2, s, s, 1), jnp.float32), sds((2, k, s, s, 3), jnp.float32),
            sds((2, k, s, s), jnp.float32), sds((2, k, 5, 2), jnp.int32))
    v = jax.eval_shape(lambda *a: model.init(jax.random.PRNGKey(0), *a), *args)
    assert set(v["params"]) == {"fss", "backbone", "angle", "width", "quality"}
    full = jax.eval_shape(lambda v, *a: model.apply(v, *a), v, *args)

    def cached(v, rgb, depth, supports, masks, seeds):
        code = model.apply(v, supports, masks, seeds, method=model.encode_support)
        return model.apply(v, rgb, depth, code, method=model.predict_with_support)

    got = jax.eval_shape(cached, v, *args)
    assert jax.tree.map(lambda a: (a.shape, a.dtype), got) == jax.tree.map(lambda a: (a.shape, a.dtype), full)
    assert full["quality"].shape == (2, s, s, 1) and full["fss"].shape == (2, s, s, 2)
