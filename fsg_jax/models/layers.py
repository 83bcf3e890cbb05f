"""Exact PyTorch-semantics resampling and pooling helpers (NHWC).

`jax.image.resize` differs from PyTorch's `F.interpolate` (it antialiases when downsampling and has no
align-corners mode), and PyTorch's adaptive pooling uses overlapping bins. These helpers build the 1-D
interpolation / pooling matrices on the host (shapes are static) and apply them along the width, then the
height axis. A matrix with few non-zeros per row (bilinear: 2) is applied as that many static gathers and a
weighted sum, with the transposed matrix's gathers as its gradient (`_axis_op`): a dense matmul
would multiply mostly zeros (a 360 -> 720 upsample of 32 channels: 9 GMACs, 152 ms, against 18 ms), and the
gather's own gradient is a slow scatter on XLA:CPU. Wider matrices (adaptive pooling to few bins) stay
dense matmuls. Both are exact to float32 rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from fsg_jax.models import native_conv, winograd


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

    The forward pass is the maximum of the four strided slices, one XLA loop fusion: XLA:CPU's reduce_window
    is slower on wide inputs (1 x 721 x 721 x 32, the Angle head's first pool: 6.3 vs 1.8 ms; 4 x 512 x 512
    x 8: 1.9 vs 1.7 ms). The gradient is PyTorch's: each window's gradient goes to its
    first maximum in row-major order, the dropped row / column get zero. It is a one-hot of the argmax
    that the forward pass saves, because the reduce_window gradient (select_and_scatter) is slow on XLA:CPU:
    4-12x slower on (4, 65..512, 65..512, 8..32) inputs. (The index is saved rather than found again from
    ``x == max`` in the backward pass: XLA may recompute ``x`` there with other rounding, and then no
    element equals the saved maximum.)
    """
    v0, v1, v2, v3 = _window_corners(x)
    return jnp.maximum(jnp.maximum(v0, v1), jnp.maximum(v2, v3))


def _max_pool_fwd(x):
    v0, v1, v2, v3 = _window_corners(x)
    m01, m23 = jnp.maximum(v0, v1), jnp.maximum(v2, v3)
    # first maximum in row-major order, as PyTorch: strict comparisons keep the earlier of equal values.
    # Elementwise selects, not jnp.argmax: XLA:CPU's (value, index) reduction is slower, fused with the
    # BN + ReLU before it: (4, 97, 97, 4) 0.22 vs 0.07 ms, (4, 721, 721, 16) 31 vs 12 ms
    index = jnp.where(m23 > m01, jnp.where(v3 > v2, 3, 2), jnp.where(v1 > v0, 1, 0)).astype(jnp.int8)
    return jnp.maximum(m01, m23), (index, x.shape)


def _max_pool_bwd(res, g):
    index, (b, h, w, c) = res
    onehot = index[..., None] == jnp.arange(4, dtype=jnp.int8)
    gx = jnp.where(onehot, g[..., None], jnp.zeros((), g.dtype))  # (B, H2, W2, C, 4)
    gx = gx.reshape(b, h // 2, w // 2, c, 2, 2).transpose(0, 1, 4, 2, 5, 3).reshape(b, h // 2 * 2, w // 2 * 2, c)
    return (jnp.pad(gx, ((0, 0), (0, h - gx.shape[1]), (0, w - gx.shape[2]), (0, 0))),)


max_pool_2x2.defvjp(_max_pool_fwd, _max_pool_bwd)


# Convolutions with at most this many input channels (and kernels of at most 3 x 3) run as an unrolled
# sum of shifted, broadcast multiplies (one XLA loop fusion) instead of XLA:CPU's convolution, which is slow
# on them: a 3x3 conv 1 -> 8 channels at 512 x 512 takes 8.7 ms as a convolution and 0.6 ms as
# multiply-adds (PyTorch: 1.3 ms); 4 -> 8: 8.4 vs 2.1 ms; 3 -> 16 at 721 x 721: 14.7 vs 3.5 ms. Wider
# inputs stay convolutions (the unrolled form is slower from about 8 input channels on).
MAX_FMA_CHANNELS = 4
MAX_FMA_TAPS = 9


def _windows(x, kh, kw, strides, dilation):
    """The (kh * kw) strided slices of padded NHWC `x` that a convolution's taps read, in (i, j) order."""
    (sh, sw), (dh, dw) = strides, dilation
    oh = (x.shape[1] - dh * (kh - 1) - 1) // sh + 1
    ow = (x.shape[2] - dw * (kw - 1) - 1) // sw + 1
    return [jax.lax.slice(x, (0, i * dh, j * dw, 0),
                          (x.shape[0], i * dh + sh * (oh - 1) + 1, j * dw + sw * (ow - 1) + 1, x.shape[3]),
                          (1, sh, sw, 1)) for i in range(kh) for j in range(kw)]


def _conv_fma(lhs, rhs, strides, padding, dilation):
    """NHWC x HWIO convolution as sum over taps and input channels of strided slices x kernel rows."""
    kh, kw, cin, _ = rhs.shape
    x = jnp.pad(lhs.astype(jnp.float32), ((0, 0), tuple(padding[0]), tuple(padding[1]), (0, 0)))
    w = rhs.astype(jnp.float32).reshape(kh * kw, cin, -1)
    out = None
    for t, window in enumerate(_windows(x, kh, kw, strides, dilation)):
        for c in range(cin):
            term = window[..., c:c + 1] * w[t, c]
            out = term if out is None else out + term
    return out.astype(lhs.dtype)


def _reads_input(offset: int, n_out: int, stride: int, pad_lo: int, size: int) -> bool:
    """Whether a tap at `offset` into the padded axis reads any of the `size` input positions."""
    return any(pad_lo <= offset + o * stride < pad_lo + size for o in range(n_out))


def _conv_im2col(lhs, rhs, strides, padding, dilation):
    """NHWC x HWIO convolution as one matmul of the taps' slices, concatenated along channels in HWIO order,
    with the kernel reshaped to (kh * kw * cin, cout). Autodiff gives its gradient (slices, pads, dots)."""
    kh, kw, cin, cout = rhs.shape
    x = jnp.pad(lhs, ((0, 0), tuple(padding[0]), tuple(padding[1]), (0, 0)))
    windows = _windows(x, kh, kw, strides, dilation)
    # taps whose every read is padding add nothing (a 1x1 input's 3x3 "same" convolution is its centre tap)
    reads = [_reads_input(i * dilation[0], windows[0].shape[1], strides[0], padding[0][0], lhs.shape[1])
             and _reads_input(j * dilation[1], windows[0].shape[2], strides[1], padding[1][0], lhs.shape[2])
             for i in range(kh) for j in range(kw)]
    taps = [t for t, r in enumerate(reads) if r] or [0]
    cols = jnp.concatenate([windows[t] for t in taps], axis=-1)
    per_tap = rhs.reshape(kh * kw, cin, cout)
    kernel = jnp.concatenate([per_tap[t] for t in taps]) if len(taps) < kh * kw else per_tap.reshape(-1, cout)
    out = jnp.dot(cols.reshape(-1, len(taps) * cin), kernel, preferred_element_type=jnp.float32)
    return out.reshape(*cols.shape[:3], cout).astype(jnp.result_type(lhs, rhs))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _small_conv(lhs, rhs, strides, padding, dilation):
    return _conv_fma(lhs, rhs, strides, padding, dilation)


def _lax_conv(lhs, rhs, strides, padding, dilation):
    return jax.lax.conv_general_dilated(lhs, rhs, strides, padding, rhs_dilation=dilation,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _small_conv_fwd(lhs, rhs, strides, padding, dilation):
    return _small_conv(lhs, rhs, strides, padding, dilation), (lhs, rhs)


def _small_conv_bwd(strides, padding, dilation, res, g):
    # The gradient of XLA's convolution (its transposes are ordinary, well-shaped convolutions).
    _, vjp = jax.vjp(lambda a, b: _lax_conv(a, b, strides, padding, dilation), *res)
    return vjp(g.astype(res[0].dtype))


_small_conv.defvjp(_small_conv_fwd, _small_conv_bwd)


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                         dimension_numbers=None, feature_group_count=1, batch_group_count=1, precision=None,
                         preferred_element_type=None):
    """Drop-in for `jax.lax.conv_general_dilated` (as `nn.Conv(conv_general_dilated=...)`): the same
    function, computed as multiply-adds when the input has few channels (see MAX_FMA_CHANNELS), and as one
    matmul of the taps' slices when the input is smaller than the (dilated) kernel. XLA:CPU is slow on the
    latter (e.g. ASGNet's 3x3 convs on the 2x2 pyramid bin: 256 -> 256 channels, 0.73 ms forward and 2.4 ms
    with the gradient as a convolution, 0.07 and 0.8 ms as a matmul; at 3x3 and larger inputs the two are
    within 20 % of each other, so those stay convolutions). float32 3x3 stride-1 convolutions with enough
    channels and output pixels (`winograd.applies`) run by Winograd's F(4x4, 3x3) (`winograd.conv3x3`, a
    quarter of the multiply-adds); the other float32 3x3 "same" ones by the native CPU kernels where those
    pay (`native_conv.applies`: forward up to 64 output channels, the gradients). Those two come first,
    except that an input smaller than the kernel whose native forward pass would not pay is the matmul
    (as a convolution XLA computes it as the kernel convolved by the image, with a reversed copy of the
    kernel: 2x2 256 -> 256, 1.2 ms against 0.2 ms)."""
    rank_ok = lhs.ndim == 4 and rhs.ndim == 4 and not isinstance(padding, str)
    nhwc = rank_ok and dimension_numbers == jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape,
                                                                         ("NHWC", "HWIO", "NHWC"))
    if (nhwc and tuple(lhs_dilation or (1, 1)) == (1, 1) and feature_group_count == 1 and batch_group_count == 1
            and preferred_element_type is None):
        pads = tuple(tuple(int(v) for v in p) for p in padding)
        strides = tuple(int(s) for s in window_strides)
        dilation = tuple(int(d) for d in (rhs_dilation or (1, 1)))
        small = any(lhs.shape[1 + a] < dilation[a] * (rhs.shape[a] - 1) + 1 for a in (0, 1))
        if precision is None and winograd.applies(lhs, rhs, strides, pads, dilation):
            return winograd.conv3x3(lhs, rhs, pads, dilation[0])
        if (precision is None and native_conv.applies(lhs, rhs, strides, pads, dilation)
                and (not small or native_conv.forward_pays(rhs))):
            return native_conv.conv3x3(lhs, rhs)
        if rhs.shape[2] <= MAX_FMA_CHANNELS and rhs.shape[0] * rhs.shape[1] <= MAX_FMA_TAPS:
            return _small_conv(lhs, rhs, strides, pads, dilation)
        if small:
            return _conv_im2col(lhs, rhs, strides, pads, dilation)
    return jax.lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
                                        rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
                                        feature_group_count=feature_group_count, batch_group_count=batch_group_count,
                                        precision=precision, preferred_element_type=preferred_element_type)
