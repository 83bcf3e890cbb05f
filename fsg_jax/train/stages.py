"""The training stages of FSG-Net (the paper's staged training), one `Stage` record each: what the trainer needs.

A record holds the stage's modules, its loss (a function of a `Runner` over those modules, the batch and
the loss settings), its class rule (`fsg_jax.data.episodes`), whether its episodes carry supports and
continuous grasp maps. What trains and what is frozen is the experiment file's ``train.frozen``: regexes
over leaf names ``module/path/to/leaf`` (big_vision / `optax.masked` style); a leaf that matches none
trains. The paper's settings:

| stage    | modules                      | train.frozen (paper)          | loss                          |
|----------|------------------------------|-------------------------------|-------------------------------|
| fss      | fss                          | `^fss/layer[0-4][./]` (trunk) | CE + aux CE, ignore 255       |
| backbone | backbone                     | -                             | CE on owner > 0               |
| angle    | backbone, angle              | `^backbone/`                  | CE (grasp pixels)             |
| width    | backbone, width              | `^backbone/`                  | CE (grasp pixels)             |
| quality  | fss, backbone, quality       | `^fss/`, `^backbone/`         | smooth L1 (or CE) vs target   |
| joint    | fss, backbone, angle, width, quality | `^fss/`               | sum of the grasp losses       |
| ggcnn    | ggcnn                        | -                             | MSE per map (GG-CNN)          |
| grconvnet| grconvnet                    | -                             | smooth L1 per map (GR-ConvNet)|

The last two are the class-agnostic Table II baselines (GG-CNN on depth, GR-ConvNet on RGB-D): the same
frames as the backbone stage (no supports), regressing GG-CNN's pos / cos 2θ / sin 2θ / width maps
(`losses.grasp_map_targets`); the few-shot mask is applied to their pos map at evaluation only
(`fsg_jax.eval.runners`, kinds 'ggcnn_fss' / 'grconvnet_fss'). Their inputs and the bilinear resize of their
outputs to the input size are `fsg_jax.models.baseline_maps`, shared with the evaluation.

FSG-Net's stages run their head modules through `FSGNet.heads` (the one wiring of the heads, also used by
the evaluation and the `Predictor`), on an FSGNet of the stage's parts, with the trainable parts in training
mode (`Runner.heads`). Variables have the one layout ``{collection: {module: ...}}`` (`partition`).

Train mode. A module with any trainable leaf runs in training mode (batch statistics, dropout) and its
*trainable* batch_stats are updated; a fully frozen module runs with `train=False` (running averages, no
dropout), which fixes upstream's frozen-but-train-mode modules. A partially frozen few-shot module whose
trunk (`FSS_TRUNK`) is frozen gets `frozen_trunk=True` (`mark_frozen_trunk`): inside the train-mode step its
ResNet trunk runs with `train=False`, i.e. BatchNorm on its running averages, exactly the eval-mode
features, while the head keeps dropout and the training SGC iterations. Upstream ASGNet normalises its
frozen trunk with batch statistics during the fine-tune; we do not. With the trunk trainable (the quick
setting) the whole module trains with batch statistics and its running averages are updated.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from typing import Callable

import jax
import jax.numpy as jnp

from fsg_jax.data.bins import ANGLE_BACKGROUND_BIN, WIDTH_BACKGROUND_BIN
from fsg_jax.data.episodes import EpisodeSpec, any_class, few_shot_classes, grasp_target_classes
from fsg_jax.models import FSGNET_MODULES, HEAD_MODULES, HOST_SEEDS, MODULES
from fsg_jax.models import variables as variables_layout
from fsg_jax.models.baseline_maps import baseline_inputs, resize_grasp_maps
from fsg_jax.models.fewshot_common import normalize_rgb
from fsg_jax.models.fsgnet import FSGNet, normalize_depth
from fsg_jax.train import losses

MAX_CLASSES = 256  # class ids of the per-class validation sums (GraspNet has 88 objects)
FSS_TRUNK = r"^fss/layer[0-4][./]"  # the few-shot module's ResNet trunk (`layer0`-`layer4`)

# the batch keys a step receives (the episodes' other keys stay on the host)
DEVICE_KEYS = ("query_rgb", "query_depth_mm", "fss_label", "grasp", "angle", "width", "quality", "supports",
               "support_masks", "seeds", "target_id")


def module_index(name: str) -> int:
    """A module's fixed index (its init and dropout rngs are folded in with it)."""
    return MODULES.index(name)


# ----------------------------------------------------------------------------------------------------
# running the stage's modules


def supports_aux(model) -> bool:
    return "return_aux" in inspect.signature(type(model).__call__).parameters


class Runner:
    """Applies the stage's modules, in train mode where they are trainable, collecting new batch stats.

    `variables` have the one layout (`fsg_jax.models.variables`); a module gets its own sub-tree.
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


def mark_frozen_trunk(models: dict, mask: dict) -> dict:
    """`models` with `frozen_trunk=True` on the few-shot module when every trunk leaf of it is frozen.

    `mask` is the trainer's {flat path: frozen} (`partition.frozen_mask`). A fully frozen fss module runs
    with `train=False` anyway, so this only changes the fss fine-tune with a frozen trunk.
    """
    trunk = re.compile(FSS_TRUNK)
    leaves = [fz for p, fz in mask.items()
              if variables_layout.module_of(p) == "fss" and trunk.search(variables_layout.leaf_name(p))]
    model = models.get("fss")
    if model is None or not leaves or not all(leaves) or not hasattr(model, "frozen_trunk"):
        return models
    return {**models, "fss": model.clone(frozen_trunk=True)}


# ----------------------------------------------------------------------------------------------------
# losses: (run, batch, loss settings) -> (loss, metrics)


def _fss_logits(run: Runner, batch: dict, with_aux: bool):
    args = (normalize_rgb(batch["query_rgb"]), normalize_rgb(batch["supports"]), batch["support_masks"],
            batch["seeds"])
    if with_aux and supports_aux(run.models["fss"]):
        return run("fss", *args, return_aux=True)
    return run("fss", *args), {}


def few_shot_loss(run: Runner, batch: dict, lc: dict) -> tuple[jnp.ndarray, dict]:
    """CE + aux CE of the few-shot logits (SCL: plus its support passes); IoU sums for the validation."""
    logits, aux = _fss_logits(run, batch, with_aux="fss" in run.train_modules)
    loss, m = losses.fss_loss(logits, batch["fss_label"], aux.get("query_aux", ()), lc["aux_weight"],
                              lc["fss_fg_weight"])
    if "support_main" in aux:  # SCL's two self-guided support passes (train, 1 shot), target = support mask
        m["support_loss"] = losses.scl_support_loss(aux["support_main"], aux["support_aux"],
                                                    batch["support_masks"][:, 0], lc["aux_weight"],
                                                    lc["fss_fg_weight"])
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
    return loss, m


def baseline_loss(kind: str) -> Callable:
    """GG-CNN / GR-ConvNet: the per-map `kind` loss ('mse' / 'smooth_l1') against GG-CNN's maps."""
    def loss(run: Runner, batch: dict, lc: dict) -> tuple[jnp.ndarray, dict]:
        (name,) = run.models
        x = baseline_inputs(batch["query_depth_mm"], batch["query_rgb"], name)
        maps = resize_grasp_maps(run(name, x), x.shape[1:3])
        return losses.grasp_map_loss(maps, losses.grasp_map_targets(batch), kind)
    return loss


def _head_maps(run: Runner, batch: dict, with_fss: bool) -> dict:
    fss_logits = _fss_logits(run, batch, with_aux=False)[0] if with_fss else None
    return run.heads(normalize_depth(batch["query_depth_mm"].astype(jnp.float32))[..., None], fss_logits)


def backbone_stage_loss(run: Runner, batch: dict, lc: dict) -> tuple[jnp.ndarray, dict]:
    back = _head_maps(run, batch, with_fss=False)["backbone"]
    loss = losses.backbone_loss(back, batch["grasp"])
    return loss, {"acc": jnp.mean((jnp.argmax(back, -1) == (batch["grasp"] > 0)).astype(jnp.float32))}


# head -> (upstream's background bin, its loss.* class-weight key, the weight vectors that key names)
BIN_HEADS = {"angle": (ANGLE_BACKGROUND_BIN, "angle_weights", {}),
             "width": (WIDTH_BACKGROUND_BIN, "width_bin_weights", losses.WIDTH_BIN_WEIGHTS)}


def grasp_loss(bin_heads: tuple[str, ...], quality: bool = False, backbone: bool = False) -> Callable:
    """The sum of the bins CE of `bin_heads`, the quality loss and the backbone CE (those asked for)."""
    def loss(run: Runner, batch: dict, lc: dict) -> tuple[jnp.ndarray, dict]:
        maps = _head_maps(run, batch, with_fss=quality)
        grasp, m = batch["grasp"], {}
        total = jnp.float32(0.0)
        for head in bin_heads:
            bg_bin, w_key, named = BIN_HEADS[head]
            logits = maps[head]
            weights = losses.bin_class_weights(lc[w_key], logits.shape[-1], named)
            ce = losses.bins_loss(logits, batch[head], grasp, weights, bg_bin if lc["background_bins"] else None)
            on = grasp > 0
            hit = (jnp.argmax(logits, -1) == batch[head]) & on
            m[f"{head}_ce"] = ce
            m[f"{head}_acc"] = jnp.sum(hit) / jnp.maximum(jnp.sum(on), 1)
            total = total + ce
        if quality:
            kind = lc["quality_loss"]
            q = losses.quality_loss(maps["quality"], batch["quality"], lc["quality_pos_weight"], kind)
            m["quality_l1" if kind == "smooth_l1" else "quality_ce"] = q
            total = total + q
        if backbone:
            total = total + losses.backbone_loss(maps["backbone"], grasp)
        return total, m
    return loss


# ----------------------------------------------------------------------------------------------------
# the records


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    modules: tuple[str, ...]  # built, initialised and checkpointed by the stage
    loss: Callable  # (Runner, batch, loss settings) -> (loss, metrics)
    classes: Callable = any_class  # class rule (folds, fold, quality_classes) -> {'train'/'val': (classes, exclude)}
    needs_supports: bool = False  # episodes carry supports (and seeds) for the few-shot module
    continuous_grasp: bool = False  # episodes carry 'angle_rad' / 'width_mm' (GG-CNN's map targets)
    grasp_maps: bool = True  # episodes carry the query's depth and grasp maps (the few-shot loss reads neither)

    @property
    def class_agnostic(self) -> bool:
        return self.classes is any_class

    def episode_spec(self, config, split: str, train: bool) -> EpisodeSpec:
        """The episodes of `split` for this stage under `config` (training or validation)."""
        d = config.data
        classes, exclude = self.classes([tuple(f) for f in d.folds], d.fold, d.quality_classes)["train" if train else "val"]
        if d.classes is not None and train:
            classes = tuple(d.classes)
        return EpisodeSpec(
            split=split, batch_size=config.train.batch_size, image_size=d.image_size, crop_size=d.crop_size,
            shots=d.shots, classes=None if classes is None else tuple(classes),
            exclude_classes=tuple(exclude) + tuple(d.exclude_classes), class_agnostic=self.class_agnostic,
            with_supports=self.needs_supports, seeds=config.model.fss_name in HOST_SEEDS, max_sp=d.max_sp,
            augment=train and d.augment, depth_span_mm=d.depth_span_mm, seed=config.seed + (0 if train else 1),
            min_support_frames=d.min_support_frames, continuous_grasp=self.continuous_grasp,
            scenes=tuple(d.train_scenes) if train and d.train_scenes is not None else None,
            frame_list=d.frame_list if train else d.val_frame_list,
            views_per_scene=d.train_views_per_scene if train else d.val_views_per_scene,
            query_scale_rotate=bool(d.query_scale_rotate), view="crop" if train else d.val_view,
            grasp_maps=self.grasp_maps)


STAGES: dict[str, Stage] = {s.name: s for s in (
    Stage("fss", ("fss",), few_shot_loss, few_shot_classes, needs_supports=True, grasp_maps=False),
    Stage("backbone", ("backbone",), backbone_stage_loss),
    Stage("angle", ("backbone", "angle"), grasp_loss(("angle",))),
    Stage("width", ("backbone", "width"), grasp_loss(("width",))),
    Stage("quality", ("fss", "backbone", "quality"), grasp_loss((), quality=True), grasp_target_classes,
          needs_supports=True),
    Stage("joint", FSGNET_MODULES, grasp_loss(("angle", "width"), quality=True, backbone=True), grasp_target_classes,
          needs_supports=True),
    # GR-ConvNet upstream trains with smooth L1, GG-CNN with MSE
    Stage("ggcnn", ("ggcnn",), baseline_loss("mse"), continuous_grasp=True),
    Stage("grconvnet", ("grconvnet",), baseline_loss("smooth_l1"), continuous_grasp=True),
)}


def get_stage(name: str) -> Stage:
    if name not in STAGES:
        raise ValueError(f"unknown stage {name!r}; known stages: {', '.join(STAGES)}")
    return STAGES[name]


def stage_loss(stage: Stage, models: dict, variables: dict, batch: dict, rng, train_modules: set,
               lc: dict) -> tuple[jnp.ndarray, dict, dict]:
    """(loss, metrics, new batch stats per trained module) of one batch."""
    run = Runner(models, variables, train_modules, rng)
    loss, metrics = stage.loss(run, batch, lc)
    return loss, metrics, run.batch_stats
