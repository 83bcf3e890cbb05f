"""The models' ops as XLA:CPU runs them fastest; every program differs by backend only here.

The model files are plain Linen: they take their convolution and BatchNorm as `conv` / `norm` module
fields (flax's examples/imagenet style) and ASGNet its batch mapping as `map_images`. `models.build` passes
the ones of this package (`OPS`), each of which is the plain op except where the program is lowered for the
CPU (`jax.lax.platform_dependent`, whose other branches are not lowered at all):

  * `Conv`: `nn.Conv` whose convolutions go through `conv_dispatch` (Winograd, the native kernels,
    multiply-adds, im2col; `winograd`, `native_conv`);
  * `BatchNorm`: `models.batchnorm.BatchNorm` whose train-mode pass is `batchnorm.batch_norm_train`
    (one custom-gradient op with reductions that suit XLA:CPU);
  * `map_images`: large eval batches of ASGNet's trunk one image at a time (XLA:CPU runs some large-image
    programs faster so).

On a GPU the programs hold plain convolutions and BatchNorms (`tests/test_export_cuda.py` checks it with
`jax.export` for CUDA, which needs no GPU). Measurements: docs/performance.md, "Convolutions", and
docs/performance-history.md, "CPU rewrites of the models".
"""

from __future__ import annotations

import functools
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from fsg_jax.models import batchnorm as plain_batchnorm
from fsg_jax.models.cpu import batchnorm, conv_dispatch

# Eval batches of images of at least this many pixels run one image at a time on the CPU (`map_images`).
PER_IMAGE_MIN_PIXELS = 361 * 361

Conv = functools.partial(nn.Conv, conv_general_dilated=conv_dispatch.conv_general_dilated)
BatchNorm = functools.partial(plain_batchnorm.BatchNorm, normalize_batch=batchnorm.batch_norm_train)


def per_image(fn: Callable, x: jnp.ndarray) -> jnp.ndarray:
    """`fn(x)` for a batch-major array `x`; lowered for the CPU, as a loop over single images. `fn` must treat
    images independently."""
    return jax.lax.platform_dependent(x, cpu=lambda a: jax.lax.map(lambda xi: fn(xi[None])[0], a), default=fn)


def map_images(fn: Callable, images: jnp.ndarray) -> jnp.ndarray:
    """ASGNet's `map_images`: `fn(images)`, by `per_image` for batches of more than one large image."""
    if images.shape[0] > 1 and images.shape[1] * images.shape[2] >= PER_IMAGE_MIN_PIXELS:
        return per_image(fn, images)
    return fn(images)


# the `build` overrides of every module that has the field
OPS = {"conv": Conv, "norm": BatchNorm, "map_images": map_images}
