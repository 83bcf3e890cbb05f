"""Pieces shared by the few-shot segmentation modules (ASGNet, PFENet, SCL-PFENet), NHWC.

* `normalize_rgb`: the input normalisation all three expect (upstream's `Normalize` transform).
* `masked_average_pool`: upstream's `Weighted_GAP` (masked average pooling, +0.0005 on the area).
* `FEM`: PFENet's Feature Enrichment Module with its inter-scale merge and auxiliary classifiers; ASGNet
  uses it as its context module. Its submodule names are the PyTorch ones (`beta_conv.0.2`, ...), and it
  is meant to be `nn.share_scope`-d into the model so that those names sit at the top of the tree.
* `trunk_train`: the mode of the ResNet trunk given the module's `train` and its `frozen_trunk` field.
* input validation with errors that name the argument.

Geometry (cosine similarities, clustering distances, priors) is computed in `geometry_dtype(dtype)`, at
least float32, even when the convolutions run in bfloat16: bfloat16 distances/argmaxes are not meaningful.
(float64, under `jax.enable_x64`, is kept: the tests use it to pin the semantics free of rounding.)
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from fsg_jax.models.layers import adaptive_avg_pool, resize_bilinear
from fsg_jax.models.resnet import ModuleDef, torch_conv

# hszhao/semseg (and PFENet/ASGNet/SCL/FSG-Net) normalise RGB in 0..255 with ImageNet statistics x 255.
IMAGENET_MEAN_255 = np.array([0.485, 0.456, 0.406], np.float32) * 255.0
IMAGENET_STD_255 = np.array([0.229, 0.224, 0.225], np.float32) * 255.0
COSINE_EPS = 1e-7
GAP_EPS = 5e-4


def geometry_dtype(dtype) -> jnp.dtype:
    """float32 for bfloat16/float16/float32, float64 for float64."""
    return jnp.promote_types(dtype, jnp.float32)


def normalize_rgb(rgb_0_255: jnp.ndarray) -> jnp.ndarray:
    """RGB (not BGR) in 0..255, any leading shape (..., 3) -> (x - mean*255) / (std*255), float32."""
    x = jnp.asarray(rgb_0_255, jnp.float32)
    return (x - IMAGENET_MEAN_255) / IMAGENET_STD_255


def trunk_train(train: bool, frozen_trunk: bool) -> bool:
    """The `train` flag of the ResNet trunk: False (BatchNorm on running averages) when the trunk is frozen.

    A frozen trunk inside a module that trains (the fss fine-tune) must normalise as at inference; the
    head keeps `train` (dropout, SGC iterations). Upstream leaves its frozen trunk in train mode, so its
    BatchNorm uses batch statistics during the fine-tune; we do not copy that (STYLE.md, "frozen means frozen").
    """
    return bool(train) and not frozen_trunk


def feature_size(size: int) -> int:
    """Side of the output-stride-8 feature map for an input side `size` ((size - 1) % 8 == 0 required)."""
    return (size - 1) // 8 + 1


def check_episode(query: jnp.ndarray | None, supports: jnp.ndarray | None, support_masks: jnp.ndarray | None,
                  seeds: jnp.ndarray | None = None, max_sp: int | None = None) -> None:
    """Static shape checks of one batch of episodes, naming the offending argument."""
    if query is not None:
        if query.ndim != 4 or query.shape[-1] != 3:
            raise ValueError(f"query must be (B, H, W, 3) normalised RGB, got shape {query.shape}")
        _check_side(query.shape[1:3], "query")
    if supports is not None:
        if supports.ndim != 5 or supports.shape[-1] != 3:
            raise ValueError(f"supports must be (B, K, H, W, 3) normalised RGB, got shape {supports.shape}")
        _check_side(supports.shape[2:4], "supports")
        if support_masks is None or tuple(support_masks.shape) != tuple(supports.shape[:4]):
            got = None if support_masks is None else support_masks.shape
            raise ValueError(f"support_masks must be (B, K, H, W) = {supports.shape[:4]} (1 = target, "
                             f"255 = ignore), got {got}")
        if seeds is not None:
            want = tuple(supports.shape[:2]) + (max_sp, 2)
            if tuple(seeds.shape) != want:
                raise ValueError(f"seeds must be (B, K, max_sp, 2) = {want} int (row, col) on the feature grid, "
                                 f"got {seeds.shape}")
            if not jnp.issubdtype(seeds.dtype, jnp.integer):
                raise ValueError(f"seeds must be an integer array, got dtype {seeds.dtype}")


def _check_side(hw: Sequence[int], what: str) -> None:
    if any((s - 1) % 8 for s in hw):
        raise ValueError(f"{what} height and width must satisfy (size - 1) % 8 == 0 (e.g. 473, 721), got {tuple(hw)}")


def support_mask_on_grid(support_masks: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """(N, H, W) labels -> (N, h, w) float mask: `(s_y == 1)` then bilinear, align_corners=True (upstream).

    With (H - 1) % 8 == 0 this is exactly `mask[::8, ::8]`, so the result is binary.
    """
    m = (support_masks == 1).astype(jnp.float32)[..., None]
    return resize_bilinear(m, size, align_corners=True)[..., 0]


def masked_average_pool(feat: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """`Weighted_GAP`: (N, h, w, C), (N, h, w) -> (N, C) = sum(f * m) / (sum(m) + 0.0005)."""
    feat = feat.astype(geometry_dtype(feat.dtype))
    num = jnp.einsum("nhwc,nhw->nc", feat, mask, precision="highest")
    return num / (jnp.sum(mask, axis=(1, 2))[:, None] + GAP_EPS)


def unit(x: jnp.ndarray, axis: int = -1) -> jnp.ndarray:
    """x / max(|x|, 1e-7): the normalisation `F.cosine_similarity(..., eps=1e-7)` applies to each input."""
    n = jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=True))
    return x / jnp.maximum(n, COSINE_EPS)


def pyramid_bins(size: int, ppm_scales: Sequence[float]) -> list[int]:
    """Upstream's bin rule: a scale <= 1.0 is a fraction of the feature *height* (int()), else a bin count."""
    bins = [int(size * s) if s <= 1.0 else int(s) for s in ppm_scales]
    if min(bins) < 1:
        raise ValueError(f"ppm_scales {tuple(ppm_scales)} give an empty bin at feature size {size}: use a larger "
                         f"input (feature side = (H - 1) // 8 + 1) or absolute bins > 1")
    return bins


class FEM(nn.Module):
    """PFENet's Feature Enrichment Module (FPN-like, fine to coarse), as ASGNet/PFENet/SCL use it.

    For each bin b (square, upstream's rule `pyramid_bins`):
      m = ReLU(merge[idx](cat[AdaptiveAvgPool_b(feat), vectors tiled to b x b, bilinear_ac(maps, b)]))
      idx > 0: m = ReLU(alpha_conv[idx-1](cat[m, bilinear_ac(prev, b)])) + m
      m = beta_conv[idx](m) + m;  aux[idx] = inner_cls[idx](m);  prev = bilinear_ac(m, (h, w))
    then res1 (1x1 on the concatenated scales), res2 (residual), cls. `merge` is the name of the merge
    ModuleList: 'corr_conv' (ASGNet), 'init_merge' (PFENet, SCL query), 'supp_init_merge' (SCL support).
    `alpha_inputs` replaces the per-scale features fed to the alpha merge (SCL's second support pass reuses
    those of the first). Returns (logits (B, h, w, classes), aux list at bin sizes, per-scale list at h x w).
    `conv` is the convolution module (`nn.Conv`; the model passes its own).
    """

    reduce_dim: int = 256
    num_classes: int = 2
    ppm_scales: Sequence[float] = (1.0, 0.5, 0.25, 0.125)
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv

    def _conv(self, features: int, kernel: int, name: str, use_bias: bool = False) -> nn.Module:
        return torch_conv(self.conv, features, kernel, padding=kernel // 2, use_bias=use_bias, dtype=self.dtype,
                          name=name)

    def _classifier(self, x: jnp.ndarray, prefix: str, train: bool) -> jnp.ndarray:
        x = nn.relu(self._conv(self.reduce_dim, 3, f"{prefix}.0")(x))
        x = nn.Dropout(0.1, broadcast_dims=(1, 2), deterministic=not train)(x)
        return self._conv(self.num_classes, 1, f"{prefix}.3", use_bias=True)(x)

    def _double_conv(self, x: jnp.ndarray, prefix: str) -> jnp.ndarray:
        x = nn.relu(self._conv(self.reduce_dim, 3, f"{prefix}.0")(x))
        return nn.relu(self._conv(self.reduce_dim, 3, f"{prefix}.2")(x))

    @nn.compact
    def __call__(self, feat: jnp.ndarray, vectors: Sequence[jnp.ndarray] = (), maps: Sequence[jnp.ndarray] = (),
                 *, merge: str, train: bool = False, alpha_inputs: Sequence[jnp.ndarray] | None = None):
        b, h, w, _ = feat.shape
        dt = self.dtype
        pyramid, aux = [], []
        for idx, bin_ in enumerate(pyramid_bins(h, self.ppm_scales)):
            parts = [adaptive_avg_pool(feat.astype(dt), (bin_, bin_))]
            parts += [jnp.broadcast_to(v.astype(dt)[:, None, None, :], (b, bin_, bin_, v.shape[-1])) for v in vectors]
            parts += [resize_bilinear(m.astype(dt), (bin_, bin_), align_corners=True) for m in maps]
            m = nn.relu(self._conv(self.reduce_dim, 1, f"{merge}.{idx}.0")(jnp.concatenate(parts, -1)))
            if idx >= 1:
                prev = (alpha_inputs if alpha_inputs is not None else pyramid)[idx - 1]
                prev = resize_bilinear(prev, (bin_, bin_), align_corners=True)
                m = nn.relu(self._conv(self.reduce_dim, 1, f"alpha_conv.{idx - 1}.0")(jnp.concatenate([m, prev], -1))) + m
            m = self._double_conv(m, f"beta_conv.{idx}") + m
            aux.append(self._classifier(m, f"inner_cls.{idx}", train))
            pyramid.append(resize_bilinear(m, (h, w), align_corners=True))
        x = nn.relu(self._conv(self.reduce_dim, 1, "res1.0")(jnp.concatenate(pyramid, -1)))
        x = self._double_conv(x, "res2") + x
        return self._classifier(x, "cls", train), aux, pyramid


def upsample_logits(logits: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """Logits to the query size (align_corners=True, zoom 8: h = (H - 1) / 8 * 8 + 1 = H), float32."""
    return resize_bilinear(logits.astype(geometry_dtype(logits.dtype)), size, align_corners=True)


def down_project(module: nn.Module, dropout: nn.Module, l2: jnp.ndarray, l3: jnp.ndarray, *, relu: bool,
                 train: bool) -> jnp.ndarray:
    """cat([layer3, layer2]) (layer3 first, as upstream) -> 1x1 conv [-> ReLU] -> Dropout2d(0.5)."""
    x = module(jnp.concatenate([l3, l2], -1))
    if relu:
        x = nn.relu(x)
    return dropout(x, deterministic=not train)
