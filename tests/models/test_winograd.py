"""Winograd F(4x4, 3x3) convolutions: the transform identity, values against a float64 direct sum, the
gradient, and which convolutions `models.cpu.conv_dispatch.conv_general_dilated` sends to it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsg_jax.models.cpu import conv_dispatch, winograd


def correlate_f64(x, w, padding, dilation):
    """Direct float64 sum over the 9 taps (NHWC x, HWIO w), the definition of a dilated cross-correlation."""
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)
    (pt, pb), (pl, pr) = padding
    xp = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    d = dilation
    ho, wo = xp.shape[1] - 2 * d, xp.shape[2] - 2 * d
    out = np.zeros(x.shape[:1] + (ho, wo, w.shape[-1]))
    for ky in range(3):
        for kx in range(3):
            out += np.einsum("nhwc,co->nhwo", xp[:, ky * d:ky * d + ho, kx * d:kx * d + wo], w[ky, kx])
    return out


def rel_l2(a, b):
    return float(np.linalg.norm(np.asarray(a, np.float64) - b) / np.linalg.norm(b))


def test_transform_matrices_compute_the_1d_correlation():
    # A^T [(G g) * (B^T d)] = the 4 outputs of correlating a 6-sample input with a 3-tap filter.
    r = np.random.default_rng(0)
    for _ in range(20):
        d, g = r.normal(size=6), r.normal(size=3)
        expected = np.array([d[k:k + 3] @ g for k in range(4)])
        np.testing.assert_allclose(winograd.A_T @ ((winograd.G @ g) * (winograd.B_T @ d)), expected, atol=1e-12)


@pytest.mark.parametrize("shape, padding, dilation", [
    ((1, 9, 9, 8, 16), ((1, 1), (1, 1)), 1),        # one tile row plus a partial one
    ((2, 13, 11, 16, 8), ((1, 1), (1, 1)), 1),      # batch 2, odd non-square sides
    ((1, 11, 11, 8, 8), ((2, 2), (2, 2)), 2),       # ResNet layer3: dilation 2
    ((1, 17, 12, 4, 8), ((4, 4), (4, 4)), 4),       # layer4: dilation 4, sides not multiples of d
    ((1, 7, 10, 8, 4), ((0, 2), (1, 0)), 1),        # asymmetric padding
    ((1, 5, 5, 8, 8), ((0, 0), (0, 0)), 1),         # valid: a 3 x 3 output, one partial tile
    ((3, 6, 6, 8, 8), ((1, 1), (1, 1)), 3),         # dilation 3 on a small image
])
def test_winograd_equals_float64_direct_sum(shape, padding, dilation):
    n, h, w, c, co = shape
    r = np.random.default_rng(sum(shape))
    x = r.normal(size=(n, h, w, c)).astype(np.float32)
    k = (r.normal(size=(3, 3, c, co)) / np.sqrt(9 * c)).astype(np.float32)
    want = correlate_f64(x, k, padding, dilation)
    got = jax.jit(lambda a, b: winograd.winograd_conv3x3(a, b, padding, dilation))(x, k)
    direct = winograd.direct_conv3x3(x, k, padding, dilation)
    assert got.shape == want.shape == direct.shape
    assert rel_l2(got, want) < 4e-6
    assert rel_l2(direct, want) < 1e-6


def test_gradient_is_the_direct_convolutions():
    r = np.random.default_rng(1)
    x = jnp.asarray(r.normal(size=(2, 10, 9, 8)).astype(np.float32))
    k = jnp.asarray(r.normal(size=(3, 3, 8, 16)).astype(np.float32))
    ct = jnp.asarray(r.normal(size=(2, 10, 9, 16)).astype(np.float32))
    pad = ((2, 2), (2, 2))
    loss = lambda f: lambda a, b: jnp.sum(f(a, b, pad, 2) * ct)  # noqa: E731
    gw = jax.jit(jax.grad(loss(winograd.conv3x3), argnums=(0, 1)))(x, k)
    gd = jax.jit(jax.grad(loss(winograd.direct_conv3x3), argnums=(0, 1)))(x, k)
    for a, b in zip(gw, gd):
        np.testing.assert_array_equal(a, b)
    # under differentiation the forward is the direct one below MIN_CHANNELS (8 -> 16 here) ...
    val, _ = jax.jit(jax.value_and_grad(loss(winograd.conv3x3)))(x, k)
    direct_val, winograd_val = (jax.jit(loss(f))(x, k) for f in (winograd.direct_conv3x3, winograd.winograd_conv3x3))
    assert direct_val != winograd_val  # the two forwards round differently, so the check below can tell them apart
    assert val == direct_val
    # ... and Winograd's from there on
    c = winograd.MIN_CHANNELS
    x2 = jnp.asarray(r.normal(size=(1, 9, 9, c)).astype(np.float32))
    k2 = jnp.asarray(r.normal(size=(3, 3, c, c)).astype(np.float32))
    ct2 = jnp.asarray(r.normal(size=(1, 9, 9, c)).astype(np.float32))
    loss2 = lambda f: lambda a, b: jnp.sum(f(a, b, pad, 2) * ct2)  # noqa: E731
    val2, _ = jax.jit(jax.value_and_grad(loss2(winograd.conv3x3)))(x2, k2)
    direct_val2, winograd_val2 = (jax.jit(loss2(f))(x2, k2) for f in (winograd.direct_conv3x3, winograd.winograd_conv3x3))
    assert direct_val2 != winograd_val2
    assert val2 == winograd_val2


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="kernel"):
        winograd.winograd_conv3x3(jnp.zeros((1, 8, 8, 4)), jnp.zeros((5, 5, 4, 4)), ((2, 2), (2, 2)))
    with pytest.raises(ValueError, match="padding"):
        winograd.winograd_conv3x3(jnp.zeros((1, 8, 8, 4)), jnp.zeros((3, 3, 4, 4)), ((-1, 1), (1, 1)))
    with pytest.raises(ValueError, match="smaller than the dilated kernel"):
        winograd.winograd_conv3x3(jnp.zeros((1, 3, 3, 4)), jnp.zeros((3, 3, 4, 4)), ((0, 0), (0, 0)), 2)


def _conv(x, w, pad=1, dil=1, stride=1):
    dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    return conv_dispatch.conv_general_dilated(x, w, (stride, stride), ((pad, pad), (pad, pad)),
                                              rhs_dilation=(dil, dil), dimension_numbers=dn)


def test_conv_dispatch_uses_winograd_only_where_it_pays(monkeypatch):
    calls = []
    real = winograd.conv3x3
    monkeypatch.setattr(winograd, "conv3x3", lambda *a: calls.append(a[2:]) or real(*a))
    c = winograd.MIN_CHANNELS
    side = winograd.MIN_SIDE
    r = np.random.default_rng(2)
    x = jnp.asarray(r.normal(size=(1, side, side, c)).astype(np.float32))
    w = jnp.asarray(r.normal(size=(3, 3, c, c)).astype(np.float32) / np.sqrt(9 * c))
    want = correlate_f64(x, w, ((2, 2), (2, 2)), 2)
    assert rel_l2(_conv(x, w, 2, 2), want) < 4e-6
    assert calls == [(((2, 2), (2, 2)), 2)]
    calls.clear()
    _conv(x, w, stride=2)                                            # strided
    _conv(x[..., : c // 2], w[:, :, : c // 2])                       # too few input channels
    _conv(x, w[..., : c // 2])                                      # too few output channels
    _conv(x[:, : side - 1, : side - 1], w)                           # too small
    _conv(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16))            # bfloat16 keeps the direct convolution
    _conv(x, w[:2, :2])                                              # not 3 x 3
    assert calls == []
    # fewer channels on a large output
    c2, big = winograd.MIN_CHANNELS_LARGE, winograd.LARGE_SIDE
    xl = jnp.asarray(r.normal(size=(1, big, big, c2)).astype(np.float32))
    wl = jnp.asarray(r.normal(size=(3, 3, c2, c2)).astype(np.float32) / np.sqrt(9 * c2))
    assert rel_l2(_conv(xl, wl), correlate_f64(xl, wl, ((1, 1), (1, 1)), 1)) < 4e-6
    assert calls == [(((1, 1), (1, 1)), 1)]
    _conv(xl[:, 1:, 1:], wl)                                        # one pixel short
    _conv(xl[..., : c2 // 2], wl[:, :, : c2 // 2])                   # too few channels even there
    assert len(calls) == 1
