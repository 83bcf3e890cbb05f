"""3x3 "same" convolutions on the native CPU kernels (`fsg_jax.native`), and their gradients.

`conv3x3(x, w)` is `jax.lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)))` in NHWC x HWIO, float32.
Its forward pass and both gradients are the FFI custom calls of `fsg_jax/native/conv3x3.cc`: the input
gradient is the forward kernel run on the output gradient with the kernel flipped and its channels
swapped, the kernel gradient its own kernel. The calls exist only on the CPU: models reach this module
through `conv_dispatch`, whose CPU branch alone calls it. Where the library is not built (or stale),
every part is XLA's convolution.

The kernels hold a block of output pixels x up to 32 output channels in AVX2 registers, so the channel
count they produce is 4 or a multiple of 8; other counts run zero-padded to the next one
(`padded_channels`). The forward pass (and the input gradient, the same kernel) pays up to
MAX_FORWARD_CHANNELS channels produced from up to MAX_FORWARD_INPUTS; XLA's (or Winograd's) is as fast or
faster with more. The kernel gradient pays at every width. Measurements: `benchmarks/native_conv.py`,
`benchmarks/results/native_conv.json`.

`applies` is the rule `conv_dispatch` uses to send a convolution here (after Winograd's); `input_grad` /
`kernel_grad` give the two gradients of any stride-1 3x3 convolution, native where they apply, else XLA's
(Winograd's `conv3x3` uses them too).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fsg_jax import native

SAME = ((1, 1), (1, 1))
MAX_FORWARD_CHANNELS = 64  # see the module docstring
MAX_FORWARD_INPUTS = 128


def padded_channels(c: int) -> int:
    """The channel count the kernels produce for a layer producing `c`: 4 or a multiple of 8 (AVX2 vectors
    of 8 floats), the smallest such count >= c; the extra channels are zero and dropped."""
    return 4 if c <= 4 else -(-c // 8) * 8


def direct_conv3x3(x, w, padding=SAME, dilation: int = 1):
    """The stride-1 3x3 NHWC x HWIO convolution by `jax.lax.conv_general_dilated` (the reference, and the
    gradients' fallback)."""
    return jax.lax.conv_general_dilated(x, w, (1, 1), padding, rhs_dilation=(dilation, dilation),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _native_call(target: str, a, b, out_lead: tuple):
    """The custom call `target`(a, b) -> out_lead + (channels of b,), with b's last (output-channel) axis
    zero-padded to `padded_channels` for the kernel and the result cut back."""
    cout = b.shape[3]
    padded = padded_channels(cout)
    if padded != cout:
        b = jnp.pad(b, ((0, 0), (0, 0), (0, 0), (0, padded - cout)))
    out = jax.ShapeDtypeStruct(tuple(out_lead) + (padded,), jnp.float32)
    y = jax.ffi.ffi_call(target, out, vmap_method="sequential")(a, b)
    return y if padded == cout else y[..., :cout]


def _native_fwd(x, w):
    return _native_call("fsg_conv3x3_fwd", x, w, x.shape[:3])


def _native_dw(x, g):
    return _native_call("fsg_conv3x3_dw", x, g, (3, 3, x.shape[3]))


def transposed_kernel(w):
    """The kernel whose "same" convolution of an output gradient is the input gradient: flipped, channels swapped."""
    return jnp.flip(w, (0, 1)).transpose(0, 1, 3, 2)


def _kernel_shape_ok(x, w) -> bool:
    return (x.ndim == 4 and w.ndim == 4 and w.shape[:2] == (3, 3) and x.dtype == jnp.float32
            and w.dtype == jnp.float32 and x.shape[3] == w.shape[2])


def _same(x, w, padding, dilation: int) -> bool:
    return (tuple(tuple(p) for p in padding) == SAME and int(dilation) == 1 and _kernel_shape_ok(x, w)
            and native.available())


def forward_pays(w) -> bool:
    """Whether the native forward kernel computes (and is faster at) a forward pass with kernel `w`: at most
    MAX_FORWARD_CHANNELS output channels (after `padded_channels`), from at most MAX_FORWARD_INPUTS."""
    return _forward_pays(w.shape[2], w.shape[3])


def _forward_pays(cin: int, cout: int) -> bool:
    return padded_channels(cout) <= MAX_FORWARD_CHANNELS and cin <= MAX_FORWARD_INPUTS


def applies(x, w, strides, padding, dilation) -> bool:
    """Whether `conv3x3` computes this NHWC x HWIO convolution: float32, 3x3, stride 1, undilated, padding 1
    on every side, and the native kernels available. Its forward pass is then native where `forward_pays`,
    its gradients where `input_grad` / `kernel_grad` say, the rest XLA's."""
    return tuple(strides) == (1, 1) and tuple(dilation) == (1, 1) and _same(x, w, padding, 1)


def input_grad(x, w, g, padding=SAME, dilation: int = 1):
    """dx of `direct_conv3x3(x, w, padding, dilation)` for the output gradient `g`: the native forward kernel
    on `g` with `transposed_kernel(w)` where the convolution is "same", undilated and that forward pass pays
    (`forward_pays` with Cin and Cout swapped), else XLA's VJP."""
    def xla(x_, w_, g_):
        return jax.vjp(lambda a: direct_conv3x3(a, w_, padding, dilation), x_)[1](g_)[0]

    if _same(x, w, padding, dilation) and _forward_pays(w.shape[3], w.shape[2]):
        return _native_fwd(g, transposed_kernel(w))
    return xla(x, w, g)


def kernel_grad(x, w, g, padding=SAME, dilation: int = 1):
    """dw of the same convolution: the native kernel-gradient kernel where the convolution is "same" and
    undilated, else XLA's VJP."""
    def xla(x_, w_, g_):
        return jax.vjp(lambda b: direct_conv3x3(x_, b, padding, dilation), w_)[1](g_)[0]

    if _same(x, w, padding, dilation):
        return _native_dw(x, g)
    return xla(x, w, g)


@jax.custom_vjp
def conv3x3(x, w):
    """"Same" 3x3 convolution of NHWC float32 `x` with HWIO `w`: the native forward kernel where
    `forward_pays(w)` and the library is loaded, else XLA's; the gradients by `input_grad` and `kernel_grad`."""
    if forward_pays(w) and native.available():
        return _native_fwd(x, w)
    return direct_conv3x3(x, w)


def _conv3x3_fwd(x, w):
    return conv3x3(x, w), (x, w)


def _conv3x3_bwd(residuals, g):
    x, w = residuals
    return input_grad(x, w, g), kernel_grad(x, w, g)


conv3x3.defvjp(_conv3x3_fwd, _conv3x3_bwd)
