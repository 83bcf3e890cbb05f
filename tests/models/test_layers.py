"""Exact PyTorch-semantics resampling helpers (fsg_jax/models/layers.py) and the convolution dispatch
(fsg_jax/models/cpu/conv_dispatch.py)."""

import numpy as np
import pytest

from fsg_jax.models.layers import (adaptive_avg_pool, adaptive_pool_matrix, bilinear_matrix, max_pool_2x2,
                                   resize_bilinear, resize_nearest)


def test_bilinear_matrix_hand_values():
    # align_corners=True, 2 -> 3: src = 0, 0.5, 1
    np.testing.assert_allclose(bilinear_matrix(2, 3, True), [[1, 0], [0.5, 0.5], [0, 1]])
    # align_corners=False, 2 -> 4: src = (i + 0.5) / 2 - 0.5 = -0.25 (clamped to 0), 0.25, 0.75, 1.25 (edge)
    np.testing.assert_allclose(bilinear_matrix(2, 4, False), [[1, 0], [0.75, 0.25], [0.25, 0.75], [0, 1]])
    # 473 -> 60 with align_corners=True is exactly every 8th pixel (what makes ASGNet's mask binary)
    m = bilinear_matrix(473, 60, True)
    assert np.array_equal(np.argmax(m, 1), np.arange(60) * 8) and np.array_equal(m.max(1), np.ones(60))
    assert bilinear_matrix(5, 1, True).tolist() == [[1, 0, 0, 0, 0]]


def test_adaptive_pool_hand_values():
    # 5 -> 3 bins [0, 2), [1, 4), [3, 5): overlapping, like PyTorch
    np.testing.assert_allclose(adaptive_pool_matrix(5, 3), [[.5, .5, 0, 0, 0], [0, 1 / 3, 1 / 3, 1 / 3, 0],
                                                            [0, 0, 0, .5, .5]], rtol=1e-6)
    # 60 -> 8: windows of 8 with stride 7.5
    m = adaptive_pool_matrix(60, 8)
    assert [(r > 0).sum() for r in m] == [8] * 8 and np.nonzero(m[1])[0][0] == 7


def test_against_torch():
    torch = pytest.importorskip("torch")
    F = torch.nn.functional
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 13, 11, 3)).astype(np.float32)
    xt = torch.from_numpy(x).permute(0, 3, 1, 2)
    to_nhwc = lambda t: t.permute(0, 2, 3, 1).numpy()
    for size in [(25, 21), (4, 3), (13, 11), (1, 1), (7, 30)]:
        for ac in (True, False):
            want = to_nhwc(F.interpolate(xt, size=size, mode="bilinear", align_corners=ac))
            np.testing.assert_allclose(np.asarray(resize_bilinear(x, size, ac)), want, atol=5e-7, rtol=0)
        want = to_nhwc(F.interpolate(xt, size=size, mode="nearest"))
        np.testing.assert_array_equal(np.asarray(resize_nearest(x, size)), want)
    for size in [(1, 1), (6, 5), (4, 8), (13, 11), (2, 3)]:
        want = to_nhwc(torch.nn.AdaptiveAvgPool2d(size)(xt))
        np.testing.assert_allclose(np.asarray(adaptive_avg_pool(x, size)), want, atol=2e-6, rtol=1e-5)
    # The FEM's bins at FSG-Net's 91 x 91 features.
    y = rng.normal(size=(1, 91, 91, 2)).astype(np.float32)
    yt = torch.from_numpy(y).permute(0, 3, 1, 2)
    for b in (45, 22, 11):
        np.testing.assert_allclose(np.asarray(adaptive_avg_pool(y, (b, b))),
                                   to_nhwc(torch.nn.AdaptiveAvgPool2d(b)(yt)), atol=2e-6)


def _torch_weights(torch, n_in, n_out, align_corners):
    """torch's 1-D interpolation matrix: interpolate the identity (w * 1 + w' * 0 is exact)."""
    eye = torch.eye(n_in).reshape(n_in, 1, n_in, 1).expand(n_in, 1, n_in, 2).contiguous()
    got = torch.nn.functional.interpolate(eye, size=(n_out, 2), mode="bilinear", align_corners=align_corners)
    return got[:, 0, :, 0].T.numpy()


SIZES = [(91, 45), (721, 512), (512, 721), (45, 91), (91, 22), (60, 8), (721, 91), (13, 25), (2, 4), (5, 1)]


@pytest.mark.parametrize("align_corners", [True, False])
def test_bilinear_weights_equal_torch_float32_arithmetic(align_corners):
    """The weights are torch's bit for bit (float32 source coordinates, FMA for align_corners=False)."""
    torch = pytest.importorskip("torch")
    for n_in, n_out in SIZES:
        np.testing.assert_array_equal(bilinear_matrix(n_in, n_out, align_corners),
                                      _torch_weights(torch, n_in, n_out, align_corners), err_msg=f"{n_in}->{n_out}")


@pytest.mark.parametrize("align_corners", [True, False])
def test_resize_equals_torch_to_float32_rounding(align_corners):
    """Same weights, same (width-then-height) order: outputs differ only by the last bit of a sum
    (torch fuses multiply-adds), i.e. by <= 2 float32 ulps of the input's magnitude."""
    torch = pytest.importorskip("torch")
    F = torch.nn.functional
    rng = np.random.default_rng(1)
    for n_in, n_out in [(91, 45), (721, 512), (512, 721), (45, 91)]:
        x = rng.normal(size=(1, n_in, n_in, 1)).astype(np.float32)
        want = F.interpolate(torch.from_numpy(x).permute(0, 3, 1, 2), size=(n_out, n_out), mode="bilinear",
                             align_corners=align_corners).permute(0, 2, 3, 1).numpy()
        got = np.asarray(resize_bilinear(x, (n_out, n_out), align_corners))
        err = np.abs(got - want).max()
        assert err <= 2 * np.finfo(np.float32).eps * np.abs(x).max(), (n_in, n_out, err)


def test_size_errors():
    with pytest.raises(ValueError, match="sizes must be >= 1"):
        bilinear_matrix(0, 3, True)
    with pytest.raises(ValueError, match="sizes must be >= 1"):
        adaptive_pool_matrix(4, 0)


def test_max_pool_2x2_hand_case_first_maximum_takes_the_gradient():
    import jax
    import jax.numpy as jnp

    # one 3x5 channel: windows [[1,3],[3,0]] and [[2,2],[2,2]] (ties), the last row / column dropped
    x = jnp.array([[1, 3, 2, 2, 9], [3, 0, 2, 2, 9], [9, 9, 9, 9, 9]], jnp.float32)[None, :, :, None]
    np.testing.assert_array_equal(np.asarray(max_pool_2x2(x))[0, :, :, 0], [[3, 2]])
    g = jax.grad(lambda v: (max_pool_2x2(v)[..., 0] * jnp.array([[[10.0, 20.0]]])).sum())(x)
    np.testing.assert_array_equal(np.asarray(g)[0, :, :, 0],
                                  [[0, 10, 20, 0, 0], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]])


@pytest.mark.parametrize("shape", [(2, 9, 7, 3), (1, 16, 16, 4)])
def test_max_pool_2x2_equals_torch_forward_and_gradient(shape):
    torch = pytest.importorskip("torch")
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    x = rng.integers(0, 4, shape).astype(np.float32)  # few values: many ties inside windows
    w = rng.standard_normal((shape[0], shape[1] // 2, shape[2] // 2, shape[3])).astype(np.float32)
    xt = torch.from_numpy(x.transpose(0, 3, 1, 2).copy()).requires_grad_(True)
    yt = torch.nn.functional.max_pool2d(xt, 2)
    (yt * torch.from_numpy(w.transpose(0, 3, 1, 2).copy())).sum().backward()
    y, vjp = jax.vjp(max_pool_2x2, jnp.asarray(x))
    np.testing.assert_array_equal(np.asarray(y), yt.detach().numpy().transpose(0, 2, 3, 1))
    np.testing.assert_array_equal(np.asarray(vjp(jnp.asarray(w))[0]), xt.grad.numpy().transpose(0, 2, 3, 1))
    yb = max_pool_2x2(jnp.asarray(x, jnp.bfloat16))
    assert yb.dtype == jnp.bfloat16 and np.array_equal(np.asarray(yb, np.float32), np.asarray(y))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_max_pool_2x2_forward_equals_reduce_window(dtype):
    """The inference path (strided-slice maxima, no gradient) under jit equals XLA's 2x2 reduce_window,
    with odd sizes, -inf entries and ties."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(1)
    x = rng.integers(-3, 3, (2, 13, 11, 5)).astype(np.float32)
    x[0, :2, :2, 0] = -np.inf  # an all -inf window
    x = jnp.asarray(x, dtype)
    want = jax.lax.reduce_window(x, jnp.array(-jnp.inf, dtype), jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")
    got = jax.jit(max_pool_2x2)(x)
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(want, np.float32))


def test_max_pool_2x2_gradient_inside_a_jitted_unet_equals_reduce_window_autodiff(monkeypatch):
    """Regression: the first version found the argmax again in the backward pass from ``x == max``; inside
    a jitted UNet, XLA recomputed ``x`` there with other rounding and the gradients were 30 % off."""
    import flax.linen as nn
    import jax
    import jax.numpy as jnp

    from fsg_jax.models import fsgnet, unet

    model = fsgnet.Angle(filters=(4, 8, 8, 8, 8), num_classes=3)
    rng = np.random.default_rng(0)
    depth = jnp.asarray(rng.uniform(1, 3, (2, 37, 37, 1)), jnp.float32)
    back = jnp.asarray(rng.standard_normal((2, 37, 37, 2)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((2, 37, 37, 3)), jnp.float32)
    v = model.init(jax.random.PRNGKey(0), depth, back)

    def grads():
        def loss(p):
            out, _ = model.apply({"params": p, "batch_stats": v["batch_stats"]}, depth, back, train=True,
                                 mutable=["batch_stats"])
            return (out * w).sum()
        return jax.jit(jax.grad(loss))(v["params"])

    ours = grads()
    monkeypatch.setattr(unet, "max_pool_2x2", lambda x: nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID"))
    ref = grads()
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ours), jax.tree_util.tree_leaves(ref)):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        assert np.linalg.norm(a - b) <= 1e-5 * np.linalg.norm(b) + 1e-12, jax.tree_util.keystr(path)


def test_matrix_taps_reproduce_the_matrix():
    from fsg_jax.models.layers import matrix_taps

    for m in (bilinear_matrix(7, 13, True), bilinear_matrix(721, 512, False), adaptive_pool_matrix(5, 3),
              np.zeros((3, 4), np.float32)):
        index, weight = matrix_taps(m)
        dense = np.zeros_like(m)
        for k in range(index.shape[0]):
            np.add.at(dense, (np.arange(m.shape[0]), index[k]), weight[k])
        np.testing.assert_array_equal(dense, m)
    index, weight = matrix_taps(bilinear_matrix(2, 3, True))  # rows [1,0], [.5,.5], [0,1]
    assert index.shape == (2, 3) and weight[:, 1].tolist() == [0.5, 0.5] and weight[1, 0] == 0


@pytest.mark.parametrize("shape,size,align_corners", [((2, 9, 7, 3), (18, 14), True), ((1, 23, 23, 2), (16, 16), False),
                                                      ((1, 11, 91, 2), (721, 45), True), ((2, 5, 6, 1), (1, 1), False)])
def test_resize_gradient_is_the_transposed_interpolation(shape, size, align_corners):
    """The gathers' custom gradient equals the dense formulation's: M_h^T G M_w per channel (float64)."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    x = rng.standard_normal(shape).astype(np.float32)
    g = rng.standard_normal((shape[0], size[0], size[1], shape[3])).astype(np.float32)
    mh = bilinear_matrix(shape[1], size[0], align_corners).astype(np.float64)
    mw = bilinear_matrix(shape[2], size[1], align_corners).astype(np.float64)
    y, vjp = jax.vjp(lambda v: resize_bilinear(v, size, align_corners), jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(y), np.einsum("oh,pw,bhwc->bopc", mh, mw, x), atol=2e-6)
    np.testing.assert_allclose(np.asarray(vjp(jnp.asarray(g))[0]), np.einsum("oh,pw,bopc->bhwc", mh, mw, g),
                               atol=1e-5)
    # and inside jit (the cached custom_vjp function is shared between traces)
    gj = jax.jit(jax.grad(lambda v: (resize_bilinear(v, size, align_corners) * g).sum()))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(gj), np.einsum("oh,pw,bopc->bhwc", mh, mw, g), atol=1e-5)


CONV_CASES = [  # (input shape, kernel shape, strides, padding, dilation)
    ((2, 13, 11, 1), (3, 3, 1, 8), (1, 1), ((1, 1), (1, 1)), (1, 1)),
    ((1, 17, 16, 3), (3, 3, 3, 5), (2, 2), ((1, 1), (1, 1)), (1, 1)),
    ((1, 15, 15, 4), (3, 3, 4, 6), (1, 1), ((2, 2), (2, 2)), (2, 2)),
    ((2, 9, 10, 2), (1, 3, 2, 3), (1, 2), ((0, 0), (1, 0)), (1, 1)),
    ((1, 8, 8, 4), (1, 1, 4, 7), (1, 1), ((0, 0), (0, 0)), (1, 1)),
    # wider inputs smaller than the (dilated) kernel: one matmul of the taps' slices
    ((2, 2, 2, 6), (3, 3, 6, 5), (1, 1), ((1, 1), (1, 1)), (1, 1)),
    ((1, 1, 1, 8), (3, 3, 8, 4), (1, 1), ((1, 1), (1, 1)), (1, 1)),
    ((1, 4, 5, 6), (3, 3, 6, 3), (1, 1), ((2, 2), (2, 2)), (2, 2)),
    ((1, 2, 7, 5), (3, 3, 5, 4), (2, 1), ((1, 1), (0, 2)), (1, 1)),
    # "same" ones with more output channels than the native forward takes: the matmul, and for the 1x1
    # input only its centre tap (the others read padding alone)
    ((2, 2, 2, 6), (3, 3, 6, 72), (1, 1), ((1, 1), (1, 1)), (1, 1)),
    ((2, 1, 1, 6), (3, 3, 6, 72), (1, 1), ((1, 1), (1, 1)), (1, 1)),
]


@pytest.mark.parametrize("xs,ws,strides,padding,dilation", CONV_CASES)
def test_rewritten_convolution_equals_xla_convolution_and_its_gradient(xs, ws, strides, padding, dilation):
    """`conv_general_dilated` computes few-channel convolutions as multiply-adds and convolutions of inputs
    smaller than the kernel as a matmul: same values (float32 rounding) and the same gradients as
    lax.conv_general_dilated, strided, dilated and asymmetric padding, and bfloat16 in, bfloat16 out."""
    import jax
    import jax.numpy as jnp

    from fsg_jax.models.cpu import conv_dispatch

    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.standard_normal(xs), jnp.float32)
    w = jnp.asarray(rng.standard_normal(ws), jnp.float32)
    dn = jax.lax.conv_dimension_numbers(xs, ws, ("NHWC", "HWIO", "NHWC"))
    ours = lambda a, b: conv_dispatch.conv_general_dilated(a, b, strides, padding,  # noqa: E731
                                                           rhs_dilation=dilation, dimension_numbers=dn)
    ref = lambda a, b: jax.lax.conv_general_dilated(a, b, strides, padding, rhs_dilation=dilation,  # noqa: E731
                                                    dimension_numbers=dn, precision="highest")
    y, want = jax.jit(ours)(x, w), ref(x, w)
    np.testing.assert_allclose(np.asarray(y), np.asarray(want), atol=1e-5, rtol=1e-5)
    g = jnp.asarray(rng.standard_normal(y.shape), jnp.float32)
    got = jax.jit(jax.grad(lambda a, b: (ours(a, b) * g).sum(), (0, 1)))(x, w)
    exp = jax.grad(lambda a, b: (ref(a, b) * g).sum(), (0, 1))(x, w)
    for a, b in zip(got, exp):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4, rtol=1e-5)
    yb = conv_dispatch.conv_general_dilated(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), strides, padding,
                                            rhs_dilation=dilation, dimension_numbers=dn)
    assert yb.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(yb, np.float32), np.asarray(want), atol=0.1, rtol=0.02)


def cpu_primitives(jaxpr, branch="cpu"):
    """The primitives of a jaxpr with each `platform_dependent` cond replaced by its `branch` ('cpu' or
    'default'): what the program holds when lowered for the CPU, or for any other platform."""
    names = []
    for e in jaxpr.eqns:
        if e.primitive.name == "cond" and e.params.get("branches_platforms") is not None:
            platforms = e.params["branches_platforms"]
            i = next(i for i, p in enumerate(platforms) if (p is None) == (branch == "default")
                     and (p is None or "cpu" in p))
            names += cpu_primitives(e.params["branches"][i].jaxpr, branch)
        elif e.primitive.name != "platform_index":
            names.append(e.primitive.name)
    return names


def _dispatch_jaxpr(cin, k=3, size=8, cout=4, padding=((1, 1), (1, 0))):
    import jax
    import jax.numpy as jnp

    from fsg_jax.models.cpu import conv_dispatch

    x, w = jnp.zeros((1, size, size, cin)), jnp.zeros((k, k, cin, cout))
    dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    return jax.make_jaxpr(lambda a, b: conv_dispatch.conv_general_dilated(a, b, (1, 1), padding,
                                                                         dimension_numbers=dn))(x, w)


def test_conv_dispatch_rewrites_only_few_channel_and_smaller_than_kernel_inputs_and_only_on_the_cpu():
    from fsg_jax.models.cpu import conv_dispatch

    def primitives(*args, **kwargs):
        # asymmetric padding: not the "same" convolutions of the native kernels (test_native_conv.py)
        return set(cpu_primitives(_dispatch_jaxpr(*args, **kwargs)))

    fma = conv_dispatch.MAX_FMA_CHANNELS
    assert "custom_vjp_call" in primitives(fma)
    assert primitives(fma + 1) == {"conv_general_dilated"}
    assert primitives(2, k=5) == {"conv_general_dilated"}  # 25 taps > MAX_FMA_TAPS
    small = primitives(fma + 1, size=2)  # 2x2 input, 3x3 kernel
    assert "dot_general" in small and "conv_general_dilated" not in small
    assert primitives(fma + 1, size=3) == {"conv_general_dilated"}
    # any other platform: XLA's convolution, whatever the CPU does
    for args in ((fma,), (fma + 1, 3, 2)):
        assert cpu_primitives(_dispatch_jaxpr(*args), "default") == ["conv_general_dilated"]


def test_inputs_smaller_than_the_kernel_are_one_matmul_over_the_taps_that_read_input():
    """A 2x2 and a 1x1 input under a 3x3 "same" kernel with more output channels than the native forward
    pass takes (ASGNet's pyramid bins, 256 -> 256): one dot, no XLA convolution (which computes them as the
    kernel convolved by the image), on the CPU; the 1x1 input's dot contracts the centre tap alone."""
    def dots(size, cin=16, cout=128):
        jaxpr = _dispatch_jaxpr(cin, size=size, cout=cout, padding=((1, 1), (1, 1)))
        eqns = [e for e in jaxpr.eqns if e.primitive.name == "cond"]
        assert len(eqns) == 1
        branch = eqns[0].params["branches"][[p is not None for p in eqns[0].params["branches_platforms"]].index(True)]
        names = {e.primitive.name for e in branch.jaxpr.eqns}
        assert "conv_general_dilated" not in names and "custom_vjp_call" not in names, names
        return [e.invars[0].aval.shape[-1] for e in branch.jaxpr.eqns if e.primitive.name == "dot_general"]

    assert dots(2) == [9 * 16]
    assert dots(1) == [16]
