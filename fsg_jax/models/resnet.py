"""PSPNet-style deep-stem, dilated ResNet ("resnet50_v2" of hszhao/semseg), NHWC.

This is the trunk shared by ASGNet, PFENet and SCL:

* stem: three 3x3 convs 3->64 (stride 2) -> 64 -> 128, each with BN + ReLU, then max-pool 3/2/1;
* Bottleneck blocks with the stride on the 3x3 conv (v1.5), downsample = 1x1 conv + BN;
* layer3: every 3x3 conv dilation 2 / padding 2 / stride 1 (first block included, no multi-grid) and
  its downsample stride 1; layer4 likewise with dilation 4. Output stride 8, so an input of side
  H gives features of side (H - 1) // 8 + 1 when (H - 1) % 8 == 0 (473 -> 60, 721 -> 91).

Parameter names follow the PyTorch modules one-to-one (see `torch_import.py`), in one of two layouts:

* ``stem_layout='pspnet'``: the stem is ``conv1 bn1 conv2 bn2 conv3 bn3`` at the top level, as in
  PSPNet's ``resnet50_v2.pth`` (which also holds ``fc.*``: drop it, or use ``strict=False``);
* ``stem_layout='sequential'``: the stem is ``layer0.{0,1,3,4,6,7}``, as in the few-shot models, whose
  ``layer0`` is ``nn.Sequential(conv1, bn1, relu1, conv2, bn2, relu2, conv3, bn3, relu3, maxpool)``.
  `pspnet_to_sequential_keys` renames a ``resnet50_v2.pth`` state_dict into this layout.

BatchNorm: eps 1e-5, PyTorch momentum 0.1 == Flax momentum 0.9. ``train=True`` normalises with batch
statistics and updates ``batch_stats`` (mutable), as upstream's never-``eval()``-ed trunk does. A frozen
trunk is called with ``train=False`` by its few-shot module (their `frozen_trunk` field,
`fewshot_common.trunk_train`), which the fss stage sets when it freezes the trunk.
"""

from __future__ import annotations

import functools
from typing import Any, Mapping, Sequence

import flax.linen as nn
import jax.numpy as jnp

from fsg_jax.models.batchnorm import BatchNorm

ModuleDef = Any  # a Linen module class, or a functools.partial of one (as flax's examples/imagenet)

_STEM_NAMES = {
    # (conv1, bn1, conv2, bn2, conv3, bn3)
    "pspnet": ("conv1", "bn1", "conv2", "bn2", "conv3", "bn3"),
    "sequential": ("layer0.0", "layer0.1", "layer0.3", "layer0.4", "layer0.6", "layer0.7"),
}


def torch_conv(conv: ModuleDef, features: int, kernel: int, *, stride: int = 1, dilation: int = 1,
               padding: int = 0, use_bias: bool = False, dtype: Any = jnp.float32, name: str | None = None):
    """`nn.Conv2d(..., padding=padding)` as a `conv` (`nn.Conv`-like) module, with PyTorch's explicit
    symmetric padding (HWIO kernel)."""
    return conv(features, (kernel, kernel), strides=(stride, stride), kernel_dilation=(dilation, dilation),
                padding=((padding, padding), (padding, padding)), use_bias=use_bias, dtype=dtype,
                param_dtype=jnp.float32, name=name)


def batch_norm(norm: ModuleDef, train: bool | None, dtype: Any, name: str | None = None):
    """`nn.BatchNorm2d` as a `norm` (`BatchNorm`-like) module (PyTorch's defaults are BatchNorm's);
    `train=None`: the mode is given at call time."""
    return norm(use_running_average=None if train is None else not train, dtype=dtype, name=name)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride, dilation) -> 1x1 (x4) residual block; names as torchvision's Bottleneck."""

    planes: int
    stride: int = 1
    dilation: int = 1
    downsample: bool = False
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        d = self.dtype
        conv = functools.partial(torch_conv, self.conv, dtype=d)
        norm = functools.partial(batch_norm, self.norm, train, d)
        out = nn.relu(norm("bn1")(conv(self.planes, 1, name="conv1")(x)))
        out = conv(self.planes, 3, stride=self.stride, dilation=self.dilation, padding=self.dilation,
                   name="conv2")(out)
        out = nn.relu(norm("bn2")(out))
        out = norm("bn3")(conv(self.planes * 4, 1, name="conv3")(out))
        residual = x
        if self.downsample:
            residual = conv(self.planes * 4, 1, stride=self.stride, name="downsample.0")(x)
            residual = norm("downsample.1")(residual)
        return nn.relu(out + residual)


class ResLayer(nn.Module):
    """`layerN`: `blocks` Bottlenecks named '0', '1', ...; the first one carries stride and downsample."""

    planes: int
    blocks: int
    stride: int = 1
    dilation: int = 1
    in_channels: int = 0  # channels entering the layer; decides whether block 0 needs a downsample
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        needs_ds = self.stride != 1 or self.in_channels != self.planes * 4
        for i in range(self.blocks):
            x = Bottleneck(self.planes, stride=self.stride if i == 0 else 1, dilation=self.dilation,
                           downsample=needs_ds and i == 0, dtype=self.dtype, conv=self.conv, norm=self.norm,
                           name=str(i))(x, train)
        return x


class ResNet(nn.Module):
    """Deep-stem dilated ResNet (output stride 8). `__call__` returns {'layer0': ..., 'layerN': ...}.

    Fields:
      layers: blocks per stage (ResNet-50: (3, 4, 6, 3); ResNet-101: (3, 4, 23, 3)).
      width: planes of layer1 (64); stage i uses width * 2**(i-1) planes and outputs 4x that.
      stem_width: channels of the first two stem convs (64); the third outputs 2 * stem_width.
      last_layer: the deepest stage built and run by `__call__` (0..4). ASGNet needs 3, PFENet 4.
      stem_layout: 'pspnet' or 'sequential' parameter names (module docstring).
      dtype: computation dtype (parameters stay float32).
      conv, norm: the convolution and BatchNorm modules (`nn.Conv`, `batchnorm.BatchNorm`; `models.build`
        passes the `models.cpu` ones).

    Input: NHWC images, already normalised (`fewshot_common.normalize_rgb`).
    """

    layers: Sequence[int] = (3, 4, 6, 3)
    width: int = 64
    stem_width: int = 64
    last_layer: int = 4
    stem_layout: str = "pspnet"
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    def setup(self):
        if self.stem_layout not in _STEM_NAMES:
            raise ValueError(f"stem_layout must be one of {sorted(_STEM_NAMES)}, got {self.stem_layout!r}")
        if not 0 <= self.last_layer <= 4:
            raise ValueError(f"last_layer must be in 0..4, got {self.last_layer}")
        if len(self.layers) != 4:
            raise ValueError(f"layers must list 4 block counts, got {self.layers}")
        d = self.dtype
        names = _STEM_NAMES[self.stem_layout]
        sw = self.stem_width
        # Dotted names ('layer0.0') are fine for Flax and make the path equal the torch key prefix.
        for conv_name, bn_name, out in zip(names[0::2], names[1::2], (sw, sw, 2 * sw)):
            stride = 2 if conv_name == names[0] else 1
            setattr(self, conv_name, torch_conv(self.conv, out, 3, stride=stride, padding=1, dtype=d))
            setattr(self, bn_name, batch_norm(self.norm, None, d))  # mode given at call time
        in_ch = 2 * sw
        strides = (1, 2, 1, 1)  # layer3/4: stride 1 and dilation 2/4 instead of stride 2 (output stride 8)
        dilations = (1, 1, 2, 4)
        for i in range(self.last_layer):
            planes = self.width * 2 ** i
            setattr(self, f"layer{i + 1}", ResLayer(planes, self.layers[i], stride=strides[i],
                                                    dilation=dilations[i], in_channels=in_ch, dtype=d,
                                                    conv=self.conv, norm=self.norm))
            in_ch = planes * 4

    def stem(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        names = _STEM_NAMES[self.stem_layout]
        for conv_name, bn_name in zip(names[0::2], names[1::2]):
            x = getattr(self, conv_name)(x)
            x = nn.relu(getattr(self, bn_name)(x, use_running_average=not train))
        # PyTorch pads max-pool inputs with -inf, as lax.reduce_window does here.
        return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))

    def stage(self, index: int, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        """Run stage `index` (0 = stem, 1..4 = layerN) on its input."""
        if index == 0:
            return self.stem(x, train)
        if not 1 <= index <= self.last_layer:
            raise ValueError(f"stage index must be in 0..{self.last_layer} (last_layer), got {index}")
        return getattr(self, f"layer{index}")(x, train)

    def __call__(self, x: jnp.ndarray, train: bool = False, last_layer: int | None = None) -> dict:
        """Features of stages 0..last_layer (default: the field), keyed 'layer0'..'layerN'."""
        last = self.last_layer if last_layer is None else last_layer
        feats = {}
        for i in range(last + 1):
            x = self.stage(i, x, train)
            feats[f"layer{i}"] = x
        return feats


def resnet50_v2(**overrides) -> ResNet:
    """The PSPNet `resnet50_v2` trunk (deep stem, layers (3, 4, 6, 3), output stride 8)."""
    return ResNet(**overrides)


def pspnet_to_sequential_keys(state_dict: Mapping[str, Any], drop_fc: bool = True) -> dict[str, Any]:
    """Rename `resnet50_v2.pth` keys (conv1, bn1, ...) to the few-shot models' `layer0.N` keys."""
    rename = dict(zip(_STEM_NAMES["pspnet"], _STEM_NAMES["sequential"]))
    out = {}
    for key, value in state_dict.items():
        head, _, rest = key.partition(".")
        if drop_fc and head == "fc":
            continue
        out[f"{rename[head]}.{rest}" if head in rename else key] = value
    return out


def trunk_only(variables: Mapping[str, Mapping]) -> dict:
    """The trunk's part ('layer0..4' entries) of a few-shot model's variables, e.g. as a template for
    `convert_state_dict(trunk_only(template), pspnet_to_sequential_keys(resnet50_v2_sd))`, which
    initialises ASGNet/PFENet/SCL's trunk from PSPNet's ImageNet checkpoint (merge the result back)."""
    return {col: {k: v for k, v in tree.items() if k.startswith("layer")} for col, tree in variables.items()}
