"""Exact PyTorch-semantics resampling helpers (NHWC).

`jax.image.resize` differs from PyTorch's `F.interpolate` (it antialiases when downsampling and has no
align-corners mode), and PyTorch's adaptive pooling uses overlapping bins. These helpers build the
interpolation / pooling matrices on the host (shapes are static) and apply them as two small matmuls, which
XLA turns into fast dot products and which are exact to float32 rounding.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=None)
def bilinear_matrix(in_size: int, out_size: int, align_corners: bool) -> np.ndarray:
    """(out_size, in_size) float32 matrix of 1-D linear interpolation weights, PyTorch semantics.

    align_corners=True:  src = i * (in - 1) / (out - 1)   (src = 0 when out == 1)
    align_corners=False: src = (i + 0.5) * in / out - 0.5, clamped at 0 (PyTorch clamps negatives)
    """
    if in_size < 1 or out_size < 1:
        raise ValueError(f"resize sizes must be >= 1, got in={in_size}, out={out_size}")
    i = np.arange(out_size, dtype=np.float64)
    if align_corners:
        scale = (in_size - 1) / (out_size - 1) if out_size > 1 else 0.0
        src = i * scale
    else:
        src = np.maximum((i + 0.5) * (in_size / out_size) - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
    i1 = np.minimum(i0 + 1, in_size - 1)
    lam = src - i0
    m = np.zeros((out_size, in_size), np.float64)
    np.add.at(m, (np.arange(out_size), i0), 1.0 - lam)
    np.add.at(m, (np.arange(out_size), i1), lam)
    return m.astype(np.float32)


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
    """Apply (Ho,H) along axis 1 and (Wo,W) along axis 2 of an NHWC array, keeping its dtype."""
    mh = jnp.asarray(mh, x.dtype)
    mw = jnp.asarray(mw, x.dtype)
    y = jnp.einsum("oh,bhwc->bowc", mh, x, precision="highest")
    return jnp.einsum("pw,bowc->bopc", mw, y, precision="highest")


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
