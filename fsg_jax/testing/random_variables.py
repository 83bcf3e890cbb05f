"""Random variables for a module without compiling its `init` (which costs minutes on a small CPU).

`jax.eval_shape(module.init, ...)` gives the tree's shapes for free; this fills it with numpy draws:
kernels ~ N(0, 1/fan_in), biases ~ N(0, 0.1²), BatchNorm scale ~ U(0.5, 1.5), running mean ~ N(0, 0.2²),
running var ~ U(0.5, 1.5) (so eval-mode BatchNorm is not the identity). `as_state_dict` writes such a tree in
upstream's PyTorch key layout (hand-built "released" files for the import tests).
"""

from __future__ import annotations

import jax
import numpy as np
from flax.traverse_util import flatten_dict

from fsg_jax.models.torch_import import torch_key


def random_like(template: dict, seed: int = 0) -> dict:
    """A variables tree shaped like `template` ({'params', 'batch_stats', ...}) with random float32 leaves."""
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        shape = tuple(leaf.shape)
        if name == "kernel":
            fan_in = int(np.prod(shape[:-1])) or 1
            return (rng.normal(size=shape) / np.sqrt(fan_in)).astype(np.float32)
        if name in ("scale", "var"):
            return rng.uniform(0.5, 1.5, size=shape).astype(np.float32)
        if name == "mean":
            return (rng.normal(size=shape) * 0.2).astype(np.float32)
        return (rng.normal(size=shape) * 0.1).astype(np.float32)

    return jax.tree_util.tree_map_with_path(fill, template)


def as_state_dict(variables: dict, prefix: str = "") -> dict:
    """A variables tree in upstream's PyTorch layout: {`prefix` + key: numpy array}, kernels HWIO -> OIHW
    ((I, O) -> (O, I)), the inverse of `torch_import.convert_state_dict`'s default transforms (modules with
    transposed convolutions need their own rule)."""
    out = {}
    for (collection, *path), leaf in flatten_dict(variables).items():
        value = np.asarray(leaf)
        if collection == "params" and path[-1] == "kernel" and value.ndim in (2, 4):
            value = value.T if value.ndim == 2 else np.transpose(value, (3, 2, 0, 1))
        out[prefix + torch_key(collection, tuple(path))] = value
    return out
