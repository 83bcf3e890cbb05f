"""The staged trainer: one jitted step per stage, frozen sub-trees as a separate argument, orbax checkpoints.

    fsg-jax train --config experiments/backbone.py:quick --workdir W [--config.key=value ...]

`train(config, workdir)` is the whole process, in banner sections: data, models and variables (init order
resume > config.init paths > random), partition (trainable / frozen, asserted to cover every leaf),
optimizer (trainable leaves only), jitted train / eval steps, the loop with logging, validation,
checkpoints and the NaN guard.

The jitted step is ``step(state, frozen, batch) -> (state, metrics)``: `state` = {'vars': trainable
variables, 'opt': optimizer state, 'step'} is donated; `frozen` (frozen variables) is an ordinary,
non-differentiated argument; the step's rng is ``fold_in(PRNGKey(seed), step)``.

Data parallel. With ``config.train.data_parallel`` (default on) and more than one device, the batch is
sharded over a 1-D mesh of `jax.devices()` (axis 'data') and the state is replicated; XLA's SPMD
partitioner inserts the gradient all-reduce (the global-batch semantics are those of one device, so
BatchNorm sees the global batch). Several processes (`fsg_jax.train.distributed`, started by
``fsg-jax train --coordinator HOST:PORT --num-processes N --process-id I``): the mesh spans every process's
devices; every process builds the same global batch order and loads only its rows, assembled with
``jax.make_array_from_process_local_data``; orbax writes each checkpoint once (its primary host, process 0,
writes the replicated arrays); only process 0 writes config.json, metrics.jsonl and the progress bar.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fsg_jax.data.output_files import check_output_dir
from fsg_jax.models import variables as variables_layout
from fsg_jax.train import checkpoint as ckpt
from fsg_jax.train import distributed, partition
from fsg_jax.train.config import check_pretrained, get_key, validate_config
from fsg_jax.train.stages import Stage, get_stage, mark_frozen_trunk, module_index, stage_loss
from fsg_jax.xla_options import FAST_COMPILE, RUN_FAST

# ----------------------------------------------------------------------------------------------------
# models


def build_models(config, stage: Stage) -> dict:
    from fsg_jax.models import build

    mc = config.model
    out = {}
    for name in stage.modules:
        overrides = dict(mc.get(name) or {})
        out[name] = build(mc.fss_name, **overrides) if name == "fss" else build(name, **overrides)
    return out


def dummy_inputs(name: str, size: int, shots: int, max_sp: int) -> tuple:
    z = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    if name == "fss":
        return (z(1, size, size, 3), z(1, shots, size, size, 3), jnp.zeros((1, shots, size, size), jnp.int32),
                jnp.zeros((1, shots, max_sp, 2), jnp.int32))
    if name == "backbone":
        return (z(1, size, size, 1),)
    if name in ("angle", "width"):
        return (z(1, size, size, 1), z(1, size, size, 2))
    if name in ("ggcnn", "grconvnet"):  # models.baseline_maps.baseline_inputs: depth, or [depth, RGB]
        return (z(1, size, size, 1 if name == "ggcnn" else 4),)
    return (z(1, size, size, 2), z(1, size, size, 2))


# Compiled functions shared by every `train` call of a process with the same settings (tests and
# benchmarks run several short trainings; JAX compile time dominates them on a CPU).
_CACHE: dict = {}


def _cached(key, make):
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def init_variables(models: dict, config) -> dict:
    """Random variables of every module, from fold_in(PRNGKey(seed), module index), in the one layout
    ``{collection: {module: ...}}`` (`fsg_jax.train.partition`)."""
    key = jax.random.PRNGKey(config.seed)
    d = config.data
    out: dict = {}
    for name, model in models.items():
        k = jax.random.fold_in(key, module_index(name))
        init = _cached(("init", repr(model)), lambda model=model: jax.jit(
            lambda k, *x: model.init(k, *x, train=False), compiler_options=FAST_COMPILE))
        v = init(k, *dummy_inputs(name, d.image_size, d.shots, d.max_sp))
        out = variables_layout.with_module(out, name, jax.tree.map(np.asarray, {c: dict(t) for c, t in v.items()}))
    return out


# ----------------------------------------------------------------------------------------------------
# optimizer


def poly_schedule(lr: float, total_steps: int, power: float):
    """ASGNet's poly: lr * (1 - it / max_it) ** power with it = step + 1 (upstream counts from 1)."""
    def schedule(step):
        frac = jnp.minimum((step + 1.0) / max(1, total_steps), 1.0)
        return lr * (1.0 - frac) ** power
    return schedule


def is_trunk_only(loaded: dict, current: dict) -> bool:
    """Whether `loaded` holds only the few-shot trunk's entries ('layer0'..'layer4') of `current`."""
    keys = {k for t in loaded.values() for k in t}
    return bool(keys) and all(k.startswith("layer") for k in keys) and any(
        not k.startswith("layer") for t in current.values() for k in t)


def head_mask(params: dict) -> dict:
    """{module: tree of bools}: True on every leaf outside the few-shot trunk (`fss/layer0`..`layer4`)."""
    trunk = [re.compile(p) for p in get_stage("fss").freeze_patterns]
    return {m: jax.tree_util.tree_map_with_path(
        lambda path, _, m=m: not any(r.search("/".join([m, *(str(getattr(k, "key", k)) for k in path)]))
                                     for r in trunk), t) for m, t in params.items()}


def make_optimizer(oc, total_steps: int) -> optax.GradientTransformation:
    """Adam (grasp stages) or SGD + momentum (fss). Weight decay is PyTorch's coupled L2 by default
    (`torch.optim.Adam(weight_decay=...)` / `SGD(weight_decay=...)` add wd * param to the gradient before
    the moments), which is what upstream trained with; ``decoupled=True`` gives AdamW instead."""
    lr = poly_schedule(oc.lr, total_steps, oc.power) if oc.schedule == "poly" else optax.constant_schedule(oc.lr)
    if oc.name == "adam":
        if oc.get("decoupled", False):
            tx = optax.adamw(lr, weight_decay=oc.weight_decay)
        else:
            tx = optax.chain(optax.add_decayed_weights(oc.weight_decay), optax.scale_by_adam(),
                             optax.scale_by_learning_rate(lr))
    elif oc.name == "sgd":
        tx = optax.chain(optax.add_decayed_weights(oc.weight_decay), optax.sgd(lr, momentum=oc.momentum or None))
    else:
        raise ValueError(f"config.optimizer.name must be 'adam' or 'sgd', got {oc.name!r}")
    mult = float(oc.get("head_lr_mult", 1.0))
    if mult != 1.0:  # ASGNet's x10 lr on the new layers: a final scale of their (linear in lr) updates
        tx = optax.chain(tx, optax.masked(optax.scale(mult), head_mask))
    clip = oc.get("clip_norm")
    if clip is None:  # upstream: no clipping
        return tx
    if not clip > 0:
        raise ValueError(f"config.optimizer.clip_norm must be > 0 or None, got {clip!r}")
    return optax.chain(optax.clip_by_global_norm(float(clip)), tx)


# ----------------------------------------------------------------------------------------------------
# jitted steps


def loss_config(config) -> dict:
    lc = config.loss
    return {"aux_weight": float(lc.aux_weight), "background_bins": bool(lc.background_bins),
            "angle_weights": None if lc.angle_weights is None else tuple(lc.angle_weights),
            "width_weights": None if lc.width_weights is None else tuple(lc.width_weights),
            "fss_fg_weight": None if lc.get("fss_fg_weight") is None else float(lc.fss_fg_weight),
            "quality_pos_weight": None if lc.get("quality_pos_weight") is None else float(lc.quality_pos_weight),
            "quality_loss": str(get_key(config, "loss.quality_loss"))}


def params_of_new(tree):
    return partition.params_of(tree)


def make_steps(stage: Stage, models: dict, tx, train_modules: set, lcfg: dict, seed: int,
               fast_compile: bool = False):
    """(train_step, eval_step), both jitted; train_step donates its state."""
    base = jax.random.PRNGKey(seed)

    def train_step(state, frozen, batch):
        rng = jax.random.fold_in(base, state["step"])

        def loss_fn(params):
            variables = partition.merge(partition.with_params(state["vars"], params), frozen)
            loss, metrics, stats = stage_loss(stage.name, models, variables, batch, rng, train_modules, lcfg)
            return loss, (metrics, stats)

        params = partition.params_of(state["vars"])
        (loss, (metrics, stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt = tx.update(grads, state["opt"], params)
        new_vars = partition.with_params(state["vars"], optax.apply_updates(params, updates))
        # updated running averages of the trainable modules' trainable BN leaves
        new_vars = partition.with_batch_stats(new_vars, stats)
        gnorm = optax.global_norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm) & jnp.isfinite(optax.global_norm(params_of_new(new_vars)))
        metrics = {**metrics, "loss": loss, "grad_norm": gnorm, "finite": finite}
        return {"vars": new_vars, "opt": opt, "step": state["step"] + 1}, metrics

    def eval_step(state_vars, frozen, batch):
        variables = partition.merge(state_vars, frozen)
        loss, metrics, _ = stage_loss(stage.name, models, variables, batch, base, set(), lcfg)
        return {**metrics, "loss": loss}

    opts = FAST_COMPILE if fast_compile else RUN_FAST
    return (jax.jit(train_step, donate_argnums=(0,), compiler_options=opts),
            jax.jit(eval_step, compiler_options=opts))


# ----------------------------------------------------------------------------------------------------
# data


HIGHER_IS_BETTER = ("iou", "miou", "acc")  # train.best_metric values maximised; any other (loss, ce, ...) minimised


def make_sampler(ds, config, stage: Stage, split: str, train: bool):
    from fsg_jax.data.episodes import CLASS_AGNOSTIC_STAGES, EpisodeSampler, EpisodeSpec, stage_classes

    d = config.data
    classes, exclude = stage_classes(stage.name, [tuple(f) for f in d.folds], d.fold,
                                     d.get("quality_classes") or "unused")["train" if train else "val"]
    if d.get("classes") is not None and train:
        classes = tuple(d.classes)
    exclude = tuple(exclude) + tuple(d.get("exclude_classes") or ())
    agnostic = stage.name in CLASS_AGNOSTIC_STAGES
    fss_name = config.model.fss_name
    spec = EpisodeSpec(
        split=split, batch_size=config.train.batch_size, image_size=d.image_size, crop_size=d.crop_size,
        shots=d.shots, classes=None if classes is None else tuple(classes), exclude_classes=exclude,
        class_agnostic=agnostic, with_supports=stage.needs_supports, seeds=fss_name == "asgnet", max_sp=d.max_sp,
        augment=train and d.augment, depth_span_mm=d.depth_span_mm, seed=config.seed + (0 if train else 1),
        min_support_frames=d.min_support_frames, continuous_grasp=stage.name in ("ggcnn", "grconvnet"),
        scenes=tuple(d.train_scenes) if train and d.get("train_scenes") is not None else None,
        query_scale_rotate=bool(get_key(config, "data.query_scale_rotate")))
    return EpisodeSampler(ds, spec)


def open_dataset(config):
    if config.data.get("toy", False):
        from fsg_jax.data.episodes import toy_dataset

        return toy_dataset(seed=config.data.get("toy_seed", 0), shape=tuple(config.data.toy_shape),
                           frames=dict(config.data.toy_frames))
    from fsg_jax.data.dataset import OfflineDataset

    if not config.data.path:
        raise ValueError("config.data.path is empty: point it at an offline dataset (fsg-jax convert --out ...)")
    return OfflineDataset(config.data.path)


DEVICE_KEYS = ("query_rgb", "query_depth_mm", "fss_label", "grasp", "angle", "width", "quality", "supports",
               "support_masks", "seeds", "target_id")


def device_batch(batch: dict, sharding=None) -> dict:
    """The model's keys of a batch, on the devices of `sharding`. With several processes `batch` holds this
    process's rows (`distributed.ProcessRows`) and the result is the global batch."""
    b = {k: v for k, v in batch.items() if k in DEVICE_KEYS}
    if sharding is not None and jax.process_count() > 1:
        return distributed.global_batch(b, sharding)
    return jax.device_put(b, sharding) if sharding is not None else b


# ----------------------------------------------------------------------------------------------------
# logging


class MetricsWriter:
    """JSONL lines {'step', 'split', ...scalars} in W/metrics.jsonl (appends; a resumed run drops the lines
    past its restored step first, so the file describes one uninterrupted run)."""

    def __init__(self, workdir: str, resume_step: int):
        self.path = os.path.join(workdir, "metrics.jsonl")
        if os.path.exists(self.path):
            keep = [ln for ln in open(self.path) if ln.strip() and json.loads(ln)["step"] <= resume_step]
            with open(self.path, "w") as f:
                f.writelines(keep)
        self.f = open(self.path, "a")

    def write(self, step: int, split: str, metrics: dict) -> None:
        row = {"step": int(step), "split": split, **{k: float(v) for k, v in metrics.items()}}
        self.f.write(json.dumps(row) + "\n")
        self.f.flush()

    def close(self):
        self.f.close()


def parameter_overview(variables: dict, mask: dict) -> str:
    from flax import traverse_util

    rows = ["module      trainable      frozen   (parameters incl. batch stats)"]
    flat = traverse_util.flatten_dict(variables)
    for m in variables_layout.modules_of(variables):
        t = sum(int(np.size(v)) for p, v in flat.items() if variables_layout.module_of(p) == m and not mask[p])
        f = sum(int(np.size(v)) for p, v in flat.items() if variables_layout.module_of(p) == m and mask[p])
        rows.append(f"{m:<10} {t:>10,} {f:>11,}")
    return "\n".join(rows)


# ----------------------------------------------------------------------------------------------------
# the process


def _validate(eval_step, state_vars, frozen, sampler, steps: int, sharding) -> dict:
    acc: dict = {}
    for s in range(min(steps, sampler.steps_per_epoch)):
        m = jax.device_get(eval_step(state_vars, frozen, device_batch(sampler.batch(0, s), sharding)))
        for k, v in m.items():
            acc.setdefault(k, []).append(np.asarray(v, np.float64) if k in CLASS_SUMS else float(v))
    return _summarise(acc)


CLASS_SUMS = ("class_inter", "class_union", "class_count")  # per-class vectors of the fss validation


def _summarise(acc: dict) -> dict:
    """Per-batch validation metrics {name: [values]} -> their means; inter / union sums become 'iou' (pooled
    over every episode) and the per-class sums 'miou': the mean, over the classes the episodes targeted, of
    each class's IoU (upstream ASGNet / PFENet's class mIoU, the FSS literature's criterion)."""
    out = {k: float(np.mean(v)) for k, v in acc.items() if k not in ("inter", "union", *CLASS_SUMS)}
    if "inter" in acc:
        out["iou"] = float(np.sum(acc["inter"]) / max(1.0, np.sum(acc["union"])))
    if "class_inter" in acc:
        inter, union, count = (np.sum(np.asarray(acc[k], np.float64).reshape(len(acc[k]), -1), 0) for k in CLASS_SUMS)
        seen = count > 0
        out["miou"] = float(np.mean(inter[seen] / np.maximum(union[seen], 1.0))) if seen.any() else 0.0
    return out


def train(config, workdir: str, stop_after: int | None = None, progress: bool = True) -> dict:
    """Train `config.stage` in `workdir`; returns {'step', 'vars' (all modules), 'last_metrics', 'val'}.

    `stop_after` ends the run after that many steps of *this* invocation (a simulated kill, for tests).
    """
    # ---- config and work dir ----
    validate_config(config)  # every key's type and range, before anything is built
    if not config.data.get("toy", False):  # the in-memory toy dataset is the tests'
        check_pretrained(config, workdir)  # no frozen or pretrained-trunk module silently random
    stage = get_stage(config.stage)
    tc = config.train
    check_output_dir(workdir, "--workdir")
    primary = distributed.is_primary()  # with several processes only process 0 writes the shared files
    progress = progress and primary
    log = (lambda m: print(m, file=sys.stderr)) if primary else (lambda m: None)
    os.makedirs(workdir, exist_ok=True)
    if primary:
        with open(os.path.join(workdir, "config.json"), "w") as f:
            f.write(config.to_json_best_effort(indent=2, sort_keys=True))

    # ---- data first: a wrong path or class rule fails before anything is compiled ----
    ds = open_dataset(config)
    sampler = make_sampler(ds, config, stage, config.data.train_split, train=True)
    val_sampler = make_sampler(ds, config, stage, config.data.val_split, train=False) if tc.val_every else None

    # ---- models, variables (resume > init paths > random) ----
    models = build_models(config, stage)
    variables = init_variables(models, config)
    trainable = tuple(tc.trainable) if tc.get("trainable") else stage.trainable
    frozen_modules = [m for m in stage.modules if m not in trainable]
    unknown = sorted(set(trainable) - set(stage.modules))
    if unknown:
        raise ValueError(f"config.train.trainable {unknown} are not modules of stage {stage.name!r} ({stage.modules})")
    patterns = (tuple(stage.freeze_patterns) if tc.get("freeze_trunk", True) else ()) + tuple(tc.freeze or ())
    mask = partition.frozen_mask(variables, frozen_modules, patterns)
    train_modules = partition.trainable_modules(mask)
    missing_train = sorted(set(trainable) - train_modules)
    if missing_train:
        raise ValueError(f"modules {missing_train} are declared trainable but every leaf is frozen")
    assert train_modules | set(frozen_modules) == set(stage.modules), "partition does not cover the stage"
    models = mark_frozen_trunk(models, mask)  # a frozen fss trunk normalises on running averages

    total_steps = int(tc.num_steps)
    epochs = get_key(config, "train.num_epochs")
    if epochs is not None:  # upstream's unit: epochs of the training split's episodes
        total_steps = int(epochs) * sampler.steps_per_epoch
        log(f"{stage.name}: {epochs} epochs x {sampler.steps_per_epoch} steps ({len(sampler.queries)} episodes // "
            f"batch {tc.batch_size}) = {total_steps} steps")
    tx = make_optimizer(config.optimizer, total_steps)
    meta_model = json.loads(config.model.to_json_best_effort())
    best_key = tc.get("best_metric") or "loss"
    sign = -1.0 if best_key in HIGHER_IS_BETTER else 1.0  # `best` holds sign * metric: lower is better
    start_step, best = 0, math.inf
    opt_leaves = None
    if ckpt.has_checkpoint(os.path.join(workdir, "ckpt")):  # resume from the newest readable one
        r = ckpt.restore(os.path.join(workdir, "ckpt"), set_aside_broken=True)
        if r["meta"].get("stage") != stage.name:
            raise ValueError(f"{workdir} holds a checkpoint of stage {r['meta'].get('stage')!r}, not {stage.name!r}: "
                             "use another --workdir")
        ckpt.check_same_tree(variables, r["params"], f"{workdir}/ckpt/{r['step']}")
        variables = jax.tree.map(np.asarray, r["params"])
        start_step, best, opt_leaves = r["step"], r["meta"].get("best", math.inf), r["opt_state"]
        log(f"resumed {stage.name} from {workdir}/ckpt at step {start_step}")
    else:
        for name, path in (config.get("init") or {}).items():
            if not path or name == "allow_random":
                continue
            if name not in models:
                raise ValueError(f"config.init.{name}: stage {stage.name!r} has no module {name!r} ({stage.modules})")
            loaded, meta = ckpt.load_module_variables(path, name)
            current = variables_layout.module_variables(variables, name)
            if name == "fss" and is_trunk_only(loaded, current):  # `import-weights --trunk-only`: ImageNet trunk
                loaded = {c: {**current.get(c, {}), **loaded.get(c, {})} for c in current}
                log(f"initialised the fss trunk (layer0..layer4) from {path}; its head starts random")
            ckpt.check_same_tree(current, loaded, f"config.init.{name}={path}")
            variables = variables_layout.with_module(variables, name, loaded)
            log(f"initialised {name} from {path} (stage {meta.get('stage', '?')}, step {meta.get('step', '?')})")
    log(parameter_overview(variables, mask))

    train_vars, frozen = partition.split(variables, mask)
    opt_state = tx.init(partition.params_of(train_vars))
    if opt_leaves is not None:
        opt_state = ckpt.rebuild_opt_state(opt_state, opt_leaves)
    state = {"vars": train_vars, "opt": opt_state, "step": jnp.asarray(start_step, jnp.int32)}

    # ---- devices ----
    sharding = None
    devices = jax.devices()  # every process's (== jax.local_devices() with one process)
    if jax.process_count() > 1:
        if not tc.data_parallel:
            raise ValueError(f"config.train.data_parallel is off but {jax.process_count()} processes were started")
        lo, hi = distributed.local_rows(tc.batch_size)  # this process loads rows [lo, hi) of every batch
        sampler = distributed.ProcessRows(sampler, lo, hi)
        if val_sampler is not None:
            val_sampler = distributed.ProcessRows(val_sampler, lo, hi)
    if tc.data_parallel and len(devices) > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

        if tc.batch_size % len(devices):
            raise ValueError(f"config.train.batch_size {tc.batch_size} is not divisible by {len(devices)} devices")
        mesh = Mesh(np.array(devices), ("data",))
        sharding = NamedSharding(mesh, P("data"))
        replicated = NamedSharding(mesh, P())
        state, frozen = jax.device_put((state, frozen), replicated)
    else:
        state, frozen = jax.device_put((state, frozen))

    # ---- data ----
    from fsg_jax.data.episodes import BatchLoader

    loader = BatchLoader(sampler, start_step, workers=config.data.workers, prefetch=config.data.prefetch)
    step_key = ("steps", stage.name, config.model.to_json_best_effort(), config.optimizer.to_json_best_effort(),
                total_steps, json.dumps(loss_config(config)), config.seed, tuple(sorted(train_modules)),
                tuple(sorted(p for p, fz in mask.items() if fz)), repr(sharding), bool(tc.fast_compile))
    train_step, eval_step = _cached(step_key, lambda: make_steps(stage, models, tx, train_modules,
                                                                 loss_config(config), config.seed,
                                                                 bool(tc.fast_compile)))
    if val_sampler is not None:  # a wrong train.best_metric fails now, not at the first validation
        shapes = jax.eval_shape(eval_step, state["vars"], frozen, device_batch(val_sampler.batch(0, 0), sharding))
        names = sorted(_summarise({k: [np.zeros(shapes[k].shape)] for k in shapes}))
        if best_key not in names:
            raise ValueError(f"config.train.best_metric {best_key!r} is not a validation metric of stage "
                             f"{stage.name!r} ({names})")
    writer = MetricsWriter(workdir, start_step) if primary else None

    def meta(step, extra=None):
        return {"step": int(step), "stage": stage.name, "model": meta_model, "best": best, **(extra or {})}

    def save(step):
        ckpt.save(mngr, step, partition.merge(jax.device_get(state["vars"]), jax.device_get(frozen)), meta(step),
                  jax.device_get(state["opt"]))

    # ---- loop ----
    from tqdm import tqdm

    # opened last, so that no error before the loop leaves orbax threads running at interpreter exit
    mngr = ckpt.manager(os.path.join(workdir, "ckpt"), tc.max_to_keep)
    best_mngr = ckpt.manager(os.path.join(workdir, "best"), 1, items=("params", "meta"))
    bar = tqdm(total=total_steps, initial=start_step, disable=not progress, desc=stage.name, dynamic_ncols=True)
    last, val = {}, {}
    step, ran, t0 = start_step, 0, time.perf_counter()
    try:
        while step < total_steps:
            batch = device_batch(next(loader), sharding)
            state, metrics = train_step(state, frozen, batch)
            metrics = jax.device_get(metrics)
            step += 1
            ran += 1
            if ran == 1:  # the first step compiles; throughput counts from the second
                t0 = time.perf_counter()
            if not bool(metrics["finite"]):
                raise FloatingPointError(
                    f"non-finite loss / gradient / parameters at step {step} of stage {stage.name} (loss "
                    f"{metrics['loss']}, grad norm {metrics['grad_norm']}); the state was not "
                    f"saved - the last good checkpoint in {workdir}/ckpt (step {mngr.latest_step()}) is kept")
            last = {k: float(v) for k, v in metrics.items() if k not in ("inter", "union", "finite", *CLASS_SUMS)}
            rate = (ran - 1) / max(1e-9, time.perf_counter() - t0)
            if step % tc.log_every == 0 or step == total_steps:
                if writer:
                    writer.write(step, "train", {**last, "steps_per_s": rate})
            bar.set_postfix(loss=f"{last['loss']:.4f}", it_s=f"{rate:.2f}")
            bar.update(1)
            if val_sampler is not None and (step % tc.val_every == 0 or step == total_steps):
                val = _validate(eval_step, state["vars"], frozen, val_sampler, tc.val_steps, sharding)
                if writer:
                    writer.write(step, "val", val)
                if sign * val[best_key] < best:
                    best = sign * val[best_key]
                    ckpt.save(best_mngr, step, partition.merge(jax.device_get(state["vars"]), jax.device_get(frozen)),
                              meta(step, {"val": val}))
            if step % tc.ckpt_every == 0 or step == total_steps:
                save(step)
            if stop_after is not None and ran >= stop_after:
                break
    finally:
        bar.close()
        loader.close()
        if writer:
            writer.close()
        mngr.close()
        best_mngr.close()
    all_vars = partition.merge(jax.device_get(state["vars"]), jax.device_get(frozen))
    return {"step": step, "vars": all_vars, "last_metrics": last, "val": val,
            "devices": len(devices) if sharding is not None else 1}
