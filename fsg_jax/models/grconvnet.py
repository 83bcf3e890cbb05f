"""GR-ConvNet, variant grconvnet3 (skumra/robotic-grasping `inference/models/grconvnet3.py`), NHWC.

Input: (B, H, W, in_channels) with in_channels = 4: [depth, R, G, B], depth normalised with
`fsg_jax.models.ggcnn.normalize_depth_ggcnn` and RGB as ``/255 - mean``; 1 (depth) or 3 (RGB) also work.
Output: dict ``{'pos', 'cos', 'sin', 'width'}`` of (B, H, W, 1) raw maps (for H = 224 or 300 and any H
with H % 4 == 0 the output has the input's size); width target is L / (S/2) upstream.

Structure: conv 9 (p4) -> conv 4/2 (p1) -> conv 4/2 (p1), each + BN + ReLU; 5 residual blocks
(conv-BN-ReLU-conv-BN, + x, no ReLU after the add); convT 4/2 (p1, op1) + BN + ReLU; convT 4/2 (p2, op1)
+ BN + ReLU; convT 9/1 (p4); heads: Dropout(p) if `dropout` then 2x2 convs. 1,900,900 parameters.
Convolutions and BatchNorms are the `conv` / `norm` fields' modules (`nn.Conv`, `batchnorm.BatchNorm`;
`models.build` passes the `models.cpu` ones).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from fsg_jax.models.batchnorm import BatchNorm
from fsg_jax.models.conv_transpose import ConvTranspose2d
from fsg_jax.models.ggcnn import HEAD_NAMES, _XAVIER, ModuleDef, _check_in, _conv
from fsg_jax.models.unet import batch_norm


class ResidualBlock(nn.Module):
    """conv3x3 -> BN -> ReLU -> conv3x3 -> BN, + input (convs have biases, as upstream)."""

    features: int
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        y = _conv(self.conv, self.features, 3, 1, 1, dtype=self.dtype, name="conv1")(x)
        y = nn.relu(batch_norm(self.norm, train, self.dtype, "bn1")(y))
        y = _conv(self.conv, self.features, 3, 1, 1, dtype=self.dtype, name="conv2")(y)
        return batch_norm(self.norm, train, self.dtype, "bn2")(y) + x


class GRConvNet(nn.Module):
    """GR-ConvNet (grconvnet3, `GenerativeResnet`); `filters` = channel_size (32)."""

    in_channels: int = 4
    filters: int = 32
    num_classes: int = 1  # upstream's output_channels (channels of each head)
    dropout: bool = False
    dropout_prob: float = 0.0
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool = False) -> dict:
        c, d = int(self.filters), self.dtype
        x = _check_in(x, self.in_channels, "GRConvNet").astype(d)
        x = nn.relu(batch_norm(self.norm, train, d, "bn1")(_conv(self.conv, c, 9, 1, 4, dtype=d, name="conv1")(x)))
        x = nn.relu(batch_norm(self.norm, train, d, "bn2")(_conv(self.conv, 2 * c, 4, 2, 1, dtype=d, name="conv2")(x)))
        x = nn.relu(batch_norm(self.norm, train, d, "bn3")(_conv(self.conv, 4 * c, 4, 2, 1, dtype=d, name="conv3")(x)))
        for i in range(1, 6):
            x = ResidualBlock(4 * c, dtype=d, conv=self.conv, norm=self.norm, name=f"res{i}")(x, train)
        x = ConvTranspose2d(2 * c, 4, 2, 1, 1, kernel_init=_XAVIER, dtype=d, name="conv4")(x)
        x = nn.relu(batch_norm(self.norm, train, d, "bn4")(x))
        x = ConvTranspose2d(c, 4, 2, 2, 1, kernel_init=_XAVIER, dtype=d, name="conv5")(x)
        x = nn.relu(batch_norm(self.norm, train, d, "bn5")(x))
        x = ConvTranspose2d(c, 9, 1, 4, 0, kernel_init=_XAVIER, dtype=d, name="conv6")(x)
        out = {}
        for h in HEAD_NAMES:
            y = x
            if self.dropout:
                # nn.Dropout of each head (dropout_pos ...): no parameters, so the naming is free.
                y = nn.Dropout(self.dropout_prob, deterministic=not train, name=f"dropout_{h[:3]}")(y)
            out[h] = _conv(self.conv, self.num_classes, 2, dtype=d, name=f"{h}_output")(y)
        return out
