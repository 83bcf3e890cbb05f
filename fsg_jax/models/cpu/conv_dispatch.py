"""CPU rewrites of convolutions.

`conv_general_dilated` is the `nn.Conv(conv_general_dilated=...)` hook of `models.cpu.Conv`. It is
`jax.lax.conv_general_dilated` on every platform; only where the program is lowered for the CPU
(`jax.lax.platform_dependent`, whose other branches are not lowered at all) does a convolution that one of
the rules below picks run as that rewrite, because XLA:CPU's own convolution is slower on it:

  * `winograd`: float32 3x3 stride-1 convolutions with enough channels and pixels (`winograd.applies`),
    Winograd's F(4x4, 3x3);
  * `native`: other float32 3x3 "same" ones, by the native AVX2 kernels of `fsg_jax.native` where those
    are built (`native_conv.applies`; the forward pass native where `native_conv.forward_pays`);
  * `fma`: inputs with at most MAX_FMA_CHANNELS channels and kernels of at most MAX_FMA_TAPS taps, as an
    unrolled sum of shifted, broadcast multiplies (one loop fusion), with XLA's convolution as gradient;
  * `im2col`: inputs smaller than the (dilated) kernel, as one matmul over the taps that read input.

Winograd and native come first, except that an input smaller than the kernel whose native forward pass
would not pay is the matmul. Where each rule pays: `benchmarks/conv3x3.py`, `benchmarks/native_conv.py` and their
results in `benchmarks/results/`. On a GPU the program holds plain convolutions for cuDNN
(`tests/test_export_cuda.py` checks it with `jax.export` for CUDA, which needs no GPU).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp

from fsg_jax.models.cpu import native_conv, winograd

MAX_FMA_CHANNELS = 4  # the unrolled form is slower than XLA:CPU's convolution from about 8 input channels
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


def _lax_conv(lhs, rhs, strides, padding, dilation):
    return jax.lax.conv_general_dilated(lhs, rhs, strides, padding, rhs_dilation=dilation,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _small_conv(lhs, rhs, strides, padding, dilation):
    return _conv_fma(lhs, rhs, strides, padding, dilation)


def _small_conv_fwd(lhs, rhs, strides, padding, dilation):
    return _small_conv(lhs, rhs, strides, padding, dilation), (lhs, rhs)


def _small_conv_bwd(strides, padding, dilation, res, g):
    # The gradient of XLA's convolution (its transposes are ordinary, well-shaped convolutions).
    _, vjp = jax.vjp(lambda a, b: _lax_conv(a, b, strides, padding, dilation), *res)
    return vjp(g.astype(res[0].dtype))


_small_conv.defvjp(_small_conv_fwd, _small_conv_bwd)


def cpu_rule(lhs, rhs, strides, padding, dilation) -> str | None:
    """Which CPU rewrite computes this NHWC x HWIO convolution (static strides, ((lo, hi), (lo, hi)) padding
    and dilation tuples): 'winograd', 'native', 'fma', 'im2col', or None for XLA's own convolution."""
    small = any(lhs.shape[1 + a] < dilation[a] * (rhs.shape[a] - 1) + 1 for a in (0, 1))
    if winograd.applies(lhs, rhs, strides, padding, dilation):
        return "winograd"
    if native_conv.applies(lhs, rhs, strides, padding, dilation) and (not small or native_conv.forward_pays(rhs)):
        return "native"
    if rhs.shape[2] <= MAX_FMA_CHANNELS and rhs.shape[0] * rhs.shape[1] <= MAX_FMA_TAPS:
        return "fma"
    return "im2col" if small else None


def _cpu_conv(rule: str, strides, padding, dilation) -> Callable:
    if rule == "winograd":  # (module attributes looked up at call time, so tests can wrap them)
        return lambda a, b: winograd.conv3x3(a, b, padding, dilation[0])
    if rule == "native":
        return lambda a, b: native_conv.conv3x3(a, b)
    if rule == "fma":
        return lambda a, b: _small_conv(a, b, strides, padding, dilation)
    return lambda a, b: _conv_im2col(a, b, strides, padding, dilation)


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                         dimension_numbers=None, feature_group_count=1, batch_group_count=1, precision=None,
                         preferred_element_type=None):
    """Drop-in for `jax.lax.conv_general_dilated` (as `nn.Conv(conv_general_dilated=...)`): that function,
    except where the program is lowered for the CPU and `cpu_rule` picks a rewrite for an NHWC x HWIO
    convolution without input dilation, groups, precision or result type."""
    def plain(a, b):
        return jax.lax.conv_general_dilated(a, b, window_strides, padding, lhs_dilation=lhs_dilation,
                                            rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
                                            feature_group_count=feature_group_count,
                                            batch_group_count=batch_group_count, precision=precision,
                                            preferred_element_type=preferred_element_type)

    rank_ok = lhs.ndim == 4 and rhs.ndim == 4 and not isinstance(padding, str)
    nhwc = rank_ok and dimension_numbers == jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape,
                                                                         ("NHWC", "HWIO", "NHWC"))
    if not (nhwc and tuple(lhs_dilation or (1, 1)) == (1, 1) and feature_group_count == 1
            and batch_group_count == 1 and precision is None and preferred_element_type is None):
        return plain(lhs, rhs)
    pads = tuple(tuple(int(v) for v in p) for p in padding)
    strides = tuple(int(s) for s in window_strides)
    dilation = tuple(int(d) for d in (rhs_dilation or (1, 1)))
    rule = cpu_rule(lhs, rhs, strides, pads, dilation)
    if rule is None:
        return plain(lhs, rhs)
    return jax.lax.platform_dependent(lhs, rhs, cpu=_cpu_conv(rule, strides, pads, dilation), default=plain)
