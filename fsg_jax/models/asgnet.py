"""ASGNet (Li et al., CVPR 2021; Reagan1311/ASGNet) as FSG-Net uses it, with static shapes. NHWC.

Data flow:

  image -> deep-stem dilated ResNet layer0..3 -> cat(layer3, layer2) -> down_conv (1x1, no bias, **no ReLU**)
        -> Dropout2d(0.5)                                    (one shared down_conv for query and supports)
  support: superpixel-guided clustering (SGC) -> up to `max_sp` prototypes per shot        [stop_gradient]
  query:   guided prototype allocation (GPA) -> guide = [Fq ; best prototype], prob = sum of cosines
        -> FEM (bins 1, 1/2, 1/4, 1/8 of the feature height) -> cls -> bilinear (align_corners) to H x W

Static shapes: each shot owns `max_sp` prototype slots and a validity mask. A shot whose seed count is
<= 1 uses masked average pooling (MAP) in slot 0. Invalid slots are -inf in the GPA argmax and 0 in the
probability-map sum. All shots' slots are concatenated, so any K works (K = 5 in FSG-Net).

Seeds come from the host (`fsg_jax.data.seeds.place_seed_points`): (B, K, max_sp, 2) int (row, col) on the
feature grid, zero padded. **Seed count quirk, mirrored for weight parity**: like upstream, a shot has
`num_sp = max(#nonzero(rows), #nonzero(cols))` prototypes and uses the *first* num_sp seeds. A seed on
row 0 and another on column 0 can therefore be under-counted (e.g. seeds (0, 5), (3, 0), (4, 4) count
as 2, and (4, 4) is dropped). Upstream's released weights were trained with this rule, so we keep it.

Deliberate deviations (all numerically invisible on real data):
  * association = softmax over ROI pixels of -D, i.e. exactly exp(-D) / sum exp(-D) but without torch's
    0/0 when every distance exceeds ~88; an empty ROI gives zero prototypes, as upstream's empty sums do;
  * clustering, cosines and the argmax run in float32 (`geometry_dtype`) even when `dtype` is bfloat16.

Training-mode caveats for the trainer: upstream runs query and each shot through the trunk as separate
batches (BatchNorm statistics per batch); here the K shots form one (B*K) batch. In eval mode this is
identical. Dropout needs `rngs={'dropout': key}` when `train=True`.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from fsg_jax.models.batchnorm import BatchNorm
from fsg_jax.models.fewshot_common import (FEM, check_episode, down_project, geometry_dtype, masked_average_pool,
                                           support_mask_on_grid, trunk_train, unit, upsample_logits)
from fsg_jax.models.resnet import ModuleDef, ResNet, torch_conv

SPATIAL_WEIGHT = 1.0 / 100.0  # ||xy_p - xy_i||^2 / 100 in the SGC distance


def seed_count(seeds: jnp.ndarray) -> jnp.ndarray:
    """Upstream's prototype count of one shot: max(#nonzero(seeds[:, 0]), #nonzero(seeds[:, 1]))."""
    return jnp.maximum(jnp.count_nonzero(seeds[..., 0], axis=-1), jnp.count_nonzero(seeds[..., 1], axis=-1))


def cluster_shot(feat: jnp.ndarray, mask: jnp.ndarray, seeds: jnp.ndarray, n_iter: int):
    """SGC (upstream `sp_center_iter`) or the MAP fallback for one shot, with static shapes.

    feat (h, w, C) float32 (or float64), mask (h, w) in {0, 1}, seeds (S, 2) int (row, col). Returns prototypes (S, C)
    (zeros in invalid slots) and valid (S,) bool: slots < num_sp when num_sp >= 2, else slot 0 (MAP).

    Each superpixel's association is normalised over pixels on its own, so centres never interact and
    the S - num_sp unused slots can be iterated alongside and discarded.
    """
    h, w, c = feat.shape
    s = seeds.shape[0]
    f = feat.reshape(h * w, c)
    m = mask.reshape(h * w)
    rows, cols = jnp.meshgrid(jnp.arange(h, dtype=feat.dtype), jnp.arange(w, dtype=feat.dtype), indexing="ij")
    xy = jnp.stack([rows.reshape(-1), cols.reshape(-1)], -1)  # (hw, 2), feature-grid units
    roi = m == 1.0  # upstream: pixels where the resized mask is exactly 1
    has_roi = jnp.any(roi)
    r = jnp.clip(seeds[:, 0], 0, h - 1)
    cc = jnp.clip(seeds[:, 1], 0, w - 1)
    init = (feat[r, cc], seeds.astype(feat.dtype))

    def step(_, centres):
        cf, cxy = centres
        # Direct differences, not |a|^2 - 2ab + |b|^2: the expansion loses ~1e-4 to cancellation.
        d_feat = jnp.sum(jnp.square(f[:, None, :] - cf[None]), -1)
        d_xy = jnp.sum(jnp.square(xy[:, None, :] - cxy[None]), -1)
        dist = jnp.sqrt(d_feat + d_xy * SPATIAL_WEIGHT)  # (hw, S)
        assoc = jax.nn.softmax(jnp.where(roi[:, None], -dist, -jnp.inf), axis=0)
        assoc = jnp.where(has_roi, assoc, 0.0)
        return (jnp.einsum("ps,pc->sc", assoc, f, precision="highest"),
                jnp.einsum("ps,pc->sc", assoc, xy, precision="highest"))

    sgc, _ = jax.lax.fori_loop(0, n_iter, step, init)
    num_sp = seed_count(seeds)
    use_sgc = num_sp >= 2
    slot = jnp.arange(s)
    valid = jnp.where(use_sgc, slot < num_sp, slot == 0)
    gap = masked_average_pool(feat[None], mask[None])[0]
    protos = jnp.where(use_sgc, sgc, jnp.broadcast_to(gap, (s, c)))
    return jnp.where(valid[:, None], protos, 0.0), valid


def allocate_prototypes(query_feat: jnp.ndarray, prototypes: jnp.ndarray, valid: jnp.ndarray):
    """GPA: (B, h, w, C), (B, P, C), (B, P) -> guide feature (B, h, w, 2C) and prob map (B, h, w, 1).

    cos = F.cosine_similarity(eps=1e-7); guide = [Fq ; prototype of the argmax cosine] (first index on
    ties, like torch); prob = sum of the valid cosines (a sum, not a mean: range [-P, P]).
    """
    fq = query_feat.astype(geometry_dtype(query_feat.dtype))
    cos = jnp.einsum("bhwc,bpc->bhwp", unit(fq), unit(prototypes), precision="highest")
    prob = jnp.sum(jnp.where(valid[:, None, None, :], cos, 0.0), -1, keepdims=True)
    best = jnp.argmax(jnp.where(valid[:, None, None, :], cos, -jnp.inf), -1)  # (B, h, w)
    allocated = jax.vmap(lambda p, g: p[g])(prototypes, best)
    guide = jnp.concatenate([query_feat, allocated.astype(query_feat.dtype)], -1)
    return guide, prob


def apply_batched(fn: Callable, images: jnp.ndarray) -> jnp.ndarray:
    """`fn(images)`: the default `map_images` of `ASGNet` (the whole batch at once)."""
    return fn(images)


class ASGNet(nn.Module):
    """ASGNet with a deep-stem ResNet trunk; parameter names = upstream `asgnet.Model` state_dict keys.

    Fields: `layers`, `width`, `stem_width` (trunk, see `resnet.ResNet`), `reduce_dim` (256),
    `num_classes` (2: background, target), `ppm_scales` (FEM bins; <= 1.0 = fraction of the feature
    height, > 1 = absolute), `max_sp` (prototype slots per shot, 5), `train_iter`/`eval_iter` (SGC
    iterations, 10/5), `build_layer4` (create layer4's parameters at init so upstream checkpoints load
    strictly; it is never run), `feat_dropout_rate` (the Dropout2d after the 1x1 reduction, upstream 0.5;
    the CPU quick configs use 0.1 with 64 channels, see `fsg_jax.train.config`), `frozen_trunk` (the ResNet
    trunk runs with train=False, BatchNorm on its running averages, even when the module is called with
    train=True: the fss stage sets it when it freezes the trunk; the head keeps dropout and the training
    SGC iterations), `dtype`; `conv` / `norm` (the convolution and BatchNorm modules, see `resnet.ResNet`)
    and `map_images` (``map_images(fn, images)`` runs the eval trunk `fn`, which treats images
    independently, on a batch; default `apply_batched`); `models.build` passes the `models.cpu` ones.

    Inputs (every method): RGB normalised with `fewshot_common.normalize_rgb` (ImageNet mean/std x 255 on
    0..255 RGB), NHWC, sides with (size - 1) % 8 == 0. `support_masks` are labels: 1 = target, 0 =
    background, 255 = ignore (only == 1 counts). `seeds`: (B, K, max_sp, 2) int32 from `place_seed_points`.

      __call__(query (B,H,W,3), supports (B,K,H,W,3), support_masks (B,K,H,W), seeds, train=False,
               return_aux=False) -> logits (B, H, W, num_classes) float32
               (return_aux=True: (logits, {'query_aux': [per-scale logits (B, H, W, num_classes)]}),
               the auxiliary classifiers upsampled to H x W like upstream's aux loss.)
      encode_support(supports, support_masks, seeds, train=False)
               -> {'prototypes': (B, K*max_sp, reduce_dim) float32, 'valid': (B, K*max_sp) bool}
      decode(query, support_code, train=False, return_aux=False) -> as __call__
    """

    layers: Sequence[int] = (3, 4, 6, 3)
    width: int = 64
    stem_width: int = 64
    reduce_dim: int = 256
    num_classes: int = 2
    ppm_scales: Sequence[float] = (1.0, 0.5, 0.25, 0.125)
    max_sp: int = 5
    train_iter: int = 10
    eval_iter: int = 5
    build_layer4: bool = True
    feat_dropout_rate: float = 0.5
    frozen_trunk: bool = False
    dtype: Any = jnp.float32
    conv: ModuleDef = nn.Conv
    norm: ModuleDef = BatchNorm
    map_images: Callable = apply_batched

    def setup(self):
        self.trunk = ResNet(self.layers, self.width, self.stem_width, last_layer=4 if self.build_layer4 else 3,
                            stem_layout="sequential", dtype=self.dtype, conv=self.conv, norm=self.norm)
        nn.share_scope(self, self.trunk)  # trunk params at the top: 'layer0.0', 'layer1.0.conv1', ...
        setattr(self, "down_conv.0", torch_conv(self.conv, self.reduce_dim, 1, dtype=self.dtype))
        self.feat_dropout = nn.Dropout(self.feat_dropout_rate, broadcast_dims=(1, 2))
        self.fem = FEM(self.reduce_dim, self.num_classes, self.ppm_scales, self.dtype, self.conv)
        nn.share_scope(self, self.fem)

    def _features(self, x: jnp.ndarray, train: bool) -> jnp.ndarray:
        if train or self.is_initializing():
            return self._features_one(x, train)
        # eval only reads the variables, so the trunk is a pure function of them that `map_images` may apply
        module, variables = self.clone(parent=None), self.variables
        return self.map_images(lambda xb: module.apply(variables, xb, False, method=ASGNet._features_one), x)

    def _features_one(self, x: jnp.ndarray, train: bool) -> jnp.ndarray:
        t = trunk_train(train, self.frozen_trunk)
        feats = self.trunk(x, t, last_layer=3)
        if self.build_layer4 and self.is_initializing():
            self.trunk.stage(4, feats["layer3"], t)  # only to create layer4's (unused) parameters
        return down_project(getattr(self, "down_conv.0"), self.feat_dropout, feats["layer2"], feats["layer3"],
                            relu=False, train=train)

    def encode_support(self, supports, support_masks, seeds, train: bool = False) -> dict:
        """Prototypes of K support shots (no gradient flows into them, as upstream's no_grad)."""
        check_episode(None, supports, support_masks, seeds, self.max_sp)
        b, k, h, w, _ = supports.shape
        return self._prototypes(self._features(supports.reshape(b * k, h, w, 3), train), support_masks, seeds, train)

    def _prototypes(self, feat, support_masks, seeds, train: bool) -> dict:
        b, k, h, w = support_masks.shape
        feat = jax.lax.stop_gradient(feat).astype(geometry_dtype(feat.dtype))
        mask = support_mask_on_grid(support_masks.reshape(b * k, h, w), feat.shape[1:3])
        n_iter = self.train_iter if train else self.eval_iter
        protos, valid = jax.vmap(lambda f, m, s: cluster_shot(f, m, s, n_iter))(
            feat, mask, seeds.reshape(b * k, self.max_sp, 2))
        return {"prototypes": protos.reshape(b, k * self.max_sp, -1), "valid": valid.reshape(b, k * self.max_sp)}

    def decode(self, query, support_code: dict, train: bool = False, return_aux: bool = False):
        """Query logits given `encode_support`'s output (reusable across queries of the same target)."""
        check_episode(query, None, None)
        return self._decode_features(self._features(query, train), query.shape[1:3], support_code, train, return_aux)

    def _decode_features(self, fq, size, support_code: dict, train: bool, return_aux: bool):
        guide, prob = allocate_prototypes(fq, support_code["prototypes"], support_code["valid"])
        logits, aux, _ = self.fem(guide, maps=[prob], merge="corr_conv", train=train)
        logits = upsample_logits(logits, size)
        if not return_aux:
            return logits
        return logits, {"query_aux": [upsample_logits(a, size) for a in aux]}

    def __call__(self, query, supports, support_masks, seeds, train: bool = False, return_aux: bool = False):
        check_episode(query, supports, support_masks, seeds, self.max_sp)
        if train or query.shape[1:3] != supports.shape[2:4]:
            # separate trunk batches: BatchNorm batch statistics per batch in training, as upstream
            code = self.encode_support(supports, support_masks, seeds, train)
            return self.decode(query, code, train, return_aux)
        # eval: one trunk pass over the query and its K shots (the same function, one larger batch)
        b, k, h, w, _ = supports.shape
        feat = self._features(jnp.concatenate([query, supports.reshape(b * k, h, w, 3)], 0), train)
        code = self._prototypes(feat[b:], support_masks, seeds, train)
        return self._decode_features(feat[:b], (h, w), code, train, return_aux)
