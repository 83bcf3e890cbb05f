"""The UNet blocks of FSG-Net's heads (milesial Pytorch-UNet, `bilinear=True`), NHWC.

Submodule names are the PyTorch key prefixes (see `torch_import`), e.g. ``inc.double_conv.0.weight`` is
``params['inc']['double_conv.0']['kernel']``:

- `DoubleConv`: ``double_conv.{0,1,3,4}`` = Conv3x3 (pad 1, no bias) -> BN -> ReLU -> Conv3x3 -> BN -> ReLU.
- `Down`: ``maxpool_conv.1`` = MaxPool 2x2 (floor) -> DoubleConv.
- `Up`: x2 bilinear upsample with align_corners=True, zero-pad to the skip's size (diff//2 left/top, the
  rest right/bottom), concat [skip, upsampled], ``conv`` = DoubleConv(cin -> cout, mid cin//2).
- `OutConv`: ``conv`` = Conv1x1 with bias, no activation.

The 3x3 convolutions and BatchNorms are the blocks' `conv` / `norm` modules (`nn.Conv`,
`batchnorm.BatchNorm`; `models.build` passes the `models.cpu` ones), as flax's examples/imagenet binds them.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from fsg_jax.models.batchnorm import BatchNorm
from fsg_jax.models.layers import max_pool_2x2, resize_bilinear

ModuleDef = Any  # a Linen module class, or a functools.partial of one (as flax's examples/imagenet)


def batch_norm(norm: ModuleDef, train: bool, dtype: Any, name: str):
    """`nn.BatchNorm2d` as a `norm` (`BatchNorm`-like) module (PyTorch's defaults are BatchNorm's);
    running averages unless `train`."""
    return norm(use_running_average=not train, dtype=dtype, name=name)


def pad_to(x: jnp.ndarray, height: int, width: int) -> jnp.ndarray:
    """Zero-pad NHWC `x` to (height, width): diff//2 on top/left, the rest on bottom/right (milesial `Up`)."""
    dy, dx = height - x.shape[1], width - x.shape[2]
    if dy < 0 or dx < 0:
        raise ValueError(f"cannot pad {x.shape[1:3]} down to ({height}, {width})")
    return jnp.pad(x, ((0, 0), (dy // 2, dy - dy // 2), (dx // 2, dx - dx // 2), (0, 0)))


class DoubleConv(nn.Module):
    """(Conv3x3 no-bias -> BN -> ReLU) x 2; `mid_features` defaults to `features`."""

    features: int
    mid_features: int | None = None
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        mid = self.mid_features or self.features
        conv = functools.partial(self.conv, kernel_size=(3, 3), padding=1, use_bias=False, dtype=self.dtype)
        x = conv(mid, name="double_conv.0")(x)
        x = nn.relu(batch_norm(self.norm, train, self.dtype, "double_conv.1")(x))
        x = conv(self.features, name="double_conv.3")(x)
        return nn.relu(batch_norm(self.norm, train, self.dtype, "double_conv.4")(x))


class Down(nn.Module):
    """MaxPool 2x2 -> DoubleConv."""

    features: int
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        return DoubleConv(self.features, dtype=self.dtype, conv=self.conv, norm=self.norm,
                          name="maxpool_conv.1")(max_pool_2x2(x), train)


class Up(nn.Module):
    """x2 align-corners upsample of the deep input, pad to the skip, concat [skip, up], DoubleConv(mid cin//2)."""

    features: int
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, deep: jnp.ndarray, skip: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        up = resize_bilinear(deep, (2 * deep.shape[1], 2 * deep.shape[2]), align_corners=True)
        up = pad_to(up, skip.shape[1], skip.shape[2])
        x = jnp.concatenate([skip.astype(self.dtype), up.astype(self.dtype)], axis=-1)
        return DoubleConv(self.features, x.shape[-1] // 2, dtype=self.dtype, conv=self.conv, norm=self.norm,
                          name="conv")(x, train)


class OutConv(nn.Module):
    """Conv1x1 with bias: raw logits / regression values."""

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        return nn.Conv(self.features, (1, 1), use_bias=True, dtype=self.dtype, name="conv")(x)


def unet5(x: jnp.ndarray, filters, num_classes: int, dtype: Any, train: bool, conv: ModuleDef = nn.Conv,
          norm: ModuleDef = BatchNorm) -> jnp.ndarray:
    """The 4-downsampling UNet of FSG-Net's Backbone / Angle / Width (upstream `filters_size[1:6]`).

    Call it inside a compact method: its layers become direct children of the caller (``inc``, ``down1``
    ... ``outc``), which is what upstream's state_dict keys need (no extra nesting level).

    `filters` = (f1, f2, f3, f4, f5) exactly as upstream's list (the bilinear factor 2 halves f5 and the
    decoder widths): inc f1, down1 f2, down2 f3, down3 f4, down4 f5//2, up1 f4//2, up2 f3//2, up3 f2//2,
    up4 f1, outc `num_classes`. Backbone (8, 16, 32, 64, 128) -> encoder channels 8-16-32-64-64.
    `conv` / `norm`: the blocks' 3x3 convolution and BatchNorm modules.
    """
    f1, f2, f3, f4, f5 = _check_filters(filters, 5)
    x1 = DoubleConv(f1, dtype=dtype, conv=conv, norm=norm, name="inc")(x, train)
    x2 = Down(f2, dtype=dtype, conv=conv, norm=norm, name="down1")(x1, train)
    x3 = Down(f3, dtype=dtype, conv=conv, norm=norm, name="down2")(x2, train)
    x4 = Down(f4, dtype=dtype, conv=conv, norm=norm, name="down3")(x3, train)
    x5 = Down(f5 // 2, dtype=dtype, conv=conv, norm=norm, name="down4")(x4, train)
    y = Up(f4 // 2, dtype=dtype, conv=conv, norm=norm, name="up1")(x5, x4, train)
    y = Up(f3 // 2, dtype=dtype, conv=conv, norm=norm, name="up2")(y, x3, train)
    y = Up(f2 // 2, dtype=dtype, conv=conv, norm=norm, name="up3")(y, x2, train)
    y = Up(f1, dtype=dtype, conv=conv, norm=norm, name="up4")(y, x1, train)
    return OutConv(num_classes, dtype=dtype, name="outc")(y)


def unet3(x: jnp.ndarray, filters, num_classes: int, dtype: Any, train: bool, conv: ModuleDef = nn.Conv,
          norm: ModuleDef = BatchNorm) -> jnp.ndarray:
    """The 2-downsampling UNet of FSG-Net's Quality module (upstream `filters_size_down[1:4]`).

    `filters` = (f1, f2, f3): inc f1, down3 f2, down4 f3//2, up3 f2//2, up4 f1, outc `num_classes`.
    Upstream's names are kept (down3/down4/up3/up4: the first two levels were commented out upstream).
    Default (8, 10, 12) -> 8-10-6 encoder, 6,153 parameters. Call inside a compact method (see `unet5`).
    """
    f1, f2, f3 = _check_filters(filters, 3)
    x1 = DoubleConv(f1, dtype=dtype, conv=conv, norm=norm, name="inc")(x, train)
    x3 = Down(f2, dtype=dtype, conv=conv, norm=norm, name="down3")(x1, train)
    x4 = Down(f3 // 2, dtype=dtype, conv=conv, norm=norm, name="down4")(x3, train)
    y = Up(f2 // 2, dtype=dtype, conv=conv, norm=norm, name="up3")(x4, x3, train)
    y = Up(f1, dtype=dtype, conv=conv, norm=norm, name="up4")(y, x1, train)
    return OutConv(num_classes, dtype=dtype, name="outc")(y)


def _check_filters(filters, n: int) -> tuple[int, ...]:
    filters = tuple(int(f) for f in filters)
    if len(filters) != n or min(filters) < 1:
        raise ValueError(f"filters must be {n} positive channel counts (upstream's list), got {filters}")
    return filters
