"""`PrototypeFSS`: a small few-shot segmentation module with the agreed few-shot interface.

Not an upstream model: a masked-average-prototype + cosine-similarity network (PANet-style, tiny) that
lets FSGNet, the Predictor, tests and CPU quick configs run end to end without the ResNet-50 few-shot
modules. It has the same interface as ASGNet / PFENet / SCLPFENet:

  __call__(query (B,H,W,3), supports (B,K,H,W,3), support_masks (B,K,H,W), seeds (B,K,5,2), train) -> (B,H,W,2)
  encode_support(supports, support_masks, seeds, train) -> {'prototype': (B, C)}
  decode(query, support_code, train) -> (B,H,W,2) logits (ch0 background, ch1 target)

Inputs are ImageNet-normalised RGB; `seeds` are accepted and ignored (no superpixel clustering).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from fsg_jax.models.layers import resize_bilinear

MAP_EPS = 5e-4  # ASGNet's Weighted_GAP denominator epsilon


def masked_average(feats: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """(N,h,w,C) features, (N,h,w,1) weights -> (N,C) masked average (`Weighted_GAP`)."""
    return (feats * mask).sum(axis=(1, 2)) / (mask.sum(axis=(1, 2)) + MAP_EPS)


def cosine_similarity(feats: jnp.ndarray, proto: jnp.ndarray, eps: float = 1e-7) -> jnp.ndarray:
    """(B,h,w,C) features vs (B,C) prototypes -> (B,h,w,1) cosine similarity."""
    num = jnp.einsum("bhwc,bc->bhw", feats, proto)
    den = jnp.linalg.norm(feats, axis=-1) * jnp.linalg.norm(proto, axis=-1)[:, None, None]
    return (num / jnp.maximum(den, eps))[..., None]


class PrototypeFSS(nn.Module):
    """Tiny few-shot segmenter: 2 convs (stride 2 then 1) -> prototype -> [feat, cos] -> 1x1 conv -> 2 logits."""

    filters: int = 16
    num_classes: int = 2
    frozen_trunk: bool = False  # the few-shot modules' common field; no-op here (no BatchNorm, no dropout)
    dtype: Any = jnp.float32

    def setup(self):
        c = self.filters
        self.stem0 = nn.Conv(c, (3, 3), strides=2, padding=1, dtype=self.dtype, name="layer0.0")
        self.stem1 = nn.Conv(c, (3, 3), padding=1, dtype=self.dtype, name="layer0.2")
        self.cls = nn.Conv(self.num_classes, (1, 1), dtype=self.dtype, name="cls")

    def features(self, images: jnp.ndarray) -> jnp.ndarray:
        return nn.relu(self.stem1(nn.relu(self.stem0(images.astype(self.dtype)))))

    def encode_support(self, supports, support_masks, seeds=None, train: bool = False) -> dict:
        b, k, h, w, _ = supports.shape
        feats = self.features(supports.reshape(b * k, h, w, -1))
        mask = (support_masks.reshape(b * k, h, w, 1) == 1).astype(feats.dtype)
        mask = resize_bilinear(mask, feats.shape[1:3], align_corners=True)
        proto = masked_average(feats, mask).reshape(b, k, -1).mean(axis=1)
        return {"prototype": proto}

    def decode(self, query, support_code, train: bool = False) -> jnp.ndarray:
        feats = self.features(query)
        proto = support_code["prototype"].astype(feats.dtype)
        x = jnp.concatenate([feats, cosine_similarity(feats, proto)], axis=-1)
        logits = self.cls(x)
        return resize_bilinear(logits, query.shape[1:3], align_corners=True)

    def __call__(self, query, supports, support_masks, seeds=None, train: bool = False) -> jnp.ndarray:
        return self.decode(query, self.encode_support(supports, support_masks, seeds, train), train)
