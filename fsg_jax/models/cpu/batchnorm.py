"""Train-mode BatchNorm as one custom-gradient op whose per-channel sums suit XLA:CPU.

XLA rewrites a large reduction into a tree of `reduce-window`s, which cannot fuse the elementwise
expression they reduce, so a plain train-mode BatchNorm writes and re-reads full-size temporaries (x²,
g * x-hat, ...) and runs six such reductions per layer. Here:

- sums of a tensor are reductions over the leading (row) axis of its (rows, W * C) view;
- sums of a product over the positions are the diagonal of a matmul when the tensor is large and has few
  channels (no temporary), using E[x²] - E[x]² and sum(g * x) - mean * sum(g) (which lose a few bits when
  |mean| >> std, as Flax's default variance does); otherwise the row sums of the centred products,
  (x - mean)² and g * (x - mean);
- the gradient is the closed form, dx = scale * rstd * (g - mean(g) - x-hat * mean(g * x-hat)).

`batch_norm_train` is `models.batchnorm.batch_norm_train` wherever the program is not lowered for the CPU.
Measurements: docs/performance-history.md, "CPU rewrites of the models".
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from fsg_jax.models import batchnorm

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


def _stats(x, epsilon):
    n = batchnorm.count(x)
    mean = channel_sums(x) / n
    if _diagonal_sums(x):  # E[x²] - E[x]² (Flax's "fast variance"), no temporary
        var = jnp.maximum(channel_dot(x, x) / n - mean * mean, 0.0)
    else:  # two passes, (x - mean)² written as a temporary either way
        var = channel_sums(jnp.square(x.astype(jnp.float32) - mean)) / n
    return mean, var, jax.lax.rsqrt(var + epsilon)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _bn_train(x, scale, bias, epsilon, dtype):
    return _bn_train_fwd(x, scale, bias, epsilon, dtype)[0]


def _bn_train_fwd(x, scale, bias, epsilon, dtype):
    mean, var, rstd = _stats(x, epsilon)
    return (batchnorm.normalize(x, mean, rstd * scale, bias, dtype), mean, var), (x, mean, rstd, scale)


def _bn_train_bwd(epsilon, dtype, res, cotangents):
    x, mean, rstd, scale = res
    g = cotangents[0].astype(jnp.float32)  # mean and var feed the running averages only (no gradient)
    n = batchnorm.count(x)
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


def fast_batch_norm_train(x: jnp.ndarray, scale: jnp.ndarray, bias: jnp.ndarray, epsilon: float = 1e-5,
                          dtype: Any = None) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """`models.batchnorm.batch_norm_train` (same arguments and result) as the custom-gradient op, on every
    backend (the tests compare it with the plain one)."""
    dtype = jnp.dtype(jnp.result_type(x, scale, bias) if dtype is None else dtype)
    y, mean, var = _bn_train(x, scale.astype(jnp.float32), bias.astype(jnp.float32), float(epsilon), dtype)
    return y, jax.lax.stop_gradient(mean), jax.lax.stop_gradient(var)


def batch_norm_train(x: jnp.ndarray, scale: jnp.ndarray, bias: jnp.ndarray, epsilon: float = 1e-5,
                     dtype: Any = None) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """`models.batchnorm.batch_norm_train`; lowered for the CPU, `fast_batch_norm_train`."""
    return jax.lax.platform_dependent(
        x, scale, bias, cpu=functools.partial(fast_batch_norm_train, epsilon=epsilon, dtype=dtype),
        default=functools.partial(batchnorm.batch_norm_train, epsilon=epsilon, dtype=dtype))
