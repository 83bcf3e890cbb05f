"""Model runners of the evaluation: a batch of episode items (numpy, model view) -> per-pixel maps (numpy).

Model kinds (one predicted grasp per episode, see `fsg_jax.eval.evaluate`):

* ``fsgnet``: argmax of the Quality map Q; angle / width from the Angle / Width heads (bin centres).
* ``backbone_fss``: the backbone's graspable probability softmax(B)[1] restricted to the few-shot mask
  (argmax of the FSS logits == target); no Quality module; angle / width from the same heads.
* ``ggcnn_fss`` / ``grconvnet_fss``: class-agnostic GG-CNN (depth) / GR-ConvNet (RGB-D) maps (inputs and
  resize: `fsg_jax.models.baseline_maps`, shared with their training stages), post-processed as published
  (`fsg_jax.baselines.post_process`: Q, angle = atan2(sin, cos) / 2 and width = 150 mm x width map, each
  Gaussian-smoothed, sigma 2 / 2 / 1) on the host; then the smoothed Q restricted to the few-shot mask.
* ``fss``: the few-shot module alone (the FSS table): score = foreground probability, no grasp heads.

"Restricted to the mask": pixels outside the mask get -inf. When the few-shot mask is empty the map is
weighted by the few-shot foreground probability instead (so the argmax still prefers the likeliest target
pixels rather than falling back to pixel 0).

FSG-Net's heads are `FSGNet.heads` (through `FSGNet.__call__`), the same wiring the training stages and the
`Predictor` use; variables have the one layout ``{collection: {module: ...}}`` (`fsg_jax.train.partition`).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np

from fsg_jax.data.bins import NUM_ANGLE_BINS, NUM_WIDTH_BINS, angle_bin_centres, width_bin_centres_mm

KINDS = ("fsgnet", "backbone_fss", "ggcnn_fss", "grconvnet_fss")
FSS_KIND = "fss"
MODULES_OF_KIND = {"fsgnet": ("fss", "backbone", "angle", "width", "quality"),
                   "backbone_fss": ("fss", "backbone", "angle", "width"),
                   "ggcnn_fss": ("fss", "ggcnn"), "grconvnet_fss": ("fss", "grconvnet"), FSS_KIND: ("fss",)}

_JIT_CACHE: dict = {}
# A runner gets the stacked episode items (query_rgb, query_depth_mm, supports, support_masks, seeds, and the
# sampler's targets fss_label / grasp / angle / width / quality, which only oracle runners may use) and returns
Runner = Callable[[dict], dict]  # maps: 'score', 'angle_rad', 'width_mm' (+ 'fss_fg', 'fss_mask', 'quality')


def softmax(xp, x):
    e = xp.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def mask_score(xp, q, fss_logits):
    """(score, foreground probability, mask): `q` restricted to the few-shot mask (see the module doc)."""
    fg = softmax(xp, fss_logits)[..., 1]
    mask = xp.argmax(fss_logits, -1) == 1
    has = mask.reshape(mask.shape[0], -1).any(axis=1)[:, None, None]
    return xp.where(has, xp.where(mask, q, -xp.inf), q * fg), fg, mask


def _maps_fn(kind: str, models: Mapping[str, Any]):
    """The traced function (variables, batch) -> maps of `kind`."""
    import jax.numpy as jnp

    from fsg_jax.models.baseline_maps import baseline_inputs, resize_grasp_maps
    from fsg_jax.models.fewshot_common import normalize_rgb
    from fsg_jax.models.fsgnet import FSGNet, normalize_depth
    from fsg_jax.models.variables import module_variables as own

    def fss_inputs(batch):
        return (normalize_rgb(batch["query_rgb"]), normalize_rgb(batch["supports"]), batch["support_masks"],
                batch["seeds"])

    def fn(vs, batch):
        if kind in ("fsgnet", "backbone_fss"):
            net = FSGNet(**{m: models[m] for m in MODULES_OF_KIND[kind]})
            depth = normalize_depth(batch["query_depth_mm"].astype(jnp.float32))[..., None]
            rgb, supports, masks, seeds = fss_inputs(batch)
            o = net.apply(vs, rgb, depth, supports, masks, seeds, train=False)
            fss = o["fss"].astype(jnp.float32)
            graspable = softmax(jnp, o["backbone"].astype(jnp.float32))[..., 1]
            out = {"angle_rad": angle_bin_centres(o["angle"].shape[-1], xp=jnp)[jnp.argmax(o["angle"], -1)],
                   "width_mm": width_bin_centres_mm(o["width"].shape[-1], xp=jnp)[jnp.argmax(o["width"], -1)],
                   "graspable": graspable}
            if kind == "fsgnet":
                q = o["quality"][..., 0].astype(jnp.float32)
                return {**out, "quality": q, "score": q, "fss_fg": softmax(jnp, fss)[..., 1],
                        "fss_mask": jnp.argmax(fss, -1) == 1}
            score, fg, mask = mask_score(jnp, graspable, fss)
            return {**out, "quality": graspable, "score": score, "fss_fg": fg, "fss_mask": mask}
        fss = models["fss"].apply(own(vs, "fss"), *fss_inputs(batch), train=False).astype(jnp.float32)
        if kind == FSS_KIND:
            fg = softmax(jnp, fss)[..., 1]
            zero = jnp.zeros_like(fg)
            return {"score": fg, "fss_fg": fg, "fss_mask": jnp.argmax(fss, -1) == 1, "angle_rad": zero,
                    "width_mm": zero + 50.0}
        net = kind[:-len("_fss")]  # the same inputs and resize as its training stage
        x = baseline_inputs(batch["query_depth_mm"], batch["query_rgb"], net)
        raw = resize_grasp_maps(models[net].apply(own(vs, net), x, train=False), x.shape[1:3])
        return {**raw, "fss_logits": fss}  # post-processed on the host (`baseline_maps_of`)

    return fn


def baseline_maps_of(raw: Mapping[str, np.ndarray]) -> dict:
    """A baseline's raw resized maps pos / cos / sin / width (B, H, W) and the few-shot logits -> the runner's
    maps: upstream's post-processing per image (`fsg_jax.baselines.post_process`; the width map is
    width / 150 in mm here, as it is opening / 150 in px there), then the smoothed Q restricted to the mask."""
    from fsg_jax.baselines import post_process

    q, angle, width = (np.stack(m).astype(np.float32) for m in zip(*(
        post_process(*maps) for maps in zip(raw["pos"], raw["cos"], raw["sin"], raw["width"]))))
    score, fg, mask = mask_score(np, q, np.asarray(raw["fss_logits"], np.float32))
    return {"quality": q, "angle_rad": angle, "width_mm": width, "score": score.astype(np.float32),
            "fss_fg": fg.astype(np.float32), "fss_mask": mask}


def make_runner(kind: str, models: Mapping[str, Any], variables: Mapping[str, Any]) -> Runner:
    """A jitted runner of `kind` over modules {'fss', 'backbone', 'angle', 'width', 'quality', 'ggcnn' |
    'grconvnet'} (only those the kind needs) with their variables (``{collection: {module: ...}}``)."""
    import jax

    if kind not in MODULES_OF_KIND:
        raise ValueError(f"unknown model kind {kind!r}; known: {tuple(MODULES_OF_KIND)}")
    need = MODULES_OF_KIND[kind]
    held = {m for t in variables.values() for m in t}
    missing = [m for m in need if m not in models or m not in held]
    if missing:
        raise ValueError(f"model kind {kind!r} needs modules {list(need)}; missing {missing}")
    models = {m: models[m] for m in need}
    variables = jax.device_put({c: {m: t[m] for m in need if m in t} for c, t in variables.items()})

    key = (kind, tuple((m, repr(models[m])) for m in need))
    if key not in _JIT_CACHE:  # one compiled program per (kind, module configs), shared across runners
        _JIT_CACHE[key] = jax.jit(_maps_fn(kind, models))
    jitted = _JIT_CACHE[key]
    keys = ("query_rgb", "query_depth_mm", "supports", "support_masks", "seeds")

    def runner(batch: dict) -> dict:
        b = {k: np.asarray(batch[k]) for k in keys}
        b["query_rgb"] = b["query_rgb"].astype(np.float32)
        b["supports"] = b["supports"].astype(np.float32)
        b["support_masks"] = b["support_masks"].astype(np.float32)
        out = jax.tree.map(np.asarray, jitted(variables, b))
        return baseline_maps_of(out) if "fss_logits" in out else out

    runner.kind = kind  # type: ignore[attr-defined]
    return runner


def oracle_runner(batch: dict) -> dict:
    """The GT maps of the episode as predictions (a check of the evaluation path and an upper bound at the
    model view's resolution): score = the target's Quality target, angle / width = centres of the GT bins,
    few-shot mask = the GT target mask."""
    import jax.numpy as jnp

    # the centres the model runners decode to (float32, computed as on the device)
    centres_a = np.asarray(angle_bin_centres(NUM_ANGLE_BINS, xp=jnp))
    centres_w = np.asarray(width_bin_centres_mm(NUM_WIDTH_BINS, xp=jnp))
    label = np.asarray(batch["fss_label"])
    return {"score": np.asarray(batch["quality"], np.float32), "angle_rad": centres_a[np.asarray(batch["angle"])],
            "width_mm": centres_w[np.clip(np.asarray(batch["width"]), 0, NUM_WIDTH_BINS - 1)],
            "fss_mask": label == 1, "fss_fg": (label == 1).astype(np.float32)}
