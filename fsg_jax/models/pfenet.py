"""PFENet (Tian et al., TPAMI 2020; dvlab-research/PFENet), NHWC, same interface as `ASGNet`.

Data flow:

  query:   trunk layer0..4; Fq = Dropout2d(ReLU(down_query(cat(layer3, layer2))))
  support: trunk layer0..3; M = mask on the feature grid; S4 = layer4(layer3 * M) * M (masked twice, as
           upstream); Fs = Dropout2d(ReLU(down_supp(cat(layer3, layer2)))); prototype = MAP(Fs, M)
  prior:   per shot, max over support pixels of cos(S4_s, Q4_q) (eps 1e-7 on the norm product), min-max
           normalised per image; averaged over shots. Prototypes are averaged over shots too.
  FEM:     merge input cat[AvgPool_b(Fq), prototype tiled, bilinear_ac(prior, b)] (`init_merge`), then as ASGNet.

The `seeds` argument of the common few-shot interface is accepted and ignored (PFENet has no seeds), so
the three models are interchangeable: `model.apply(v, query, supports, support_masks, seeds)`.
Gradients flow into `down_supp` through the prototype (upstream only runs the trunk under no_grad;
freezing the trunk is the trainer's job); none flows through the prior (`shot_priors`), so layer4 gets
no gradient at all (a trainable trunk still updates its BatchNorm running averages).
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from fsg_jax.models.fewshot_common import (COSINE_EPS, FEM, check_episode, down_project, geometry_dtype, masked_average_pool,
                                           support_mask_on_grid, trunk_train, upsample_logits)
from fsg_jax.models.batchnorm import BatchNorm
from fsg_jax.models.resnet import ModuleDef, ResNet, torch_conv


def prior_mask(query_l4: jnp.ndarray, support_l4: jnp.ndarray) -> jnp.ndarray:
    """Training-free prior of one shot: (B, h, w, C) query layer4, (B, h, w, C) masked support layer4
    -> (B, h, w, 1) in [0, 1]: max_s <s, q> / (|s| |q| + 1e-7), then (p - min) / (max - min + 1e-7)."""
    b, h, w, c = query_l4.shape
    gd = geometry_dtype(query_l4.dtype)
    q = query_l4.reshape(b, h * w, c).astype(gd)
    s = support_l4.reshape(b, -1, c).astype(gd)
    qn = jnp.sqrt(jnp.sum(q * q, -1))
    sn = jnp.sqrt(jnp.sum(s * s, -1))
    sim = jnp.einsum("bsc,bqc->bsq", s, q, precision="highest") / (sn[:, :, None] * qn[:, None, :] + COSINE_EPS)
    sim = jnp.max(sim, axis=1)  # (B, Nq)
    lo = jnp.min(sim, axis=1, keepdims=True)
    hi = jnp.max(sim, axis=1, keepdims=True)
    return ((sim - lo) / (hi - lo + COSINE_EPS)).reshape(b, h, w, 1)


def shot_priors(query_l4: jnp.ndarray, support_l4: jnp.ndarray) -> jnp.ndarray:
    """Priors of every shot: (B, h, w, C), (B, K, h, w, C) -> (B, K, h, w, 1) (one (hw x hw) matrix at a time).

    No gradient flows through the prior: upstream computes layer4 and the prior under `torch.no_grad()`
    ("training-free"), and with a trainable trunk (the quick configs) the norms of the masked-out
    (all-zero) support features would make every gradient NaN (d sqrt(x) / dx at 0)."""
    query_l4, support_l4 = jax.lax.stop_gradient(query_l4), jax.lax.stop_gradient(support_l4)
    return jnp.stack([prior_mask(query_l4, support_l4[:, k]) for k in range(support_l4.shape[1])], 1)


class PFENet(nn.Module):
    """PFENet with the deep-stem ResNet trunk; parameter names = upstream `PFENet` state_dict keys.

    Fields as `ASGNet` (minus the clustering ones; `frozen_trunk` included). Inputs: normalised RGB (`fewshot_common.normalize_rgb`),
    sides with (size - 1) % 8 == 0, support labels (1 = target, 255 = ignore).

      __call__(query (B,H,W,3), supports (B,K,H,W,3), support_masks (B,K,H,W), seeds=None, train=False,
               return_aux=False) -> logits (B, H, W, num_classes) float32
               (return_aux: (logits, {'query_aux': [per-scale logits at H x W]}))
      encode_support(supports, support_masks, seeds=None, train=False)
               -> {'prototype': (B, reduce_dim) mean over shots,
                   'support_layer4': (B, K, h, w, 4 * 8 * width) masked layer4 features for the prior}
      decode(query, support_code, train=False, return_aux=False)
    """

    layers: Sequence[int] = (3, 4, 6, 3)
    width: int = 64
    stem_width: int = 64
    reduce_dim: int = 256
    num_classes: int = 2
    ppm_scales: Sequence[float] = (1.0, 0.5, 0.25, 0.125)
    feat_dropout_rate: float = 0.5  # Dropout2d after the 1x1 reductions (upstream 0.5; see ASGNet's field)
    frozen_trunk: bool = False  # trunk (layer0..4) on BatchNorm running averages even when train=True
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv  # the convolution and BatchNorm modules (see `resnet.ResNet`)
    norm: ModuleDef = BatchNorm

    def setup(self):
        self.trunk = ResNet(self.layers, self.width, self.stem_width, last_layer=4, stem_layout="sequential",
                            dtype=self.dtype, conv=self.conv, norm=self.norm)
        nn.share_scope(self, self.trunk)
        setattr(self, "down_query.0", torch_conv(self.conv, self.reduce_dim, 1, dtype=self.dtype))
        setattr(self, "down_supp.0", torch_conv(self.conv, self.reduce_dim, 1, dtype=self.dtype))
        self.feat_dropout = nn.Dropout(self.feat_dropout_rate, broadcast_dims=(1, 2))
        self.fem = FEM(self.reduce_dim, self.num_classes, self.ppm_scales, self.dtype, self.conv)
        nn.share_scope(self, self.fem)

    def _query_features(self, query, train):
        feats = self.trunk(query, trunk_train(train, self.frozen_trunk), last_layer=4)
        fq = down_project(getattr(self, "down_query.0"), self.feat_dropout, feats["layer2"], feats["layer3"],
                          relu=True, train=train)
        return fq, feats["layer4"]

    def _support_features(self, supports, support_masks, train):
        """(B, K, H, W, 3) -> Fs (B*K, h, w, C), masked layer4 (B*K, h, w, C4), grid mask (B*K, h, w)."""
        b, k, h, w, _ = supports.shape
        t = trunk_train(train, self.frozen_trunk)
        feats = self.trunk(supports.reshape(b * k, h, w, 3), t, last_layer=3)
        mask = support_mask_on_grid(support_masks.reshape(b * k, h, w), feats["layer3"].shape[1:3])
        m = mask[..., None].astype(feats["layer3"].dtype)
        l4 = self.trunk.stage(4, feats["layer3"] * m, t) * m
        fs = down_project(getattr(self, "down_supp.0"), self.feat_dropout, feats["layer2"], feats["layer3"],
                          relu=True, train=train)
        return fs, l4, mask

    def encode_support(self, supports, support_masks, seeds=None, train: bool = False) -> dict:
        del seeds  # PFENet places no seeds; accepted for a common interface
        check_episode(None, supports, support_masks)
        b, k = supports.shape[:2]
        fs, l4, mask = self._support_features(supports, support_masks, train)
        proto = masked_average_pool(fs, mask).reshape(b, k, -1).mean(1)
        return {"prototype": proto, "support_layer4": l4.reshape((b, k) + l4.shape[1:])}

    def decode(self, query, support_code: dict, train: bool = False, return_aux: bool = False):
        check_episode(query, None, None)
        fq, q4 = self._query_features(query, train)
        prior = shot_priors(q4, support_code["support_layer4"]).mean(1)
        logits, aux, _ = self.fem(fq, vectors=[support_code["prototype"]], maps=[prior], merge="init_merge",
                                  train=train)
        size = query.shape[1:3]
        logits = upsample_logits(logits, size)
        if not return_aux:
            return logits
        return logits, {"query_aux": [upsample_logits(a, size) for a in aux]}

    def __call__(self, query, supports, support_masks, seeds=None, train: bool = False, return_aux: bool = False):
        check_episode(query, supports, support_masks)
        return self.decode(query, self.encode_support(supports, support_masks, None, train), train, return_aux)
