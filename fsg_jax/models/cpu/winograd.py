"""3x3 stride-1 convolutions by Winograd's minimal filtering F(4x4, 3x3) (Lavin & Gray, CVPR 2016), NHWC.

A direct 3x3 convolution spends 9 multiply-adds per output and input channel. F(4x4, 3x3) computes each
4 x 4 output tile from the overlapping 6 x 6 input tile as

    Y = A^T [ (G g G^T) (.) (B^T d B) ] A        ((.) elementwise; per channel pair, summed over inputs)

so the channel contraction becomes 36 matmuls (one per tile position) for 16 outputs: 2.25 multiply-adds
per output, a quarter of the direct ones. The transforms are sums of strided slices, done as two
separable passes each for the input and the output (one pass per axis keeps each fusion to 6-way
stacks; a single 36-way pass is slower on XLA:CPU), with optimization barriers between them so that XLA
does not fuse them back into one. The speed assumes `fsg_jax.malloc_tuning`: with glibc's malloc defaults
the transforms' fresh temporaries are page-faulted on every call.

Dilation d is handled by the polyphase identity: a 3x3 convolution with dilation d is d^2 undilated ones,
one per (row, column) phase of the padded input; the phases become extra tiles of the same matmuls.

Accuracy: with the interpolation points 0, +-1, +-2 and infinity the float32 result is within ~2e-6
relative L2 of the direct convolution (unit-scale data), and within 4e-6 of a float64 reference where the
direct float32 convolution is within 1e-6 (`tests/models/test_winograd.py`).

`conv3x3` is the function; its gradient is the direct convolution's (`native_conv.input_grad` /
`kernel_grad`: the native kernels where they apply, else `jax.lax.conv_general_dilated`'s VJP; from
MIN_CHANNELS the input gradient is itself a Winograd convolution), which runs faster than the transposed
transforms would. Under differentiation its forward is Winograd's from MIN_CHANNELS input and output
channels, else the direct convolution (native where `native_conv.applies`). `applies` is the
rule `conv_dispatch` uses to send a convolution here; this module is CPU-only, reached through
`conv_dispatch`'s CPU branch. Where it pays: `benchmarks/conv3x3.py`, `benchmarks/results/conv3x3.json`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from fsg_jax.models.cpu import native_conv

TILE = 4  # output tile side m of F(m x m, 3 x 3)
# Lavin & Gray's F(4, 3) matrices (points 0, 1, -1, 2, -2, infinity).
B_T = np.array([[4, 0, -5, 0, 1, 0],
                [0, -4, -4, 1, 1, 0],
                [0, 4, -4, -1, 1, 0],
                [0, -2, -1, 2, 1, 0],
                [0, 2, -1, -2, 1, 0],
                [0, 4, 0, -5, 0, 1]], np.float64)
G = np.array([[1 / 4, 0, 0],
              [-1 / 6, -1 / 6, -1 / 6],
              [-1 / 6, 1 / 6, -1 / 6],
              [1 / 24, 1 / 12, 1 / 6],
              [1 / 24, -1 / 12, 1 / 6],
              [0, 0, 1]], np.float64)
A_T = np.array([[1, 1, 1, 1, 1, 0],
                [0, 1, -1, 2, -2, 0],
                [0, 1, 1, 4, 4, 0],
                [0, 1, -1, 8, -8, 1]], np.float64)
ALPHA = TILE + 2  # input tile side

# Where Winograd's forward pass is faster than the direct one (benchmarks/results/conv3x3.json): from
# MIN_CHANNELS input and output channels and MIN_SIDE px output sides, or from MIN_CHANNELS_LARGE channels
# at LARGE_SIDE px. With the gradient (which stays direct) it pays only from MIN_CHANNELS, so a
# differentiated convolution's forward is Winograd's only from there.
MIN_CHANNELS = 64
MIN_SIDE = 32
MIN_CHANNELS_LARGE = 32  # ... from this many channels when the output side is at least LARGE_SIDE
LARGE_SIDE = 128


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def applies(x, w, strides, padding, dilation) -> bool:
    """Whether an NHWC x HWIO convolution (strides, ((lo, hi), (lo, hi)) padding, dilation pairs) is one
    `conv3x3` handles and is faster by: float32, 3x3, stride 1, equal dilations, enough channels and pixels."""
    if not (w.shape[:2] == (3, 3) and tuple(strides) == (1, 1) and dilation[0] == dilation[1]
            and x.dtype == jnp.float32 and w.dtype == jnp.float32 and min(min(p) for p in padding) >= 0):
        return False
    side = min(x.shape[1 + a] + sum(padding[a]) - 2 * dilation[a] for a in (0, 1))
    channels = min(w.shape[2:])
    return ((channels >= MIN_CHANNELS and side >= MIN_SIDE)
            or (channels >= MIN_CHANNELS_LARGE and side >= LARGE_SIDE))


def _combine(parts, coefficients):
    """sum_k coefficients[k] * parts[k], skipping zero coefficients and multiplying by +-1 for free."""
    total = None
    for c, p in zip(coefficients, parts):
        if c == 0:
            continue
        term = p if c == 1 else -p if c == -1 else p * np.float32(c)
        total = term if total is None else total + term
    return total


def transform_kernel(w: jnp.ndarray) -> jnp.ndarray:
    """HWIO (3, 3, Cin, Cout) kernel -> (36, Cin, Cout): G w G^T per channel pair, tile position major.
    One (36, 9) x (9, Cin * Cout) matmul with kron(G, G) (36 sliced sums compile far slower)."""
    g = jnp.asarray(np.kron(G, G), w.dtype)
    return (g @ w.reshape(9, -1)).reshape(ALPHA * ALPHA, *w.shape[2:])


def winograd_conv3x3(x: jnp.ndarray, w: jnp.ndarray, padding, dilation: int = 1) -> jnp.ndarray:
    """`lax.conv_general_dilated(x, w, (1, 1), padding, rhs_dilation=(dilation,) * 2)` for NHWC x and a
    3x3 HWIO w, by F(4x4, 3x3). `padding` = ((top, bottom), (left, right)), each >= 0."""
    if w.shape[:2] != (3, 3) or x.ndim != 4 or x.shape[-1] != w.shape[2]:
        raise ValueError(f"winograd_conv3x3 needs NHWC x and a (3, 3, Cin, Cout) kernel, got {x.shape}, {w.shape}")
    (pt, pb), (pl, pr) = padding
    if min(pt, pb, pl, pr) < 0 or dilation < 1:
        raise ValueError(f"padding must be >= 0 and dilation >= 1, got {padding}, {dilation}")
    n, h, wd, _ = x.shape
    co = w.shape[-1]
    d, m = dilation, TILE
    ho, wo = h + pt + pb - 2 * d, wd + pl + pr - 2 * d
    if ho < 1 or wo < 1:
        raise ValueError(f"input {x.shape[1:3]} with padding {padding} is smaller than the dilated kernel")
    nth, ntw = (_ceil_div(_ceil_div(o, d), m) for o in (ho, wo))  # tiles per phase
    lh, lw = nth * m + 2, ntw * m + 2  # rows / columns of one phase covering all its tiles
    xp = jnp.pad(x, ((0, 0), (pt, d * lh - h - pt), (pl, d * lw - wd - pl), (0, 0)))
    if d > 1:  # phases into the batch: (n * d * d, lh, lw, Cin), phase (ry, rx) = xp[ry::d, rx::d]
        xp = xp.reshape(n, lh, d, lw, d, -1).transpose(0, 2, 4, 1, 3, 5).reshape(n * d * d, lh, lw, -1)
        xp = jax.lax.optimization_barrier(xp)
    y = _valid_tiles(xp, transform_kernel(w.astype(x.dtype)), nth, ntw)  # (n * d * d, nth * m, ntw * m, Cout)
    if d > 1:  # output row (t * m + p) * d + ry
        y = y.reshape(n, d, d, nth * m, ntw * m, co).transpose(0, 3, 1, 4, 2, 5).reshape(n, nth * m * d, ntw * m * d, co)
    return y[:, :ho, :wo]


def _valid_tiles(xp: jnp.ndarray, u_kernel: jnp.ndarray, nth: int, ntw: int) -> jnp.ndarray:
    """Valid 3x3 convolution of (b, nth * m + 2, ntw * m + 2, Cin) by F(m, 3) -> (b, nth * m, ntw * m, Cout)."""
    b, m, a = xp.shape[0], TILE, ALPHA
    co = u_kernel.shape[-1]
    # Input transform B^T d B, rows then columns: (a_row, b, nth, lw, Cin) -> (a_row, a_col, b, nth, ntw, Cin).
    t1 = jnp.stack([_combine([xp[:, k: k + m * nth: m] for k in range(a)], B_T[i]) for i in range(a)])
    t1 = jax.lax.optimization_barrier(t1)
    v = jnp.stack([_combine([t1[:, :, :, k: k + m * ntw: m] for k in range(a)], B_T[j]) for j in range(a)], 1)
    prod = jax.lax.dot_general(v.reshape(a * a, b * nth * ntw, -1), u_kernel, (((2,), (1,)), ((0,), (0,))))
    prod = prod.reshape(a, a, b, nth, ntw, co)
    # Output transform A^T M A, rows then columns: (a_col, b, nth, m_row, ntw, Cout) -> (b, nth, m, ntw, m, Cout).
    y1 = jnp.stack([_combine([prod[i] for i in range(a)], A_T[p]) for p in range(m)], 3)
    y1 = jax.lax.optimization_barrier(y1)
    y = jnp.stack([_combine([y1[j] for j in range(a)], A_T[q]) for q in range(m)], 4)
    return y.reshape(b, nth * m, ntw * m, co)


direct_conv3x3 = native_conv.direct_conv3x3  # the reference and the gradient's source


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv3x3(x, w, padding, dilation: int = 1):
    """`winograd_conv3x3` whose gradient is `direct_conv3x3`'s. `padding` a tuple of (lo, hi) int pairs."""
    return winograd_conv3x3(x, w, padding, dilation)


def _conv3x3_fwd(x, w, padding, dilation):
    # differentiated: Winograd's forward only where it pays with the gradient (MIN_CHANNELS, see above),
    # else the direct one (native where it applies)
    if min(w.shape[2:]) >= MIN_CHANNELS:
        return winograd_conv3x3(x, w, padding, dilation), (x, w)
    if native_conv.applies(x, w, (1, 1), padding, (dilation, dilation)):
        return native_conv.conv3x3(x, w), (x, w)  # native where it pays, else XLA's
    return direct_conv3x3(x, w, padding, dilation), (x, w)


def _conv3x3_bwd(padding, dilation, residuals, g):
    # dx is the 3x3 convolution of g with the flipped, channel-swapped kernel and padding 2d - lo / 2d - hi:
    # Winograd's where the forward one is (from MIN_CHANNELS both ways), else the direct one (native where
    # it applies). dw: the direct one's (native where it applies).
    x, w = residuals
    t_padding = tuple((2 * dilation - lo, 2 * dilation - hi) for lo, hi in padding)
    wt = native_conv.transposed_kernel(w)
    if min(w.shape[2:]) >= MIN_CHANNELS and applies(g, wt, (1, 1), t_padding, (dilation, dilation)):
        dx = winograd_conv3x3(g, wt, t_padding, dilation)
    else:
        dx = native_conv.input_grad(x, w, g, padding, dilation)
    return dx, native_conv.kernel_grad(x, w, g, padding, dilation)


conv3x3.defvjp(_conv3x3_fwd, _conv3x3_bwd)
