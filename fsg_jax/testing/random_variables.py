"""Random variables for a module without compiling its `init` (which costs minutes on a small CPU).

`jax.eval_shape(module.init, ...)` gives the tree's shapes for free; this fills it with numpy draws:
kernels ~ N(0, 1/fan_in), biases ~ N(0, 0.1²), BatchNorm scale ~ U(0.5, 1.5), running mean ~ N(0, 0.2²),
running var ~ U(0.5, 1.5) (so eval-mode BatchNorm is not the identity).
"""

from __future__ import annotations

import jax
import numpy as np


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
