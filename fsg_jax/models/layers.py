"""Exact PyTorch-semantics resampling and pooling helpers (NHWC).

`jax.image.resize` differs from PyTorch's `F.interpolate` (it antialiases when downsampling and has no
align-corners mode), and PyTorch's adaptive pooling uses overlapping bins. These helpers build the 1-D
interpolation / pooling matrices on the host (shapes are static) and apply them along the width, then the
height axis. A matrix with few non-zeros per row (bilinear: 2) is applied as that many static gathers and a
weighted sum (a dense matmul would multiply mostly zeros), with the transposed matrix's gathers as its
gradient (`_axis_op`): the exact transpose, deterministic on every backend (differentiating a gather gives a
scatter-add, whose float atomics on a GPU are not). Wider matrices (adaptive pooling to few bins) stay dense matmuls. Both are exact to float32 rounding.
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
        # (docs/fidelity.md). The float64 product of two float32 values is exact, so this rounds once,
        # like the FMA.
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


# Matrices with at most this many non-zeros per row (and per column, for the gradient) are applied as
# gathers; wider ones as dense matmuls (read when an operator is first built).
MAX_SPARSE_TAPS = 4


def matrix_taps(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(out, in) matrix -> (index, weight), each (K, out), K = most non-zeros in a row: row r of `m` @ v
    equals sum_k weight[k, r] * v[index[k, r]]. Missing taps have weight 0 and repeat a used index."""
    nonzero = m != 0
    k = max(1, int(nonzero.sum(1).max()))
    index = np.zeros((k, m.shape[0]), np.int32)
    weight = np.zeros((k, m.shape[0]), m.dtype)
    for r in range(m.shape[0]):
        cols = np.nonzero(nonzero[r])[0]
        index[:, r] = cols[-1] if len(cols) else 0
        index[: len(cols), r] = cols
        weight[: len(cols), r] = m[r, cols]
    return index, weight


def _gather_sum(x: jnp.ndarray, axis: int, index: np.ndarray, weight: np.ndarray) -> jnp.ndarray:
    shape = [1] * x.ndim
    shape[axis] = -1
    out = None
    for idx, w in zip(index, weight):
        term = jnp.take(x, jnp.asarray(idx), axis=axis, indices_are_sorted=True)
        term = term * jnp.asarray(w, x.dtype).reshape(shape)
        out = term if out is None else out + term
    return out


def _matrix(kind: str, n_in: int, n_out: int, align_corners: bool) -> np.ndarray:
    return bilinear_matrix(n_in, n_out, align_corners) if kind == "bilinear" else adaptive_pool_matrix(n_in, n_out)


@functools.lru_cache(maxsize=None)
def _axis_op(kind: str, n_in: int, n_out: int, align_corners: bool, axis: int):
    """`x -> m @ x` along `axis` of an NHWC array for the (n_out, n_in) matrix m of `kind`: gathers with the
    transpose's gathers as their (custom) gradient when m is sparse enough, else a dense matmul."""
    m = _matrix(kind, n_in, n_out, align_corners)
    nonzero = m != 0
    if max(nonzero.sum(1).max(), nonzero.sum(0).max()) > MAX_SPARSE_TAPS:
        spec = {1: "oh,bhwc->bowc", 2: "ow,bhwc->bhoc"}[axis]
        return lambda x: jnp.einsum(spec, jnp.asarray(m, x.dtype), x, precision="highest")
    fwd_taps, bwd_taps = matrix_taps(m), matrix_taps(np.ascontiguousarray(m.T))

    @jax.custom_vjp
    def op(x):
        return _gather_sum(x, axis, *fwd_taps)

    def op_fwd(x):
        return op(x), None

    def op_bwd(_, g):
        return (_gather_sum(g, axis, *bwd_taps),)

    op.defvjp(op_fwd, op_bwd)
    return op


def _apply_separable(x: jnp.ndarray, kind: str, size: tuple[int, int], align_corners: bool = False) -> jnp.ndarray:
    """Apply the (Wo,W) matrix along axis 2, then the (Ho,H) one along axis 1 of an NHWC array, keeping its dtype.

    Width first, as ATen's separable CPU kernel nests it (h-weights outside, w-weights inside), so that
    bilinear resizes round like torch's.
    """
    (h, w), (oh, ow) = x.shape[1:3], (int(size[0]), int(size[1]))
    y = _axis_op(kind, w, ow, align_corners, 2)(x)
    return _axis_op(kind, h, oh, align_corners, 1)(y)


def resize_bilinear(x: jnp.ndarray, size: tuple[int, int], align_corners: bool) -> jnp.ndarray:
    """`F.interpolate(x, size, mode='bilinear', align_corners=...)` for NHWC `x` (no antialiasing)."""
    h, w = x.shape[1], x.shape[2]
    oh, ow = int(size[0]), int(size[1])
    if (oh, ow) == (h, w):
        return x
    return _apply_separable(x, "bilinear", (oh, ow), bool(align_corners))


def adaptive_avg_pool(x: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """`nn.AdaptiveAvgPool2d(size)` for NHWC `x`, with PyTorch's (possibly overlapping) bins."""
    return _apply_separable(x, "pool", size)


def resize_nearest(x: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """`F.interpolate(x, size, mode='nearest')` for NHWC `x`: src = floor(i * in / out)."""
    h, w = x.shape[1], x.shape[2]
    rows = np.minimum((np.arange(size[0]) * h) // size[0], h - 1)
    cols = np.minimum((np.arange(size[1]) * w) // size[1], w - 1)
    return x[:, rows][:, :, cols]


def _window_corners(x: jnp.ndarray) -> tuple[jnp.ndarray, ...]:
    """The four (B, H//2, W//2, C) strided slices of NHWC `x` holding each 2x2 window's values in row-major
    order (odd sizes floored)."""
    h, w = x.shape[1] // 2 * 2, x.shape[2] // 2 * 2
    return x[:, 0:h:2, 0:w:2], x[:, 0:h:2, 1:w:2], x[:, 1:h:2, 0:w:2], x[:, 1:h:2, 1:w:2]


@jax.custom_vjp
def max_pool_2x2(x: jnp.ndarray) -> jnp.ndarray:
    """`nn.MaxPool2d(2)` on NHWC: 2x2 windows, stride 2, odd sizes floored (last row / column dropped).

    The forward pass is the maximum of the four strided slices. The gradient is PyTorch's: each window's
    gradient goes to its first maximum in row-major order (differentiating `jnp.maximum` would split ties),
    the dropped row / column get zero. It is a one-hot of the argmax that the forward pass saves, rather
    than found again from ``x == max`` in the backward pass: XLA may recompute ``x`` there with other
    rounding, and then no element equals the saved maximum.
    """
    v0, v1, v2, v3 = _window_corners(x)
    return jnp.maximum(jnp.maximum(v0, v1), jnp.maximum(v2, v3))


def _max_pool_fwd(x):
    v0, v1, v2, v3 = _window_corners(x)
    m01, m23 = jnp.maximum(v0, v1), jnp.maximum(v2, v3)
    # first maximum in row-major order, as PyTorch: strict comparisons keep the earlier of equal values
    index = jnp.where(m23 > m01, jnp.where(v3 > v2, 3, 2), jnp.where(v1 > v0, 1, 0)).astype(jnp.int8)
    return jnp.maximum(m01, m23), (index, x.shape)


def _max_pool_bwd(res, g):
    index, (b, h, w, c) = res
    onehot = index[..., None] == jnp.arange(4, dtype=jnp.int8)
    gx = jnp.where(onehot, g[..., None], jnp.zeros((), g.dtype))  # (B, H2, W2, C, 4)
    gx = gx.reshape(b, h // 2, w // 2, c, 2, 2).transpose(0, 1, 4, 2, 5, 3).reshape(b, h // 2 * 2, w // 2 * 2, c)
    return (jnp.pad(gx, ((0, 0), (0, h - gx.shape[1]), (0, w - gx.shape[2]), (0, 0))),)


max_pool_2x2.defvjp(_max_pool_fwd, _max_pool_bwd)
