"""Training losses of the five FSG-Net stages (JAX). Logits are channels-last (..., C).

* few-shot fine-tune: CE with ignore label 255 (mean over non-ignored pixels) + `aux_weight` x the mean
  of the auxiliary classifiers' CE (ASGNet / PFENet recipe); SCL adds the same for its two support passes
  against the support mask (`scl_support_loss`);
* backbone: unweighted 2-class CE on the "any grasp patch" target (owner > 0), mean over pixels;
* angle / width: CE, unweighted unless `loss.angle_weights` / `loss.width_bin_weights` set class weights
  (`bin_class_weights`; 'upstream' = upstream's 16 width weights, `UPSTREAM_WIDTH_WEIGHTS_16`, which weight
  real bins too: 1-6 x 2, 7 x 1.5, 12-14 x 0.8, 15 x 0.3, and background bin 0 x 0.1); weights get
  PyTorch's normalisation, sum_i w[y_i] nll_i / sum_i w[y_i]
  (`F.cross_entropy(weight=w)`), on grasp pixels only by default. Upstream computes it over every pixel,
  background labelled as angle bin 9 / width bin 0 and down-weighted by w[9] = 0.2 / w[0] = 0.1: that mixes
  "no grasp" with real grasps in those bins. `background_bin` reproduces it;
* quality: smooth L1 (beta 1) = `optax.huber_loss(delta=1)`, mean over pixels, on the blurred 1 / 0.25 / 0
  target (the paper's); or (`kind='ce'`, `loss.quality_loss`) the CE the paper compared it with: binary CE of
  sigmoid(pred) against the same soft target, mean over pixels (`optax.sigmoid_binary_cross_entropy`);
* GG-CNN / GR-ConvNet baselines: GG-CNN's maps from our labels (`grasp_map_targets`): pos = 1 on grasp
  pixels (owner > 0), 0 elsewhere; cos 2θ / sin 2θ and width / 150 mm of the winning grasp's own (continuous)
  angle and opening on grasp pixels (the items' 'angle_rad' / 'width_mm', `heatmaps.continuous_grasp_maps`;
  the bins' centres for batches without them), 0 elsewhere; MSE (GG-CNN) or smooth L1 (GR-ConvNet) per map, mean over pixels,
  summed over the four maps.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import optax

from fsg_jax.data.augment import IGNORE_LABEL
from fsg_jax.data.bins import (ANGLE_BACKGROUND_BIN, NUM_ANGLE_BINS, NUM_WIDTH_BINS, angle_bin_centres,
                               width_bin_centres_mm)
from fsg_jax.models.baseline_maps import WIDTH_SCALE_MM

# upstream train.py weights (angle: 1 everywhere but the background bin; width: its 16-class list)
UPSTREAM_ANGLE_WEIGHTS = tuple(0.2 if b == ANGLE_BACKGROUND_BIN else 1.0 for b in range(NUM_ANGLE_BINS))
UPSTREAM_WIDTH_WEIGHTS_16 = (0.1, 2, 2, 2, 2, 2, 2, 1.5, 1, 1, 1, 1, 0.8, 0.8, 0.8, 0.3)
# loss.width_bin_weights by name: the paper's unweighted CE, or upstream's vector over the same 10-unit bins from
# 0 (a 15-bin mm head takes its first 15: upstream's bin 15 holds >= 150 px, past our last bin's start)
WIDTH_BIN_WEIGHTS = {"paper": None, "upstream": UPSTREAM_WIDTH_WEIGHTS_16}


def bin_class_weights(value, num_bins: int, named: dict | None = None) -> tuple[float, ...] | None:
    """The class weights of a `num_bins` bins CE from a config value: None (unweighted), a name of `named`
    (its vector's first `num_bins` weights) or a list of `num_bins` weights."""
    if isinstance(value, str):
        if value not in (named or {}):
            raise ValueError(f"class weights {value!r}: expected one of {tuple(named or ())} or a list")
        value = named[value]
        if value is not None and len(value) < num_bins:
            raise ValueError(f"class weights: {len(value)} weights for {num_bins} bins")
        value = None if value is None else value[:num_bins]
    if value is None:
        return None
    if len(value) != num_bins:
        raise ValueError(f"class weights: {len(value)} weights for {num_bins} bins")
    return tuple(float(w) for w in value)


def _nll(logits: jnp.ndarray, labels: jnp.ndarray) -> jnp.ndarray:
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    safe = jnp.clip(labels, 0, logits.shape[-1] - 1).astype(jnp.int32)
    # the label's log-probability picked by a one-hot select, not take_along_axis: same values, and its
    # gradient is a select where take_along_axis's is a scatter-add (slow on XLA:CPU; docs/performance-history.md)
    return -jnp.sum(jnp.where(jnp.arange(logits.shape[-1]) == safe[..., None], logp, 0.0), axis=-1)


def weighted_cross_entropy(logits: jnp.ndarray, labels: jnp.ndarray, weights: Sequence[float] | jnp.ndarray | None = None,
                           mask: jnp.ndarray | None = None, ignore_label: int | None = IGNORE_LABEL) -> jnp.ndarray:
    """PyTorch `F.cross_entropy(logits, labels, weight, ignore_index)`: sum w[y] nll / sum w[y] over counted pixels.

    `mask` (same shape as labels, bool) restricts the pixels counted; labels == `ignore_label` never count.
    With no weights this is the mean nll over counted pixels. No counted pixel gives 0 (not NaN).
    """
    counted = jnp.ones(labels.shape, bool) if mask is None else mask.astype(bool)
    if ignore_label is not None:
        counted = counted & (labels != ignore_label)
    if weights is None:
        w = jnp.ones(labels.shape, jnp.float32)
    else:
        wv = jnp.asarray(weights, jnp.float32)
        w = wv[jnp.clip(labels, 0, wv.shape[0] - 1).astype(jnp.int32)]
    w = jnp.where(counted, w, 0.0)
    return jnp.sum(w * _nll(logits, labels)) / jnp.maximum(jnp.sum(w), 1e-12)


def fss_loss(logits: jnp.ndarray, labels: jnp.ndarray, aux_logits: Sequence[jnp.ndarray] = (),
             aux_weight: float = 1.0, fg_weight: float | None = None) -> tuple[jnp.ndarray, dict]:
    """Main CE (ignore 255) + aux_weight x mean of the auxiliary CEs. labels (B,H,W) in {0, 1, 255}.

    `fg_weight` (None = upstream's plain CE): class weights (1, fg_weight) with PyTorch's normalisation, a
    deviation for tiny settings where the target covers a few % of the view and plain CE collapses to
    all-background (the quick / demo configs)."""
    weights = None if fg_weight is None else (1.0, float(fg_weight))
    main = weighted_cross_entropy(logits, labels, weights)
    metrics = {"ce": main}
    total = main
    if aux_logits:
        aux = sum(weighted_cross_entropy(a, labels, weights) for a in aux_logits) / len(aux_logits)
        metrics["aux_ce"] = aux
        total = main + aux_weight * aux
    return total, metrics


def scl_support_loss(support_main: Sequence[jnp.ndarray], support_aux: Sequence[jnp.ndarray], labels: jnp.ndarray,
                     aux_weight: float = 1.0, fg_weight: float | None = None) -> jnp.ndarray:
    """SCL's support terms, added to the query's `fss_loss`: for each self-guided support pass, CE(pass) +
    aux_weight x mean of its per-scale aux CEs (upstream adds the passes' CEs to the main loss and their aux
    means to the aux loss). `support_aux` holds the passes' per-scale logits one pass after the other;
    labels (B, H, W) = the support mask (1-shot)."""
    per = len(support_aux) // len(support_main)
    return sum(fss_loss(logits, labels, support_aux[i * per:(i + 1) * per], aux_weight, fg_weight)[0]
               for i, logits in enumerate(support_main))


def backbone_loss(logits: jnp.ndarray, grasp: jnp.ndarray) -> jnp.ndarray:
    """2-class CE on the union of grasp patches (grasp = owner > 0), mean over every pixel."""
    return weighted_cross_entropy(logits, (grasp > 0).astype(jnp.int32), ignore_label=None)


def bins_loss(logits: jnp.ndarray, bins: jnp.ndarray, grasp: jnp.ndarray, weights=None,
              background_bin: int | None = None) -> jnp.ndarray:
    """Angle / width CE. Default: grasp pixels only. `background_bin=b`: upstream, every pixel counts and
    background pixels are labelled bin b (`bins.ANGLE_BACKGROUND_BIN` / `WIDTH_BACKGROUND_BIN`) — pass upstream's weights with it."""
    if background_bin is None:
        return weighted_cross_entropy(logits, bins.astype(jnp.int32), weights, mask=grasp > 0, ignore_label=None)
    labels = jnp.where(grasp > 0, bins.astype(jnp.int32), background_bin)
    return weighted_cross_entropy(logits, labels, weights, ignore_label=None)


QUALITY_LOSSES = ("smooth_l1", "ce")


def quality_loss(pred: jnp.ndarray, target: jnp.ndarray, pos_weight: float | None = None,
                 kind: str = "smooth_l1") -> jnp.ndarray:
    """Smooth L1 with beta 1 (`F.smooth_l1_loss`), mean. pred (B,H,W,1) or (B,H,W); target (B,H,W).

    `kind='ce'`: binary CE with logits, -(t log s(p) + (1 - t) log(1 - s(p))) per pixel (the paper's
    alternative; the prediction is then a logit, whose peak is sigmoid's peak).

    `pos_weight` (None = upstream's plain mean): per-pixel weights 1 + pos_weight x target, normalised by
    their sum, so the few pixels with a non-zero target are not drowned by the zero background (a
    deviation for the tiny quick / demo views, where the blurred target covers < 1 % of the pixels and the
    plain mean is minimised by predicting ~0 everywhere)."""
    if pred.ndim == target.ndim + 1:
        pred = pred[..., 0]
    if kind not in QUALITY_LOSSES:
        raise ValueError(f"quality loss kind must be one of {QUALITY_LOSSES}, got {kind!r}")
    p, t = pred.astype(jnp.float32), target.astype(jnp.float32)
    err = optax.huber_loss(p, t, delta=1.0) if kind == "smooth_l1" else optax.sigmoid_binary_cross_entropy(p, t)
    if pos_weight is None:
        return jnp.mean(err)
    w = 1.0 + float(pos_weight) * target.astype(jnp.float32)
    return jnp.sum(w * err) / jnp.sum(w)


def grasp_map_targets(batch: dict) -> dict:
    """GG-CNN's pos / cos / sin / width maps (B, H, W) from the batch's grasp map and its continuous
    'angle_rad' / 'width_mm' maps (as upstream, from the rects), or without them the bins' centres."""
    on = (batch["grasp"] > 0).astype(jnp.float32)
    if "angle_rad" in batch:
        theta = batch["angle_rad"].astype(jnp.float32)
        width = batch["width_mm"].astype(jnp.float32) / WIDTH_SCALE_MM
        return {"pos": on, "cos": jnp.cos(2 * theta) * on, "sin": jnp.sin(2 * theta) * on, "width": width * on}
    theta = angle_bin_centres(NUM_ANGLE_BINS, xp=jnp)[batch["angle"].astype(jnp.int32)]
    width_bins = jnp.clip(batch["width"].astype(jnp.int32), 0, NUM_WIDTH_BINS - 1)
    width = width_bin_centres_mm(NUM_WIDTH_BINS, xp=jnp)[width_bins] / WIDTH_SCALE_MM
    return {"pos": on, "cos": jnp.cos(2 * theta) * on, "sin": jnp.sin(2 * theta) * on, "width": width * on}


def grasp_map_loss(pred: dict, target: dict, kind: str = "mse") -> tuple[jnp.ndarray, dict]:
    """Sum over the maps of the per-map mean error, 'mse' or 'smooth_l1' (beta 1); metrics '<map>_loss'."""
    if kind not in ("mse", "smooth_l1"):
        raise ValueError(f"grasp map loss kind must be 'mse' or 'smooth_l1', got {kind!r}")
    per = {}
    for k, p in pred.items():
        d = p.astype(jnp.float32) - target[k]
        per[k] = jnp.mean(optax.huber_loss(d, delta=1.0)) if kind == "smooth_l1" else jnp.mean(d * d)
    return sum(per.values()), {f"{k}_loss": v for k, v in per.items()}
