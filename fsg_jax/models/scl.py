"""SCL on PFENet (Zhang et al., CVPR 2021; zbf1991/SCL `SCL_PFENet`), NHWC, same interface as `ASGNet`.

PFENet's trunk, prior and FEM, plus the self-guided module:

  support pass 1: FEM(Fs; v_s, v_s) with `supp_init_merge` (768 -> 256), v_s = MAP(Fs, M);
                  y_hat = argmax of its logits on the feature grid
  v_pri = MAP(Fs, [y_hat = 1 and M = 1]) (covered), v_aux = MAP(Fs, [y_hat = 0 and M = 1]) (missed)
  query:          FEM(Fq; v_pri, v_aux; prior) with `init_merge` (769 -> 256)
  support pass 2 (training only): FEM(Fs; v_pri, v_aux), its alpha merge fed pass 1's per-scale features.
All FEM weights other than the two merges are shared by the support and query passes.

K shots:
  * K == 1: the 1-shot model (`PFENet_SCL_1shot.py`).
  * K > 1: the inference-only cross-guided fusion of `PFENet_SCL_5shot.py`: shot i's vectors and prior
    give query logits O_i; its weight w_i is the mean over shots j of the 2-class IoU of support j's
    prediction made with i's vectors (labels 255 ignored); output sum_i w_i O_i / K. Deliberate
    differences: upstream divides by a hard-coded 5 (== K for its 5-shot setting); upstream pools the
    IoU over the whole batch (it only evaluates batch 1), we compute it per episode; a class absent
    from both prediction and label is left out of the IoU mean instead of making it NaN.
  * `train=True` needs K == 1 (upstream trains 1-shot only).
We also avoid upstream's `UnboundLocalError` with fractional `ppm_scales` in the 1-shot file.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fsg_jax.models.fewshot_common import masked_average_pool, upsample_logits, check_episode
from fsg_jax.models.pfenet import PFENet, shot_priors


def split_prototypes(feat: jnp.ndarray, mask: jnp.ndarray, pred: jnp.ndarray):
    """SA_Weighted_GAP: (N, h, w, C), grid mask (N, h, w), prediction (N, h, w) in {0, 1} ->
    (covered, missed) vectors (N, C); only pixels with mask != 0 count (pred + mask == 2 / == 1)."""
    s = pred.astype(mask.dtype) + mask
    inside = mask != 0
    covered = ((s == 2) & inside).astype(jnp.float32)
    missed = ((s == 1) & inside).astype(jnp.float32)
    return masked_average_pool(feat, covered), masked_average_pool(feat, missed)


def two_class_iou(pred: jnp.ndarray, label: jnp.ndarray) -> jnp.ndarray:
    """Mean over {background, target} of intersection / union per episode; label 255 ignored.

    pred (N, H, W) in {0, 1}, label (N, H, W) -> (N,). Classes with an empty union are left out.
    """
    keep = label != 255
    ious, present = [], []
    for c in (0, 1):
        p = (pred == c) & keep
        t = (label == c) & keep
        inter = jnp.sum(p & t, axis=(1, 2)).astype(jnp.result_type(float))
        union = jnp.sum(p | t, axis=(1, 2)).astype(jnp.result_type(float))
        present.append(union > 0)
        ious.append(jnp.where(union > 0, inter / jnp.maximum(union, 1.0), 0.0))
    n = jnp.maximum(present[0].astype(jnp.float32) + present[1].astype(jnp.float32), 1.0)
    return (ious[0] + ious[1]) / n


class SCLPFENet(PFENet):
    """SCL-PFENet; fields and call signatures as `PFENet`.

      encode_support(...) -> {'v_pri': (B, K, C), 'v_aux': (B, K, C), 'weights': (B, K),
                              'support_layer4': (B, K, h, w, C4)}
               and, with train=True, 'support_outputs': {'support_main': [pass 1, pass 2 logits
               (B, H, W, classes)], 'support_aux': [pass 1 + pass 2 per-scale logits at H x W]}; their
               target is the support mask (upstream adds CE(pass 1) + CE(pass 2) to the main loss and the
               mean per-scale aux CE of each pass to the aux loss).
      decode(..., return_aux=True) -> (logits, {'query_aux': [...], **support_outputs (train only)})
    """

    def _support_pass(self, fs, v1, v2, train, alpha_inputs=None):
        return self.fem(fs, vectors=[v1, v2], merge="supp_init_merge", train=train, alpha_inputs=alpha_inputs)

    def encode_support(self, supports, support_masks, seeds=None, train: bool = False) -> dict:
        del seeds
        check_episode(None, supports, support_masks)
        b, k, hh, ww, _ = supports.shape
        if train and k != 1:
            raise ValueError(f"SCLPFENet trains 1-shot only (upstream has no k-shot training); got K = {k} "
                             f"support shots with train=True")
        fs, l4, mask = self._support_features(supports, support_masks, train)
        v = masked_average_pool(fs, mask)
        out1, aux1, pyr1 = self._support_pass(fs, v, v, train)
        pred = jnp.argmax(out1, -1)
        v_pri, v_aux = split_prototypes(fs, mask, pred)
        code = {"v_pri": v_pri.reshape(b, k, -1), "v_aux": v_aux.reshape(b, k, -1),
                "support_layer4": l4.reshape((b, k) + l4.shape[1:])}
        size = (hh, ww)
        if k == 1:
            code["weights"] = jnp.ones((b, 1), v.dtype)
        else:
            code["weights"] = self._cross_guided_weights(fs, pyr1, code["v_pri"], code["v_aux"],
                                                         support_masks, size, train)
        if train:
            out2, aux2, _ = self._support_pass(fs, v_pri, v_aux, train, alpha_inputs=pyr1)
            code["support_outputs"] = {
                "support_main": [upsample_logits(o, size) for o in (out1, out2)],
                "support_aux": [upsample_logits(a, size) for a in aux1 + aux2],
            }
        return code

    def _cross_guided_weights(self, fs, pyr1, v_pri, v_aux, support_masks, size, train):
        """w[b, i] = mean_j IoU(argmax FEM(Fs_j; v_pri_i, v_aux_i), label_j) over all K x K pairs at once."""
        b, k = v_pri.shape[:2]

        def pairs_j(x):  # (B*K_j, ...) -> (B*K_i*K_j, ...): support j's tensor, repeated for every i
            x = x.reshape((b, 1, k) + x.shape[1:])
            return jnp.broadcast_to(x, (b, k, k) + x.shape[3:]).reshape((b * k * k,) + x.shape[3:])

        def pairs_i(x):  # (B, K_i, C) -> (B*K_i*K_j, C)
            return jnp.broadcast_to(x[:, :, None], (b, k, k, x.shape[-1])).reshape(b * k * k, -1)

        out, _, _ = self._support_pass(pairs_j(fs), pairs_i(v_pri), pairs_i(v_aux), train,
                                       alpha_inputs=[pairs_j(p) for p in pyr1])
        pred = jnp.argmax(upsample_logits(out, size), -1)
        labels = jnp.broadcast_to(support_masks[:, None], (b, k) + support_masks.shape[1:])
        iou = two_class_iou(pred, labels.reshape((b * k * k,) + support_masks.shape[2:]))
        return jax.lax.stop_gradient(iou.reshape(b, k, k).mean(-1))

    def decode(self, query, support_code: dict, train: bool = False, return_aux: bool = False):
        check_episode(query, None, None)
        fq, q4 = self._query_features(query, train)
        priors = shot_priors(q4, support_code["support_layer4"])  # (B, K, h, w, 1)
        b, k = priors.shape[:2]
        size = query.shape[1:3]
        if k == 1:
            logits, aux, _ = self.fem(fq, vectors=[support_code["v_pri"][:, 0], support_code["v_aux"][:, 0]],
                                      maps=[priors[:, 0]], merge="init_merge", train=train)
            logits = upsample_logits(logits, size)
        else:
            if return_aux:
                raise ValueError(f"return_aux needs K == 1 support shot for SCLPFENet, got K = {k}")
            fq_k = jnp.broadcast_to(fq[:, None], (b, k) + fq.shape[1:]).reshape((b * k,) + fq.shape[1:])
            flat = lambda x: x.reshape((b * k,) + x.shape[2:])
            out, _, _ = self.fem(fq_k, vectors=[flat(support_code["v_pri"]), flat(support_code["v_aux"])],
                                 maps=[flat(priors)], merge="init_merge", train=train)
            out = upsample_logits(out, size).reshape((b, k) + tuple(size) + (-1,))
            w = support_code["weights"][:, :, None, None, None]
            logits = jnp.sum(w * out, axis=1) / k
        if not return_aux:
            return logits
        extra = {"query_aux": [upsample_logits(a, size) for a in aux]}
        extra.update(support_code.get("support_outputs", {}))
        return logits, extra
