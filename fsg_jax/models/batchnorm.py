"""`nn.BatchNorm2d` with PyTorch's semantics and a train-mode pass that XLA:CPU runs fast (NHWC, features last).

Same variables as `flax.linen.BatchNorm` (params `scale`, `bias`; batch_stats `mean`, `var`), so checkpoints
and `torch_import` are unchanged. Two differences from Flax's module:

- **Running variance as PyTorch's**: the batch variance that updates it is the unbiased one (n / (n - 1)),
  as `torch.nn.BatchNorm2d` does; Flax updates it with the biased variance. The normalisation itself uses the
  biased variance in both.
- **Train mode is one custom-gradient op** (`batch_norm_train`) whose per-channel sums avoid XLA:CPU's slow
  reductions. XLA rewrites a large reduction into a tree of `reduce-window`s, which cannot fuse the
  elementwise expression they reduce, so Flax's train-mode BatchNorm writes and re-reads full-size
  temporaries (x², g * x-hat, ...) and runs six such reductions per layer. Here:
  - sums of a tensor are reductions over the leading (row) axis of its (rows, W * C) view, which are fast and
    accurate: 4 x 512 x 512 x 8, 1.0 ms against 3.8 ms as a reduction over (N, H, W);
  - sums of a product over the positions are the diagonal of a matmul when the tensor is large and has few
    channels (no temporary: 4.1 against 17 ms at 4 x 512 x 512 x 8), using E[x²] - E[x]² and
    sum(g * x) - mean * sum(g) (which lose a few bits when |mean| >> std, as Flax's default variance does);
    otherwise the row sums of the centred products, (x - mean)² and g * (x - mean);
  - the gradient is the closed form, dx = scale * rstd * (g - mean(g) - x-hat * mean(g * x-hat)).

  Forward + gradient, with the ReLU after it, batch 4, Flax's module -> this one (2 cores, ms): 64² x 4:
  0.46 -> 0.29; 64² x 64: 5.8 -> 1.9; 128² x 32: 13.3 -> 4.6; 256² x 16: 37 -> 21; 512² x 8: 70 -> 45
  (memory-bound there). The centred sums are closer to float64 than Flax's (tests/models/test_batchnorm.py).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

# Sums of products as a matmul's diagonal: only for tensors with at most this many channels (the matmul does
# C times the work) and at least this many elements (smaller ones are cheap to write as a temporary).
DIAG_MAX_CHANNELS = 16
DIAG_MIN_ELEMENTS = 1 << 22


def channel_sums(v: jnp.ndarray) -> jnp.ndarray:
    """Per-channel (last axis) float32 sum of `v` (rank >= 2) over every other axis."""
    c = v.shape[-1]
    return v.astype(jnp.float32).reshape(-1, v.shape[-2] * c).sum(0).reshape(-1, c).sum(0)


def _diagonal_sums(v: jnp.ndarray) -> bool:
    return v.shape[-1] <= DIAG_MAX_CHANNELS and v.size >= DIAG_MIN_ELEMENTS


def channel_dot(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Per-channel float32 sum of a * b over every other axis (same shapes), as a matmul's diagonal."""
    c = a.shape[-1]
    a2, b2 = a.astype(jnp.float32).reshape(-1, c), b.astype(jnp.float32).reshape(-1, c)
    return jnp.diagonal(jnp.dot(a2.T, b2, precision=jax.lax.Precision.HIGHEST))


def _count(x: jnp.ndarray) -> int:
    return x.size // x.shape[-1]


def _stats(x, epsilon):
    n = _count(x)
    mean = channel_sums(x) / n
    if _diagonal_sums(x):  # E[x²] - E[x]² (Flax's "fast variance"), no temporary
        var = jnp.maximum(channel_dot(x, x) / n - mean * mean, 0.0)
    else:  # two passes, (x - mean)² written as a temporary either way
        var = channel_sums(jnp.square(x.astype(jnp.float32) - mean)) / n
    return mean, var, jax.lax.rsqrt(var + epsilon)


def _normalize(x, mean, mul, bias, dtype):
    return ((x.astype(jnp.float32) - mean) * mul + bias).astype(dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _bn_train(x, scale, bias, epsilon, dtype):
    return _bn_train_fwd(x, scale, bias, epsilon, dtype)[0]


def _bn_train_fwd(x, scale, bias, epsilon, dtype):
    mean, var, rstd = _stats(x, epsilon)
    return (_normalize(x, mean, rstd * scale, bias, dtype), mean, var), (x, mean, rstd, scale)


def _bn_train_bwd(epsilon, dtype, res, cotangents):
    x, mean, rstd, scale = res
    g = cotangents[0].astype(jnp.float32)  # mean and var feed the running averages only (no gradient)
    n = _count(x)
    sum_g = channel_sums(g)
    if _diagonal_sums(x):
        sum_g_xc = channel_dot(g, x) - mean * sum_g
    else:
        sum_g_xc = channel_sums(g * (x.astype(jnp.float32) - mean))
    sum_g_xhat = sum_g_xc * rstd
    xhat = (x.astype(jnp.float32) - mean) * rstd
    dx = (scale * rstd) * (g - sum_g / n - xhat * (sum_g_xhat / n))
    return dx.astype(x.dtype), sum_g_xhat, sum_g


_bn_train.defvjp(_bn_train_fwd, _bn_train_bwd)


def batch_norm_train(x: jnp.ndarray, scale: jnp.ndarray, bias: jnp.ndarray, epsilon: float = 1e-5,
                     dtype: Any = None) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Train-mode BatchNorm over every axis but the last: (y, batch mean, biased batch variance).

    y = (x - mean) * rsqrt(var + epsilon) * scale + bias in `dtype` (default: x's and the params' promoted
    type), computed in float32. Differentiable in x, scale and bias; mean and var carry no gradient.
    """
    dtype = jnp.dtype(jnp.result_type(x, scale, bias) if dtype is None else dtype)
    y, mean, var = _bn_train(x, scale.astype(jnp.float32), bias.astype(jnp.float32), float(epsilon), dtype)
    return y, jax.lax.stop_gradient(mean), jax.lax.stop_gradient(var)


class BatchNorm(nn.Module):
    """`torch.nn.BatchNorm2d(C, eps, momentum=1 - momentum)` on the last axis (see the module docstring).

    `momentum` is Flax's convention (running = momentum * running + (1 - momentum) * batch); PyTorch's
    default 0.1 is 0.9 here. `use_running_average` may be given here or at call time, as in Flax.
    """

    use_running_average: bool | None = None
    momentum: float = 0.9
    epsilon: float = 1e-5
    dtype: Any = None
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, use_running_average: bool | None = None) -> jnp.ndarray:
        use_running_average = nn.merge_param("use_running_average", self.use_running_average,
                                             use_running_average)
        c = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", lambda s: jnp.zeros(s, jnp.float32), (c,))
        ra_var = self.variable("batch_stats", "var", lambda s: jnp.ones(s, jnp.float32), (c,))
        scale = self.param("scale", nn.initializers.ones, (c,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (c,), self.param_dtype)
        dtype = jnp.result_type(x, scale, bias) if self.dtype is None else self.dtype
        if use_running_average:
            return _normalize(x, ra_mean.value, jax.lax.rsqrt(ra_var.value + self.epsilon) * scale, bias, dtype)
        y, mean, var = batch_norm_train(x, scale, bias, self.epsilon, dtype)
        if not self.is_initializing():
            n = _count(x)
            unbiased = var * (n / (n - 1)) if n > 1 else var
            ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
            ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * unbiased
        return y
