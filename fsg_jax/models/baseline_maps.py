"""Inputs and outputs of the class-agnostic Table II baselines (GG-CNN on depth, GR-ConvNet on RGB-D).

Their training stage and their evaluation both use these, so the two cannot drift: the input
(`baseline_inputs`) and the bilinear resize of the maps to the input size (GG-CNN's transposed convolutions
give other sizes for inputs other than 300 px). The width map is width_mm / `WIDTH_SCALE_MM`, as GG-CNN's is
opening_px / 150; the evaluation decodes the maps with upstream's post-processing (`fsg_jax.baselines`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fsg_jax.models.ggcnn import normalize_depth_ggcnn

WIDTH_SCALE_MM = 150.0  # GG-CNN-style width map: width_mm / 150


def baseline_inputs(depth_mm: jnp.ndarray, rgb_255: jnp.ndarray, name: str) -> jnp.ndarray:
    """GG-CNN's input: its normalised depth (B, H, W, 1); GR-ConvNet's: [depth, RGB / 255 - 0.5] (B, H, W, 4)."""
    d = normalize_depth_ggcnn(depth_mm.astype(jnp.float32))[..., None]
    if name == "grconvnet":
        return jnp.concatenate([d, rgb_255.astype(jnp.float32) / 255.0 - 0.5], -1)
    return d


def resize_grasp_maps(maps: dict, hw: tuple[int, int]) -> dict:
    """{head: (B, h, w, 1)} -> {head: (B, H, W)} float32, bilinear."""
    return {k: jax.image.resize(v.astype(jnp.float32), (v.shape[0], *hw, v.shape[-1]), "bilinear")[..., 0]
            for k, v in maps.items()}
