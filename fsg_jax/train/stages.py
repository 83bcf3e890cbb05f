"""The training stages of FSG-Net (SPEC §5), each a forward pass + loss over the sub-trees it needs.

| stage    | sub-trees                    | trains (default) | frozen (inference mode)       | loss                          |
|----------|------------------------------|------------------|-------------------------------|-------------------------------|
| fss      | fss                          | fss head         | fss trunk (`layer0`-`layer4`) | CE + aux CE, ignore 255       |
| backbone | backbone                     | backbone         | -                             | CE on owner > 0               |
| angle    | backbone, angle              | angle            | backbone                      | CE (grasp pixels)             |
| width    | backbone, width              | width            | backbone                      | CE (grasp pixels)             |
| quality  | fss, backbone, quality       | quality          | fss, backbone                 | smooth L1 (or CE) vs target   |
| joint    | fss, backbone, angle, width, quality | backbone, angle, width, quality | fss   | sum of the grasp losses       |
| ggcnn    | ggcnn                        | ggcnn            | -                             | MSE per map (GG-CNN)          |
| grconvnet| grconvnet                    | grconvnet        | -                             | smooth L1 per map (GR-ConvNet)|

The last two are the class-agnostic Table II baselines (GG-CNN on depth, GR-ConvNet on RGB-D): the same
frames as the backbone stage (no supports), regressing GG-CNN's pos / cos 2θ / sin 2θ / width maps
(`losses.grasp_map_targets`); the few-shot mask is applied to their pos map at evaluation only
(`fsg_jax.eval.runners`, kinds 'ggcnn_fss' / 'grconvnet_fss'). Their inputs and the bilinear resize of their
outputs to the input size are `fsg_jax.models.baseline_maps`, shared with the evaluation.

FSG-Net's stages run their head modules through `FSGNet.heads` (the one wiring of the heads, also used by
the evaluation and the `Predictor`), on an FSGNet of the stage's parts, with the trainable parts in training
mode (`Runner.heads`). Variables have the one layout ``{collection: {module: ...}}`` (`partition`).

A module with any trainable leaf runs in training mode (batch statistics, dropout) and its *trainable*
batch_stats are updated; a fully frozen module runs with `train=False` (running averages, no dropout),
which fixes upstream's frozen-but-train-mode modules. A partially frozen few-shot module (the fss stage
with `train.freeze_trunk`, the paper setting) gets `frozen_trunk=True` from `mark_frozen_trunk`: inside
the train-mode step its frozen ResNet trunk (`layer0`-`layer4`) runs with `train=False`, i.e. BatchNorm
on its running averages, exactly the eval-mode features, while the head keeps dropout and the training
SGC iterations. Upstream ASGNet normalises its frozen trunk with batch statistics during the fine-tune;
we do not. With the trunk trainable (`freeze_trunk=False`, the quick setting) the whole module trains
with batch statistics and its running averages are updated, as before.
"""

from __future__ import annotations

import dataclasses
import inspect
import re

import jax
import jax.numpy as jnp

from fsg_jax.models.baseline_maps import baseline_inputs, resize_grasp_maps
from fsg_jax.models.fewshot_common import normalize_rgb
from fsg_jax.models.fsgnet import HEAD_MODULES, FSGNet, normalize_depth
from fsg_jax.models import variables as variables_layout
from fsg_jax.train import losses, partition

MODULE_ORDER = ("fss", "backbone", "angle", "width", "quality")
BASELINE_MODULES = ("ggcnn", "grconvnet")  # class-agnostic Table II baselines, each its own stage
MAX_CLASSES = 256  # class ids of the per-class validation sums (GraspNet has 88 objects)


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    modules: tuple[str, ...]
    trainable: tuple[str, ...]
    freeze_patterns: tuple[str, ...] = ()  # regexes over 'module/path/to/leaf', frozen inside trainable modules
    needs_supports: bool = False

    @property
    def frozen(self) -> tuple[str, ...]:
        return tuple(m for m in self.modules if m not in self.trainable)


STAGES: dict[str, Stage] = {
    "fss": Stage("fss", ("fss",), ("fss",), (r"^fss/layer[0-4][./]",), needs_supports=True),
    "backbone": Stage("backbone", ("backbone",), ("backbone",)),
    "angle": Stage("angle", ("backbone", "angle"), ("angle",)),
    "width": Stage("width", ("backbone", "width"), ("width",)),
    "quality": Stage("quality", ("fss", "backbone", "quality"), ("quality",), needs_supports=True),
    "joint": Stage("joint", MODULE_ORDER, ("backbone", "angle", "width", "quality"), needs_supports=True),
    **{b: Stage(b, (b,), (b,)) for b in BASELINE_MODULES},
}


def module_index(name: str) -> int:
    """A module's fixed index (its init and dropout rngs are folded in with it)."""
    return (MODULE_ORDER + BASELINE_MODULES).index(name)


def get_stage(name: str) -> Stage:
    if name not in STAGES:
        raise ValueError(f"unknown stage {name!r}; known stages: {', '.join(STAGES)}")
    return STAGES[name]


def mark_frozen_trunk(models: dict, mask: dict) -> dict:
    """`models` with `frozen_trunk=True` on the few-shot module when every trunk leaf of it is frozen.

    `mask` is the trainer's {flat path: frozen} (`partition.frozen_mask`); the trunk is what the fss
    stage's freeze pattern names (`fss/layer0`..`layer4`). A fully frozen fss module runs with
    `train=False` anyway, so this only changes the fss fine-tune with a frozen trunk.
    """
    trunk = [re.compile(p) for p in STAGES["fss"].freeze_patterns]
    leaves = [fz for p, fz in mask.items()
              if variables_layout.module_of(p) == "fss" and any(r.search(variables_layout.leaf_name(p)) for r in trunk)]
    model = models.get("fss")
    if model is None or not leaves or not all(leaves) or not hasattr(model, "frozen_trunk"):
        return models
    return {**models, "fss": model.clone(frozen_trunk=True)}


def supports_aux(model) -> bool:
    return "return_aux" in inspect.signature(type(model).__call__).parameters


class Runner:
    """Applies the stage's modules, in train mode where they are trainable, collecting new batch stats.

    `variables` have the one layout (`fsg_jax.train.partition`); a module gets its own sub-tree.
    """

    def __init__(self, models: dict, variables: dict, train_modules: set, rng):
        self.models, self.variables, self.train_modules, self.rng = models, variables, train_modules, rng
        self.batch_stats: dict = {}

    def __call__(self, name: str, *inputs, **kwargs):
        model, v = self.models[name], variables_layout.module_variables(self.variables, name)
        if name not in self.train_modules:
            return model.apply(v, *inputs, train=False, **kwargs)
        rng = jax.random.fold_in(self.rng, module_index(name))
        out, updates = model.apply(v, *inputs, train=True, rngs={"dropout": rng}, mutable=["batch_stats"], **kwargs)
        if updates.get("batch_stats"):
            self.batch_stats[name] = updates["batch_stats"]
        return out

    def heads(self, depth: jnp.ndarray, fss_logits: jnp.ndarray | None = None) -> dict:
        """`FSGNet.heads` over the stage's head modules (no dropout in them: no rng)."""
        parts = [m for m in HEAD_MODULES if m in self.models]
        net = FSGNet(**{m: self.models[m] for m in parts})
        v = {c: {m: t[m] for m in parts if m in t} for c, t in self.variables.items()}
        training = [m for m in parts if m in self.train_modules]
        if not training:
            return net.apply(v, depth, fss_logits, train=False, method=FSGNet.heads)
        out, updates = net.apply(v, depth, fss_logits, train=frozenset(training), method=FSGNet.heads,
                                 mutable=["batch_stats"])
        stats = updates.get("batch_stats", {})
        self.batch_stats.update({m: stats[m] for m in training if stats.get(m)})
        return out


def _fss_logits(run: Runner, batch: dict, with_aux: bool):
    args = (normalize_rgb(batch["query_rgb"]), normalize_rgb(batch["supports"]), batch["support_masks"],
            batch["seeds"])
    if with_aux and supports_aux(run.models["fss"]):
        return run("fss", *args, return_aux=True)
    return run("fss", *args), {}


def stage_loss(stage: str, models: dict, variables: dict, batch: dict, rng, train_modules: set,
               loss_cfg: dict) -> tuple[jnp.ndarray, dict, dict]:
    """(loss, metrics, new batch stats per trained module) of one batch."""
    run = Runner(models, variables, train_modules, rng)
    m: dict = {}
    if stage == "fss":
        logits, aux = _fss_logits(run, batch, with_aux="fss" in train_modules)
        loss, m = losses.fss_loss(logits, batch["fss_label"], aux.get("query_aux", ()), loss_cfg["aux_weight"],
                                  loss_cfg.get("fss_fg_weight"))
        if "support_main" in aux:  # SCL's two self-guided support passes (train, 1 shot), target = support mask
            m["support_loss"] = losses.scl_support_loss(aux["support_main"], aux["support_aux"],
                                                        batch["support_masks"][:, 0], loss_cfg["aux_weight"],
                                                        loss_cfg.get("fss_fg_weight"))
            loss = loss + m["support_loss"]
        pred = jnp.argmax(logits, -1)
        valid = batch["fss_label"] != losses.IGNORE_LABEL
        inter = jnp.sum((pred == 1) & (batch["fss_label"] == 1) & valid, axis=(1, 2))
        union = jnp.sum(((pred == 1) | (batch["fss_label"] == 1)) & valid, axis=(1, 2))
        m["inter"], m["union"] = jnp.sum(inter), jnp.sum(union)  # pooled: the validation's 'iou'
        if "target_id" in batch:  # per target class, for the validation's class mIoU ('miou')
            cls = jnp.clip(batch["target_id"].astype(jnp.int32), 0, MAX_CLASSES - 1)
            for key, v in (("class_inter", inter), ("class_union", union), ("class_count", jnp.ones_like(inter))):
                m[key] = jax.ops.segment_sum(v.astype(jnp.float32), cls, MAX_CLASSES)
        return loss, m, run.batch_stats
    if stage in BASELINE_MODULES:
        x = baseline_inputs(batch["query_depth_mm"], batch["query_rgb"], stage)
        maps = resize_grasp_maps(run(stage, x), x.shape[1:3])
        # GR-ConvNet upstream trains with smooth L1, GG-CNN with MSE
        loss, m = losses.grasp_map_loss(maps, losses.grasp_map_targets(batch),
                                        "smooth_l1" if stage == "grconvnet" else "mse")
        return loss, m, run.batch_stats
    fss_logits = None
    if stage in ("quality", "joint"):
        fss_logits, _ = _fss_logits(run, batch, with_aux=False)
    maps = run.heads(normalize_depth(batch["query_depth_mm"].astype(jnp.float32))[..., None], fss_logits)
    back = maps["backbone"]
    grasp = batch["grasp"]
    if stage == "backbone":
        loss = losses.backbone_loss(back, grasp)
        m["acc"] = jnp.mean((jnp.argmax(back, -1) == (grasp > 0)).astype(jnp.float32))
        return loss, m, run.batch_stats
    bg = loss_cfg.get("background_bins", False)
    total = jnp.float32(0.0)
    for head, bg_bin, w_key in (("angle", 9, "angle_weights"), ("width", 0, "width_weights")):
        if head not in models or stage not in (head, "joint"):
            continue
        logits = maps[head]
        loss = losses.bins_loss(logits, batch[head], grasp, loss_cfg.get(w_key), bg_bin if bg else None)
        on = grasp > 0
        hit = (jnp.argmax(logits, -1) == batch[head]) & on
        m[f"{head}_ce"] = loss
        m[f"{head}_acc"] = jnp.sum(hit) / jnp.maximum(jnp.sum(on), 1)
        total = total + loss
    if stage in ("quality", "joint"):
        kind = loss_cfg.get("quality_loss", "smooth_l1")
        loss = losses.quality_loss(maps["quality"], batch["quality"], loss_cfg.get("quality_pos_weight"), kind)
        m["quality_l1" if kind == "smooth_l1" else "quality_ce"] = loss
        total = total + loss
    if stage == "joint":
        total = total + losses.backbone_loss(back, grasp)
    return total, m, run.batch_stats
