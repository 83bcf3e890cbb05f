"""FSG-Net's four grasping modules and their composition (upstream `model/backbone_pos_angle_width.py`).

All modules are NHWC Flax Linen modules called as ``module.apply(variables, *inputs, train=False)``; their
parameter names are the upstream PyTorch keys (``inc.double_conv.0.weight`` ...), so the released
state_dicts load with `fsg_jax.models.torch_import.convert`.

Depth input: every module takes the *normalised* depth of `normalize_depth` as (B, H, W, 1) (a
(B, H, W) array is accepted too). Upstream's `NormalizeGrasp` computes ``depth_mm / 256``; the
``clip(depth_m - mean, -1, 1)`` line there is commented out (that normalisation is GG-CNN's, see
`fsg_jax.models.ggcnn.normalize_depth_ggcnn`).

Resizes are PyTorch's ``F.interpolate(mode='bilinear', align_corners=False)`` without antialiasing
(`resize_bilinear`), the Up-block upsampling is align_corners=True; both as upstream.

Each head's `conv` / `norm` fields are its UNet's convolution and BatchNorm modules (`nn.Conv`,
`batchnorm.BatchNorm`; `models.build` passes the `models.cpu` ones).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fsg_jax.models.batchnorm import BatchNorm
from fsg_jax.models.layers import resize_bilinear
from fsg_jax.models.unet import ModuleDef, unet3, unet5

DEPTH_SCALE_MM = 256.0  # upstream util/transform_graspnet.py NormalizeGrasp: depth = depth / 256


def normalize_depth(depth_mm: jnp.ndarray) -> jnp.ndarray:
    """The FSG-Net heads' depth normalisation: depth in millimetres / 256 (upstream `NormalizeGrasp`).

    Works on numpy or JAX arrays of any shape; zeros (missing depth) stay zeros.
    """
    return depth_mm / DEPTH_SCALE_MM


def _depth_nhwc(depth: jnp.ndarray, what: str) -> jnp.ndarray:
    if depth.ndim == 3:
        depth = depth[..., None]
    if depth.ndim != 4 or depth.shape[-1] < 1:
        raise ValueError(f"{what}: depth must be (B, H, W) or (B, H, W, C), got shape {depth.shape}")
    return depth


def _check_channels(x: jnp.ndarray, expected: int, what: str) -> None:
    if x.shape[-1] != expected:
        raise ValueError(f"{what}: expected {expected} input channels (in_channels), got shape {x.shape}")


def _size(size) -> tuple[int, int] | None:
    if size is None:
        return None
    if isinstance(size, int):
        return (size, size)
    return (int(size[0]), int(size[1]))


class Backbone(nn.Module):
    """Depth -> 2 "graspable" logits (ch0 = no grasp, ch1 = graspable pixel of any object).

    Input: normalised depth (B, H, W, 1); its first `in_channels` channels are used (upstream: channel 0).
    Resized to `internal_size` (512) for a UNet 8-16-32-64-64, logits resized back to (H, W).
    Output: (B, H, W, num_classes) raw logits. 270,762 parameters at the defaults.
    """

    filters: tuple[int, ...] = (8, 16, 32, 64, 128)
    num_classes: int = 2
    in_channels: int = 1
    internal_size: Any = 512
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, depth: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        depth = _depth_nhwc(depth, "Backbone")
        if depth.shape[-1] < self.in_channels:
            raise ValueError(f"Backbone: needs {self.in_channels} depth channels (in_channels), got {depth.shape}")
        x = depth[..., : self.in_channels].astype(self.dtype)
        out_size = x.shape[1:3]
        internal = _size(self.internal_size) or out_size
        x = resize_bilinear(x, internal, align_corners=False)
        logits = unet5(x, self.filters, self.num_classes, self.dtype, train, self.conv, self.norm)
        return resize_bilinear(logits, out_size, align_corners=False)


class _DepthLogitsHead(nn.Module):
    """Angle / Width: [depth, backbone ch0, backbone ch1] -> UNet -> per-pixel bin logits at (H, W).

    Upstream runs the UNet on the 3-channel input at the query size (721; the 512x512 copies it builds are
    never used) and resizes the logits to 721, a no-op. `internal_size=None` reproduces that; an int runs
    the UNet at that size instead (a cheaper variant, resized back with align_corners=False).
    """

    filters: tuple[int, ...] = (32, 64, 128, 256, 512)
    num_classes: int = 18
    in_channels: int = 3
    internal_size: Any = None
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, depth: jnp.ndarray, backbone_logits: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        depth = _depth_nhwc(depth, type(self).__name__)[..., :1]
        x = jnp.concatenate([depth.astype(self.dtype), backbone_logits.astype(self.dtype)], axis=-1)
        _check_channels(x, self.in_channels, type(self).__name__)
        out_size = x.shape[1:3]
        internal = _size(self.internal_size)
        if internal is not None:
            x = resize_bilinear(x, internal, align_corners=False)
        logits = unet5(x, self.filters, self.num_classes, self.dtype, train, self.conv, self.norm)
        return resize_bilinear(logits, out_size, align_corners=False)


class Angle(_DepthLogitsHead):
    """Angle module: normalised depth (B,H,W,1) + backbone logits (B,H,W,2) -> (B,H,W,18) angle-bin logits.

    UNet 32-64-128-256-256 (upstream filters_size [32, 64, 128, 256, 512]); 4,318,962 parameters.
    Bin b covers [-pi/2 + b*pi/18, -pi/2 + (b+1)*pi/18).
    """


class Width(_DepthLogitsHead):
    """Width module: same inputs as `Angle` -> (B,H,W,num_classes) width-bin logits.

    UNet 16-32-64-128-128 (upstream active filters_size [16, 32, 64, 128, 256]). `num_classes` = 15 bins of
    10 mm by default; the released upstream head has 16 (1,081,184 parameters; 15 bins give 1,081,167).
    Upstream's commented-out 32..512 variant is ``filters=(32, 64, 128, 256, 512)`` (4,318,896 at 16).
    `unit` is what the bins measure (`fsg_jax.data.bins.WIDTH_UNITS`): 'mm' (ours, paper §IV-C) or 'px'
    (upstream's released heads, 10 px bins; `fsg-jax import-weights` sets it); the decoders read it.
    """

    filters: tuple[int, ...] = (16, 32, 64, 128, 256)
    num_classes: int = 15
    unit: str = "mm"


class Quality(nn.Module):
    """Quality module: backbone logits + few-shot logits -> Q (regression, linear).

    Inputs: backbone logits (B,H,W,2) and few-shot logits (B,H,W,2) (ch0 background, ch1 target), raw
    logits, no softmax. Builds [backbone ch1, backbone ch0, fss ch1, fss ch0] at `internal_size` (512), runs
    a 3-level UNet 8-10-6 and resizes the single output back to (H, W). Output (B,H,W,1); 6,153 parameters.
    """

    filters: tuple[int, ...] = (8, 10, 12)
    num_classes: int = 1
    in_channels: int = 4
    internal_size: Any = 512
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm

    @nn.compact
    def __call__(self, backbone_logits: jnp.ndarray, fss_logits: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        for what, t in (("backbone_logits", backbone_logits), ("fss_logits", fss_logits)):
            if t.ndim != 4 or t.shape[-1] != 2:
                raise ValueError(f"Quality: {what} must be (B, H, W, 2) logits, got shape {t.shape}")
        b, f = backbone_logits.astype(self.dtype), fss_logits.astype(self.dtype)
        x = jnp.concatenate([b[..., 1:2], b[..., 0:1], f[..., 1:2], f[..., 0:1]], axis=-1)
        _check_channels(x, self.in_channels, "Quality")
        out_size = x.shape[1:3]
        internal = _size(self.internal_size) or out_size
        x = resize_bilinear(x, internal, align_corners=False)
        q = unet3(x, self.filters, self.num_classes, self.dtype, train, self.conv, self.norm)
        return resize_bilinear(q, out_size, align_corners=False)


def _trains(train, name: str) -> bool:
    return bool(train) if isinstance(train, bool) else name in train


class FSGNet(nn.Module):
    """The full FSG-Net: variables ``{'params': {'fss', 'backbone', 'angle', 'width', 'quality'}, 'batch_stats':
    {...}}`` (Flax's layout, the one the trainer, the checkpoints and the evaluation use).

    `fss` is any few-shot module with the agreed interface (ASGNet, PFENet, SCLPFENet, `PrototypeFSS`):
    ``__call__(query, supports, support_masks, seeds, train)``, ``encode_support(supports, support_masks,
    seeds, train) -> support_code`` and ``decode(query, support_code, train) -> (B,H,W,2)`` logits.

    Inputs of `__call__`:
      query_rgb (B,H,W,3) ImageNet-normalised RGB (what the few-shot module expects),
      query_depth (B,H,W[,1]) `normalize_depth` output,
      supports (B,K,H,W,3), support_masks (B,K,H,W) in {0,1}, seeds (B,K,5,2) int32.
    Output: dict of raw maps at (H, W): 'quality' (B,H,W,1), 'angle' (B,H,W,18), 'width' (B,H,W,nw),
    'backbone' (B,H,W,2) and 'fss' (B,H,W,2) logits.

    As upstream's POS_HEAD, the Quality module sees the backbone and few-shot outputs through
    `stop_gradient`; Angle and Width see the backbone output without it (upstream E2E), so freezing is
    decided by the trainer's parameter partition.

    A part left None is not run: a training stage builds the FSGNet of its modules (e.g. backbone + angle)
    and calls `heads`, the one place the heads are wired.
    """

    fss: nn.Module | None = None
    backbone: nn.Module | None = None
    angle: nn.Module | None = None
    width: nn.Module | None = None
    quality: nn.Module | None = None

    def heads(self, query_depth: jnp.ndarray, fss_logits: jnp.ndarray | None = None, train=False) -> dict:
        """Backbone logits, then Angle / Width on [depth, backbone] and Quality on the backbone and few-shot
        logits (through `stop_gradient`; needs `fss_logits`), each for the parts this FSGNet has.

        `train`: one flag for every part, or the names of the parts that run in training mode (the others
        use their BatchNorm running averages).
        """
        depth = _depth_nhwc(query_depth, "FSGNet")[..., :1]
        back = self.backbone(depth, train=_trains(train, "backbone"))
        out = {"backbone": back}
        if self.quality is not None and fss_logits is not None:
            out["quality"] = self.quality(jax.lax.stop_gradient(back), jax.lax.stop_gradient(fss_logits),
                                          train=_trains(train, "quality"))
        for name in ("angle", "width"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)(depth, back, train=_trains(train, name))
        if fss_logits is not None:
            out["fss"] = fss_logits
        return out

    def __call__(self, query_rgb, query_depth, supports, support_masks, seeds, train: bool = False) -> dict:
        fss_logits = self.fss(query_rgb, supports, support_masks, seeds, train=train)
        return self.heads(query_depth, fss_logits, train)

    def encode_support(self, supports, support_masks, seeds, train: bool = False):
        """The few-shot module's support code (features / prototypes), computed once per target."""
        return self.fss.encode_support(supports, support_masks, seeds, train=train)

    def predict_with_support(self, query_rgb, query_depth, support_code, train: bool = False) -> dict:
        """Same output as `__call__`, reusing a support code from `encode_support`."""
        fss_logits = self.fss.decode(query_rgb, support_code, train=train)
        return self.heads(query_depth, fss_logits, train)
