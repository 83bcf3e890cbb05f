"""Exact PyTorch-semantics resampling and pooling helpers (NHWC).

`jax.image.resize` differs from PyTorch's `F.interpolate` (it antialiases when downsampling and has no
align-corners mode), and PyTorch's adaptive pooling uses overlapping bins. These helpers build the
interpolation / pooling matrices on the host (shapes are static) and apply them as two small matmuls, which
XLA turns into fast dot products and which are exact to float32 rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=None)
def bilinear_matrix(in_size: int, out_size: int, align_corners: bool) -> np.ndarray:
    """(out_size, in_size) float32 matrix of 1-D linear interpolation weights, PyTorch semantics.

    Reproduces ATen's float32 arithmetic (`area_pixel_compute_scale`, `area_pixel_compute_source_index`,
    `guard_index_and_lambda` in UpSample.h), so the weights equal torch's bit for bit:
      align_corners=True:  scale = float32(in - 1) / float32(out - 1) (0 when out == 1), src = scale * i
      align_corners=False: scale = float32(in) / float32(out), src = max(fma(scale, i + 0.5, -0.5), 0)
      i0 = min(floor(src), in - 1), i1 = min(i0 + 1, in - 1), lambda = clip(src - i0, 0, 1),
      weights (1 - lambda, lambda), every operation rounded to float32.
    """
    if in_size < 1 or out_size < 1:
        raise ValueError(f"resize sizes must be >= 1, got in={in_size}, out={out_size}")
    f32 = np.float32
    i = np.arange(out_size).astype(f32)
    if align_corners:
        scale = f32(in_size - 1) / f32(out_size - 1) if out_size > 1 else f32(0.0)
        src = f32(scale) * i
    else:
        scale = f32(in_size) / f32(out_size)
        # ATen's `scale * (i + 0.5) - 0.5` is contracted to one fused multiply-add in torch's CPU build
        # (measured: rounding the product first differs by up to 1.5e-5 at 512 -> 721). The float64
        # product of two float32 values is exact, so this rounds once, like the FMA.
        src = np.maximum((np.float64(scale) * (i + f32(0.5)).astype(np.float64) - 0.5).astype(f32), f32(0.0))
    src = src.astype(f32)
    i0 = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
    i1 = np.minimum(i0 + 1, in_size - 1)
    lam = np.clip(src - i0.astype(f32), f32(0.0), f32(1.0)).astype(f32)
    m = np.zeros((out_size, in_size), f32)
    np.add.at(m, (np.arange(out_size), i0), (f32(1.0) - lam).astype(f32))
    np.add.at(m, (np.arange(out_size), i1), lam)
    return m


@functools.lru_cache(maxsize=None)
def adaptive_pool_matrix(in_size: int, out_size: int) -> np.ndarray:
    """(out_size, in_size) averaging matrix with PyTorch's adaptive bins [floor(i*in/out), ceil((i+1)*in/out))."""
    if in_size < 1 or out_size < 1:
        raise ValueError(f"pool sizes must be >= 1, got in={in_size}, out={out_size}")
    m = np.zeros((out_size, in_size), np.float64)
    for i in range(out_size):
        start = (i * in_size) // out_size
        end = -((-(i + 1) * in_size) // out_size)  # ceil
        m[i, start:end] = 1.0 / (end - start)
    return m.astype(np.float32)


def _apply_separable(x: jnp.ndarray, mh: np.ndarray, mw: np.ndarray) -> jnp.ndarray:
    """Apply (Wo,W) along axis 2, then (Ho,H) along axis 1 of an NHWC array, keeping its dtype.

    Width first, as ATen's separable CPU kernel nests it (h-weights outside, w-weights inside), so that
    bilinear resizes round like torch's.
    """
    mh = jnp.asarray(mh, x.dtype)
    mw = jnp.asarray(mw, x.dtype)
    y = jnp.einsum("pw,bhwc->bhpc", mw, x, precision="highest")
    return jnp.einsum("oh,bhpc->bopc", mh, y, precision="highest")


def resize_bilinear(x: jnp.ndarray, size: tuple[int, int], align_corners: bool) -> jnp.ndarray:
    """`F.interpolate(x, size, mode='bilinear', align_corners=...)` for NHWC `x` (no antialiasing)."""
    h, w = x.shape[1], x.shape[2]
    oh, ow = int(size[0]), int(size[1])
    if (oh, ow) == (h, w):
        return x
    return _apply_separable(x, bilinear_matrix(h, oh, align_corners), bilinear_matrix(w, ow, align_corners))


def adaptive_avg_pool(x: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """`nn.AdaptiveAvgPool2d(size)` for NHWC `x`, with PyTorch's (possibly overlapping) bins."""
    h, w = x.shape[1], x.shape[2]
    return _apply_separable(x, adaptive_pool_matrix(h, int(size[0])), adaptive_pool_matrix(w, int(size[1])))


def resize_nearest(x: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """`F.interpolate(x, size, mode='nearest')` for NHWC `x`: src = floor(i * in / out)."""
    h, w = x.shape[1], x.shape[2]
    rows = np.minimum((np.arange(size[0]) * h) // size[0], h - 1)
    cols = np.minimum((np.arange(size[1]) * w) // size[1], w - 1)
    return x[:, rows][:, :, cols]


def _reduce_window_max_2x2(x: jnp.ndarray) -> jnp.ndarray:
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")


@jax.custom_vjp
def max_pool_2x2(x: jnp.ndarray) -> jnp.ndarray:
    """`nn.MaxPool2d(2)` on NHWC: 2x2 windows, stride 2, odd sizes floored (last row / column dropped).

    The forward pass is XLA's reduce_window. The gradient is PyTorch's: each window's gradient goes to its
    first maximum in row-major order, the dropped row / column get zero. It is a one-hot of the argmax
    that the forward pass saves, because the reduce_window gradient (select_and_scatter) is slow on XLA:CPU:
    4-12x slower on (4, 65..512, 65..512, 8..32) inputs. (The index is saved rather than found again from
    ``x == max`` in the backward pass: XLA may recompute ``x`` there with other rounding, and then no
    element equals the saved maximum.)
    """
    return _reduce_window_max_2x2(x)


def _window_values(x: jnp.ndarray) -> jnp.ndarray:
    """(B, H, W, C) -> (B, H//2, W//2, C, 4): each 2x2 window's values in row-major order (odd sizes floored)."""
    b, h, w, c = x.shape
    x = x[:, : h // 2 * 2, : w // 2 * 2].reshape(b, h // 2, 2, w // 2, 2, c)
    return jnp.stack([x[:, :, 0, :, 0], x[:, :, 0, :, 1], x[:, :, 1, :, 0], x[:, :, 1, :, 1]], axis=-1)


def _max_pool_fwd(x):
    values = _window_values(x)
    index = jnp.argmax(values, axis=-1).astype(jnp.int8)  # first maximum, as PyTorch
    return values.max(axis=-1), (index, x.shape)


def _max_pool_bwd(res, g):
    index, (b, h, w, c) = res
    onehot = index[..., None] == jnp.arange(4, dtype=jnp.int8)
    gx = jnp.where(onehot, g[..., None], jnp.zeros((), g.dtype))  # (B, H2, W2, C, 4)
    gx = gx.reshape(b, h // 2, w // 2, c, 2, 2).transpose(0, 1, 4, 2, 5, 3).reshape(b, h // 2 * 2, w // 2 * 2, c)
    return (jnp.pad(gx, ((0, 0), (0, h - gx.shape[1]), (0, w - gx.shape[2]), (0, 0))),)


max_pool_2x2.defvjp(_max_pool_fwd, _max_pool_bwd)
