"""`nn.ConvTranspose2d` with PyTorch's exact semantics (padding, output_padding), NHWC.

Why not `flax.linen.ConvTranspose`: its `padding` is applied to the dilated input (lax semantics), not
PyTorch's "remove p from each side" padding, and its kernel layout depends on `transpose_kernel`. Spelling
the PyTorch definition out once removes both ambiguities:

    out = (in - 1) * stride - 2 * padding + kernel + output_padding

which is a stride-1 correlation of the input dilated by `stride` (zeros between pixels), padded by
``(k - 1 - p, k - 1 - p + output_padding)``, with the spatially flipped kernel.

Kernel layout: ``(kh, kw, in, out)``, i.e. the torch weight ``(in, out, kh, kw)`` transposed (2, 3, 0, 1)
(see `fsg_jax.models.torch_import.conv_transpose_kernel`). The flip happens in the forward pass, so the
stored kernel is the torch weight element for element.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp
from jax import lax


def conv_transpose_output_size(size: int, kernel: int, stride: int, padding: int, output_padding: int) -> int:
    """PyTorch's ConvTranspose2d output size (dilation 1)."""
    return (size - 1) * stride - 2 * padding + kernel + output_padding


class ConvTranspose2d(nn.Module):
    """PyTorch `nn.ConvTranspose2d(in, features, kernel_size, stride, padding, output_padding)`, NHWC."""

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    output_padding: int = 0
    use_bias: bool = True
    dtype: Any = jnp.float32
    kernel_init: Any = nn.initializers.xavier_uniform()

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        k, s, p, op = self.kernel_size, self.stride, self.padding, self.output_padding
        if op >= s:
            # PyTorch raises the same error: output_padding must be smaller than stride.
            raise ValueError(f"output_padding={op} must be smaller than stride={s}")
        kernel = self.param("kernel", self.kernel_init, (k, k, x.shape[-1], self.features), jnp.float32)
        lo, hi = k - 1 - p, k - 1 - p + op
        y = lax.conv_general_dilated(
            x.astype(self.dtype),
            kernel[::-1, ::-1].astype(self.dtype),
            window_strides=(1, 1),
            padding=[(lo, hi), (lo, hi)],  # negative values crop, as PyTorch does when p > k - 1
            lhs_dilation=(s, s),
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
            y = y + bias.astype(self.dtype)
        return y
