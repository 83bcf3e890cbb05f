"""GG-CNN and GG-CNN2 (dougsm/ggcnn `models/ggcnn.py`, `models/ggcnn2.py`), NHWC, class-agnostic baselines.

Input: (B, H, W, in_channels) depth normalised with `normalize_depth_ggcnn` (``clip(depth_m - mean, -1,
1)``), optionally followed by RGB (``/255 - mean``) for in_channels = 4 ([depth, R, G, B]).
Output: dict ``{'pos', 'cos', 'sin', 'width'}`` of (B, H', W', 1) raw maps: grasp quality, cos 2θ,
sin 2θ and width / 150 px. GG-CNN: H' = H for H = 300 (other sizes change it, e.g. 224 -> 228, as
upstream); GG-CNN2: H' = H for H divisible by 4.

Parameter names are the upstream keys (``conv1.weight``; GG-CNN2's ``features.<i>.weight`` Sequential
indices), so `torch_import.convert('ggcnn', state_dict)` loads the released files. Convolutions are the
`conv` field's module (`nn.Conv`; `models.build` passes the `models.cpu` one).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from fsg_jax.models.conv_transpose import ConvTranspose2d
from fsg_jax.models.layers import max_pool_2x2, resize_bilinear

ModuleDef = Any  # a Linen module class, or a functools.partial of one (as flax's examples/imagenet)

_XAVIER = nn.initializers.xavier_uniform()  # upstream initialises every conv with xavier_uniform_
HEAD_NAMES = ("pos", "cos", "sin", "width")


def normalize_depth_ggcnn(depth_mm: jnp.ndarray) -> jnp.ndarray:
    """GG-CNN / GR-ConvNet depth normalisation of one image: ``clip(depth_m - mean(depth_m), -1, 1)``.

    `depth_mm` is (..., H, W); the mean is taken over the last two axes (per image), as upstream's
    `DepthImage.normalise` does on a single image.
    """
    depth_m = depth_mm / 1000.0
    return jnp.clip(depth_m - depth_m.mean(axis=(-2, -1), keepdims=True), -1.0, 1.0)


def _conv(conv: ModuleDef, features, kernel, stride=1, padding=0, dilation=1, dtype=jnp.float32, name=None):
    """Upstream's square ``nn.Conv2d`` (bias, xavier_uniform_ init) as a `conv` (`nn.Conv`-like) module."""
    return conv(features, (kernel, kernel), strides=stride, padding=padding, kernel_dilation=dilation,
                use_bias=True, kernel_init=_XAVIER, dtype=dtype, name=name)


def grasp_heads(conv: ModuleDef, x: jnp.ndarray, kernel: int, dtype: Any) -> dict:
    """The four linear 1-channel heads ``pos_output``, ``cos_output``, ``sin_output``, ``width_output``."""
    return {h: _conv(conv, 1, kernel, dtype=dtype, name=f"{h}_output")(x) for h in HEAD_NAMES}


def _check_in(x: jnp.ndarray, in_channels: int, what: str) -> jnp.ndarray:
    if x.ndim != 4 or x.shape[-1] != in_channels:
        raise ValueError(f"{what}: input must be (B, H, W, {in_channels}) (in_channels), got {x.shape}")
    return x


class GGCNN(nn.Module):
    """GG-CNN: conv 9/3 32 -> 5/2 16 -> 3/2 8 -> convT 3/2 8 -> 5/2 16 -> 9/3 32 -> 4 heads 2x2. 62,420 params."""

    in_channels: int = 1
    filters: tuple[int, ...] = (32, 16, 8, 8, 16, 32)
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool = False) -> dict:
        f = tuple(self.filters)
        d = self.dtype
        x = _check_in(x, self.in_channels, "GGCNN").astype(d)
        x = nn.relu(_conv(self.conv, f[0], 9, 3, 3, dtype=d, name="conv1")(x))
        x = nn.relu(_conv(self.conv, f[1], 5, 2, 2, dtype=d, name="conv2")(x))
        x = nn.relu(_conv(self.conv, f[2], 3, 2, 1, dtype=d, name="conv3")(x))
        x = nn.relu(ConvTranspose2d(f[3], 3, 2, 1, 1, kernel_init=_XAVIER, dtype=d, name="convt1")(x))
        x = nn.relu(ConvTranspose2d(f[4], 5, 2, 2, 1, kernel_init=_XAVIER, dtype=d, name="convt2")(x))
        x = nn.relu(ConvTranspose2d(f[5], 9, 3, 3, 1, kernel_init=_XAVIER, dtype=d, name="convt3")(x))
        return grasp_heads(self.conv, x, 2, d)


class GGCNN2(nn.Module):
    """GG-CNN2: 2 x (conv, conv, maxpool), 2 dilated convs, a 2-stage x2 decoder, 1x1 heads; 66,676 params.

    `decoder='upsample'` (default) is dougsm/ggcnn HEAD (8104fd4, July 2020, "use upsampling instead of
    inverse convolutions"; the released GG-CNN2 weights came after it): ``UpsamplingBilinear2d(2)``
    (align_corners=True) -> Conv3x3 (p 1) + ReLU, twice; Sequential indices 15 and 18.
    `decoder='transpose'` is the 2019 version: ``ConvTranspose2d(3, stride 2, padding 1, output_padding 1)``
    + ReLU twice; indices 14 and 16. Both have the same parameter count. Layer names are the indices of
    upstream's ``features`` Sequential. The input size should be divisible by 4.
    """

    in_channels: int = 1
    filters: tuple[int, ...] = (16, 16, 32, 16)
    l3_kernel: int = 5
    dilations: tuple[int, int] = (2, 4)
    decoder: str = "upsample"
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool = False) -> dict:
        f = tuple(self.filters)
        d, k3 = self.dtype, self.l3_kernel
        x = _check_in(x, self.in_channels, "GGCNN2").astype(d)
        x = nn.relu(_conv(self.conv, f[0], 11, 1, 5, dtype=d, name="features.0")(x))
        x = nn.relu(_conv(self.conv, f[0], 5, 1, 2, dtype=d, name="features.2")(x))
        x = max_pool_2x2(x)
        x = nn.relu(_conv(self.conv, f[1], 5, 1, 2, dtype=d, name="features.5")(x))
        x = nn.relu(_conv(self.conv, f[1], 5, 1, 2, dtype=d, name="features.7")(x))
        x = max_pool_2x2(x)
        d0, d1 = self.dilations
        x = nn.relu(_conv(self.conv, f[2], k3, 1, k3 // 2 * d0, d0, dtype=d, name="features.10")(x))
        x = nn.relu(_conv(self.conv, f[2], k3, 1, k3 // 2 * d1, d1, dtype=d, name="features.12")(x))
        if self.decoder == "upsample":
            for idx in (15, 18):
                x = resize_bilinear(x, (2 * x.shape[1], 2 * x.shape[2]), align_corners=True)
                x = nn.relu(_conv(self.conv, f[3], 3, 1, 1, dtype=d, name=f"features.{idx}")(x))
        elif self.decoder == "transpose":
            for idx in (14, 16):
                x = nn.relu(ConvTranspose2d(f[3], 3, 2, 1, 1, kernel_init=_XAVIER, dtype=d, name=f"features.{idx}")(x))
        else:
            raise ValueError(f"GGCNN2: decoder must be 'upsample' or 'transpose', got {self.decoder!r}")
        return grasp_heads(self.conv, x, 1, d)
