"""`nn.BatchNorm2d` with PyTorch's semantics (NHWC, features last).

Same variables as `flax.linen.BatchNorm` (params `scale`, `bias`; batch_stats `mean`, `var`), so checkpoints
and `torch_import` are unchanged. One difference from Flax's module: the batch variance that updates the
running variance is the unbiased one (n / (n - 1)), as `torch.nn.BatchNorm2d` does; Flax updates it with the
biased variance. The normalisation itself uses the biased variance in both.

The train-mode pass is the module's `normalize_batch` field (`batch_norm_train` by default); `models.cpu`
passes one that XLA:CPU runs faster, with the same result.
"""

from __future__ import annotations

from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp


def count(x: jnp.ndarray) -> int:
    """Elements per channel (last axis) of `x`."""
    return x.size // x.shape[-1]


def normalize(x, mean, mul, bias, dtype):
    """(x - mean) * mul + bias in float32, cast to `dtype`."""
    return ((x.astype(jnp.float32) - mean) * mul + bias).astype(dtype)


def batch_norm_train(x: jnp.ndarray, scale: jnp.ndarray, bias: jnp.ndarray, epsilon: float = 1e-5,
                     dtype: Any = None) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Train-mode BatchNorm over every axis but the last: (y, batch mean, biased batch variance).

    y = (x - mean) * rsqrt(var + epsilon) * scale + bias in `dtype` (default: x's and the params' promoted
    type), computed in float32. Differentiable in x, scale and bias; mean and var carry no gradient.
    """
    dtype = jnp.dtype(jnp.result_type(x, scale, bias) if dtype is None else dtype)
    axes = tuple(range(x.ndim - 1))
    x32 = x.astype(jnp.float32)
    mean = x32.mean(axes)
    var = jnp.square(x32 - mean).mean(axes)
    mul = jax.lax.rsqrt(var + epsilon) * scale.astype(jnp.float32)
    y = normalize(x, mean, mul, bias.astype(jnp.float32), dtype)
    return y, jax.lax.stop_gradient(mean), jax.lax.stop_gradient(var)


class BatchNorm(nn.Module):
    """`torch.nn.BatchNorm2d(C, eps, momentum=1 - momentum)` on the last axis (see the module docstring).

    `momentum` is Flax's convention (running = momentum * running + (1 - momentum) * batch); PyTorch's
    default 0.1 is 0.9 here. `use_running_average` may be given here or at call time, as in Flax.
    `normalize_batch` is the train-mode pass, with `batch_norm_train`'s signature and result.
    """

    use_running_average: bool | None = None
    momentum: float = 0.9
    epsilon: float = 1e-5
    dtype: Any = None
    param_dtype: Any = jnp.float32
    normalize_batch: Callable = batch_norm_train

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
            return normalize(x, ra_mean.value, jax.lax.rsqrt(ra_var.value + self.epsilon) * scale, bias, dtype)
        y, mean, var = self.normalize_batch(x, scale, bias, self.epsilon, dtype)
        if not self.is_initializing():
            n = count(x)
            unbiased = var * (n / (n - 1)) if n > 1 else var
            ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
            ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * unbiased
        return y
