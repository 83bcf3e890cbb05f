"""FSG-Net heads: parameter counts, PyTorch parity (random weights + BN statistics, eval mode, odd sizes),
the FSGNet composition (jitted episode, cached support) against the PyTorch E2E wiring, and the CPU ops
that `models.build` passes against the plain ones."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.models import cpu, torch_import
from fsg_jax.models.batchnorm import BatchNorm
from fsg_jax.models.cpu import winograd
from fsg_jax.models.fsgnet import FSGNet

torch = pytest.importorskip("torch")
from fsg_jax.testing import torch_reference as tr  # noqa: E402

TOL = 1e-4


def n_params(name, **overrides):
    module = models.build(name, **overrides)
    variables, _ = torch_import.template(name, module)
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"]))


@pytest.mark.parametrize("name,overrides,expected", [
    ("backbone", {}, 270_762),
    ("quality", {}, 6_153),
    ("angle", {}, 4_318_962),
    ("width", {"num_classes": 16}, 1_081_184),          # the released (active-filters) upstream head
    ("width", {}, 1_081_167),                           # our 15-bin default
    ("width", {"num_classes": 16, "filters": (32, 64, 128, 256, 512)}, 4_318_896),  # commented-out variant
])
def test_parameter_counts_match_upstream(name, overrides, expected):
    assert n_params(name, **overrides) == expected


def _rng(seed):
    return np.random.default_rng(seed)


def _parity(name, torch_module, jax_inputs, torch_inputs, seed, **overrides):
    tr.randomize_(torch_module, seed)
    variables = torch_import.convert(name, tr.state_dict_numpy(torch_module), **overrides)
    module = models.build(name, **overrides)
    got = jax.jit(lambda v, *x: module.apply(v, *x, train=False))(variables, *jax_inputs)
    with torch.no_grad():
        want = tr.nhwc(torch_module(*torch_inputs))
    assert got.shape == want.shape
    err = tr.relative_l2(got, want)
    assert err < TOL, f"{name}: relative L2 error {err:.2e}"
    assert np.abs(want).max() > 1e-2  # not a degenerate all-zero comparison
    return err


def test_backbone_parity_odd_sizes():
    # 37 -> internal 35 (odd at every level: 35, 17, 8, 4, 2), logits resized back to 37.
    depth = _rng(0).normal(size=(2, 37, 37, 1)).astype(np.float32)
    _parity("backbone", tr.TorchBackbone(internal_size=35), [depth], [tr.nchw(depth)], 1, internal_size=35)


def test_quality_parity_and_channel_order():
    r = _rng(1)
    back = r.normal(size=(2, 29, 29, 2)).astype(np.float32)
    fss = r.normal(size=(2, 29, 29, 2)).astype(np.float32)
    _parity("quality", tr.TorchQuality(internal_size=31), [back, fss], [tr.nchw(back), tr.nchw(fss)], 2,
            internal_size=31)


@pytest.mark.parametrize("name,n", [("angle", 18), ("width", 16)])
def test_angle_width_parity_odd_size(name, n):
    # Upstream filters are large; shrink them (the structure is the same) and use an odd size (33: the
    # last Up pads 32 -> 33 on the right/bottom, upstream's 720 -> 721 case).
    filters = (4, 8, 16, 32, 64)
    r = _rng(3)
    depth = r.normal(size=(1, 33, 33, 1)).astype(np.float32)
    back = r.normal(size=(1, 33, 33, 2)).astype(np.float32)
    x3 = tr.nchw(np.concatenate([depth, back], -1))
    tm = tr.TorchDepthLogitsHead((3,) + filters + (n,))
    _parity(name, tm, [depth, back], [x3], 4, filters=filters, num_classes=n)


def test_angle_parity_through_winograd_convolutions(monkeypatch):
    # Filters 64-128-256-512-1024 at 73 px: the 64+ channel 3x3 convs on the 73 and 36 px levels (output
    # side >= winograd.MIN_SIDE) run by Winograd F(4x4, 3x3); the whole head still equals PyTorch's.
    used = []
    real = winograd.conv3x3
    monkeypatch.setattr(winograd, "conv3x3", lambda x, w, *a: used.append(x.shape[1]) or real(x, w, *a))
    assert winograd.MIN_CHANNELS <= 64 and winograd.MIN_SIDE <= 36
    filters = (64, 128, 256, 512, 1024)
    r = _rng(5)
    depth = r.normal(size=(1, 73, 73, 1)).astype(np.float32)
    back = r.normal(size=(1, 73, 73, 2)).astype(np.float32)
    tm = tr.TorchDepthLogitsHead((3,) + filters + (18,))
    _parity("angle", tm, [depth, back], [tr.nchw(np.concatenate([depth, back], -1))], 6, filters=filters)
    # in the jitted apply (conversion may also trace the module at its own size): inc.1, up4 x 2 at 73 px;
    # down1 x 2, up3 x 2 at 36 px
    assert (used.count(73), used.count(36)) == (3, 4)


@pytest.fixture(scope="module")
def episode():
    """A tiny FSG-Net (PrototypeFSS + shrunk heads) in both frameworks, with the same random weights."""
    size, k = 33, 2
    small = dict(fss_name="prototype_fss", fss={"filters": 8}, internal_size=27,
                 backbone={"filters": (2, 4, 8, 16, 32)}, angle={"filters": (2, 4, 8, 16, 32)},
                 width={"filters": (2, 4, 8, 16, 32)}, width_classes=15)
    model = models.build("fsgnet", **small)
    tparts = {
        "fss": tr.TorchPrototypeFSS(8),
        "backbone": tr.TorchBackbone((1, 2, 4, 8, 16, 32, 2), internal_size=27),
        "angle": tr.TorchDepthLogitsHead((3, 2, 4, 8, 16, 32, 18)),
        "width": tr.TorchDepthLogitsHead((3, 2, 4, 8, 16, 32, 15)),
        "quality": tr.TorchQuality(internal_size=27),
    }
    for i, m in enumerate(tparts.values()):
        tr.randomize_(m, 10 + i)
    tmodel = tr.TorchFSGNet(**tparts).eval()
    variables = torch_import.convert("fsgnet", {p: tr.state_dict_numpy(m) for p, m in tparts.items()}, **small)
    r = _rng(5)
    inputs = dict(
        rgb=r.normal(size=(2, size, size, 3)).astype(np.float32),
        depth=r.normal(size=(2, size, size, 1)).astype(np.float32),
        supports=r.normal(size=(2, k, size, size, 3)).astype(np.float32),
        masks=(r.random((2, k, size, size)) > 0.5).astype(np.float32),
        seeds=np.zeros((2, k, 5, 2), np.int32),
    )
    run = jax.jit(lambda v, *a: model.apply(v, *a, train=False))
    full = run(variables, inputs["rgb"], inputs["depth"], inputs["supports"], inputs["masks"], inputs["seeds"])
    return model, tmodel, variables, inputs, full


def test_fsgnet_params_tree_and_jitted_episode_parity(episode):
    model, tmodel, variables, x, out = episode
    assert set(variables["params"]) == {"fss", "backbone", "angle", "width", "quality"}
    with torch.no_grad():
        q, a, w = tmodel(tr.nchw(x["rgb"]), tr.nchw(x["depth"]),
                         torch.from_numpy(np.moveaxis(x["supports"], -1, 2).copy()), torch.from_numpy(x["masks"]))
    for key, want in (("quality", q), ("angle", a), ("width", w)):
        err = tr.relative_l2(out[key], tr.nhwc(want))
        assert err < TOL, f"{key}: {err:.2e}"
    assert out["angle"].shape == (2, 33, 33, 18) and out["width"].shape == (2, 33, 33, 15)


def test_cached_support_equals_full_episode(episode):
    model, _, variables, x, full = episode
    encode = jax.jit(lambda v, *a: model.apply(v, *a, method=model.encode_support))
    predict = jax.jit(lambda v, *a: model.apply(v, *a, method=model.predict_with_support))
    code = encode(variables, x["supports"], x["masks"], x["seeds"])
    cached = predict(variables, x["rgb"], x["depth"], code)
    for key in ("quality", "angle", "width", "fss"):
        np.testing.assert_allclose(cached[key], full[key], rtol=1e-5, atol=1e-5)


def test_bfloat16_close_to_float32(episode):
    _, _, variables, x, ref = episode
    args = (x["rgb"], x["depth"], x["supports"], x["masks"], x["seeds"])
    small = dict(fss_name="prototype_fss", fss={"filters": 8}, internal_size=27,
                 backbone={"filters": (2, 4, 8, 16, 32)}, angle={"filters": (2, 4, 8, 16, 32)},
                 width={"filters": (2, 4, 8, 16, 32)}, width_classes=15)
    bf = models.build("fsgnet", dtype="bfloat16", **small)
    got = jax.jit(lambda v, *a: bf.apply(v, *a, train=False))(variables, *args)
    assert got["quality"].dtype == jnp.bfloat16
    for key in ("quality", "angle", "width"):
        err = tr.relative_l2(np.asarray(got[key], np.float32), ref[key])
        assert err < 0.05, f"{key}: bf16 relative error {err:.3f}"


def test_wrong_channel_count_is_a_clear_error():
    with pytest.raises(ValueError, match="fss_logits must be"):
        jax.eval_shape(models.build("quality").init, jax.random.PRNGKey(0), jnp.zeros((1, 9, 9, 2)),
                       jnp.zeros((1, 9, 9, 3)))
    with pytest.raises(ValueError, match="in_channels"):
        jax.eval_shape(models.build("angle").init, jax.random.PRNGKey(0), jnp.zeros((1, 9, 9, 1)),
                       jnp.zeros((1, 9, 9, 3)))


def test_heads_of_a_subset_and_per_part_train_mode(episode):
    """A stage's FSGNet (only some parts) computes the same maps as the full one; `train` given as part
    names runs only those in training mode: their batch statistics move, the others' stay put."""
    model, _, variables, x, full = episode
    fss = full["fss"]
    part = FSGNet(backbone=model.backbone, angle=model.angle)
    sub = {c: {m: t[m] for m in ("backbone", "angle") if m in t} for c, t in variables.items()}
    out = jax.jit(lambda v, d: part.apply(v, d, method=part.heads))(sub, x["depth"])
    assert sorted(out) == ["angle", "backbone"]
    np.testing.assert_array_equal(out["angle"], full["angle"])
    both = FSGNet(backbone=model.backbone, quality=model.quality)
    sub = {c: {m: t[m] for m in ("backbone", "quality") if m in t} for c, t in variables.items()}
    out, upd = jax.jit(lambda v, d, f: both.apply(v, d, f, train=frozenset({"quality"}), method=both.heads,
                                                  mutable=["batch_stats"]))(sub, x["depth"], fss)
    np.testing.assert_array_equal(out["backbone"], full["backbone"])  # eval mode: the same logits
    assert not np.allclose(out["quality"], full["quality"])  # batch statistics instead of running ones
    stats = upd["batch_stats"]
    same = jax.tree.map(np.array_equal, stats["backbone"], variables["batch_stats"]["backbone"])
    moved = jax.tree.map(np.array_equal, stats["quality"], variables["batch_stats"]["quality"])
    assert all(jax.tree.leaves(same)) and not any(jax.tree.leaves(moved))


def test_build_passes_the_cpu_ops_which_compute_what_the_plain_ones_do():
    """`models.build` gives a module the `models.cpu` conv / norm (here: the multiply-add convolutions of the
    1- and 2-channel levels and the custom-gradient BatchNorm); the same module with flax's `nn.Conv` and the
    plain `BatchNorm` gives the same train-mode output, running statistics and gradients."""
    built = models.build("backbone", filters=(2, 4, 4, 4, 4), internal_size=35)  # n >= 16 at the 2 px level
    assert (built.conv, built.norm) == (cpu.Conv, cpu.BatchNorm)
    plain = built.clone(conv=nn.Conv, norm=BatchNorm)
    depth = jnp.asarray(_rng(3).normal(size=(4, 30, 30, 1)), jnp.float32)
    variables = built.init(jax.random.PRNGKey(0), depth)

    def loss(module):
        def f(params):
            out, new = module.apply({**variables, "params": params}, depth, train=True, mutable=["batch_stats"])
            return (out * out).sum(), new["batch_stats"]
        return jax.jit(jax.value_and_grad(f, has_aux=True))(variables["params"])

    (l_cpu, stats_cpu), g_cpu = loss(built)
    (l_plain, stats_plain), g_plain = loss(plain)
    np.testing.assert_allclose(l_cpu, l_plain, rtol=1e-5)
    for a, b in zip(jax.tree.leaves((stats_cpu, g_cpu)), jax.tree.leaves((stats_plain, g_plain))):
        assert tr.relative_l2(a, b) < 1e-4  # float32 rounding of two summation orders
