"""Inputs and outputs of the class-agnostic Table II baselines (GG-CNN on depth, GR-ConvNet on RGB-D).

Their training stage and their evaluation both use these, so the two cannot drift: the input
(`baseline_inputs`) and the bilinear resize of the maps to the input size (GG-CNN's transposed convolutions
give other sizes for inputs other than 300 px). The width map is width_mm / `WIDTH_SCALE_MM`, as GG-CNN's is
opening_px / 150. `post_process` is upstream's host-side post-processing of the maps (GR-ConvNet
`inference/post_process.py`): Q, angle = atan2(sin, cos) / 2 and width = 150 x the width map, each smoothed
by skimage's ``gaussian`` (sigma 2, 2, 1; mode 'nearest', truncate 4), here `scipy.ndimage.gaussian_filter`
with the same settings; the released baselines (`fsg_jax.baselines`) and the evaluation's rows both use it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.ndimage import gaussian_filter

from fsg_jax.models.ggcnn import normalize_depth_ggcnn

WIDTH_SCALE_MM = 150.0  # GG-CNN-style width map: width_mm / 150
Q_SIGMA, ANGLE_SIGMA, WIDTH_SIGMA = 2.0, 2.0, 1.0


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


def _gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    # skimage.filters.gaussian(img, sigma, preserve_range=True): float64, mode 'nearest', truncate 4
    return gaussian_filter(np.asarray(img, np.float64), sigma, mode="nearest", truncate=4.0)


def post_process(pos, cos, sin, width) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw (H, W) network maps -> (Q, angle_rad, 150 x width), smoothed as upstream (float64, host)."""
    angle = np.arctan2(np.asarray(sin, np.float64), np.asarray(cos, np.float64)) / 2.0
    return (_gaussian(pos, Q_SIGMA), _gaussian(angle, ANGLE_SIGMA),
            _gaussian(np.asarray(width, np.float64) * WIDTH_SCALE_MM, WIDTH_SIGMA))
