"""The staged trainer: one jitted step per stage, frozen sub-trees as a separate argument, orbax checkpoints.

    fsg-jax train --config experiments/backbone.py:quick --workdir W [--config.key=value ...]

`train(config, workdir)` is the whole process, reading only the config and the stage's record
(`fsg_jax.train.stages`): the work dir (`open_workdir`), the episodes (`make_sampler`), the modules and
their variables (`build_models`, `init_variables`; resume > config.init paths > random: `resume`,
`load_init`), the trainable / frozen partition of ``train.frozen`` (`freeze`), the optimizer over the
trainable leaves only (`make_optimizer`), the devices (`place`), the jitted train / eval steps
(`make_steps`) and the loop with logging, validation, checkpoints and the NaN guard (`loop`).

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

import contextlib
import json
import math
import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm import tqdm

from fsg_jax.data.dataset import OfflineDataset
from fsg_jax.data.episodes import EpisodeSampler
from fsg_jax.data.loader import BatchLoader
from fsg_jax.data.output_files import atomic_path, check_replaceable, hold_lock
from fsg_jax.models import build, example_inputs
from fsg_jax.models import variables as variables_layout
from fsg_jax.train import checkpoint as ckpt
from fsg_jax.train import distributed, partition, run_guards
from fsg_jax.train.config import check_pretrained, validate_config
from fsg_jax.train.stages import (DEVICE_KEYS, FSS_TRUNK, Stage, get_stage, mark_frozen_trunk,
                                  module_index, stage_loss)
from fsg_jax.xla_options import FAST_COMPILE, RUN_FAST

# ----------------------------------------------------------------------------------------------------
# models


def build_models(config, stage: Stage) -> dict:
    """{module: Linen module} of the stage, each built from its ``config.model`` section, computing in
    ``config.train.compute_dtype`` (the modules' `dtype`; their parameters and statistics stay float32)."""
    mc, dtype = config.model, config.train.compute_dtype
    return {name: build(mc.fss_name if name == "fss" else name, **dict(mc[name]), dtype=dtype)
            for name in stage.modules}


def init_variables(models: dict, config, abstract: bool = False) -> dict:
    """Random variables of every module, from fold_in(PRNGKey(seed), module index), in the one layout
    ``{collection: {module: ...}}`` (`fsg_jax.models.variables`); with `abstract`, their shapes only
    (`jax.eval_shape`: nothing is computed)."""
    key = jax.random.PRNGKey(config.seed)
    d = config.data
    out: dict = {}
    for name, model in models.items():
        k = jax.random.fold_in(key, module_index(name))
        init = lambda k, *x, model=model: model.init(k, *x, train=False)  # noqa: E731
        inputs = example_inputs(name, model, d.image_size, d.shots, d.max_sp)
        if abstract:
            v = jax.eval_shape(init, k, *inputs)
        else:
            v = jax.tree.map(np.asarray, jax.jit(init, compiler_options=FAST_COMPILE)(k, *inputs))
        out = variables_layout.with_module(out, name, {c: dict(t) for c, t in v.items()})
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
    """{module: tree of bools}: True on every leaf outside the few-shot trunk (`stages.FSS_TRUNK`)."""
    trunk = re.compile(FSS_TRUNK)
    return {m: jax.tree_util.tree_map_with_path(
        lambda path, _, m=m: not trunk.search("/".join([m, *(str(getattr(k, "key", k)) for k in path)])), t)
        for m, t in params.items()}


def make_optimizer(oc, total_steps: int) -> optax.GradientTransformation:
    """Adam (grasp stages) or SGD + momentum (fss), from a validated ``config.optimizer``. Weight decay is
    PyTorch's coupled L2 by default (`torch.optim.Adam(weight_decay=...)` / `SGD(weight_decay=...)` add
    wd * param to the gradient before the moments), which is what upstream trained with; ``decoupled=True``
    gives AdamW instead."""
    lr = poly_schedule(oc.lr, total_steps, oc.power) if oc.schedule == "poly" else optax.constant_schedule(oc.lr)
    if oc.name == "adam" and oc.decoupled:
        tx = optax.adamw(lr, weight_decay=oc.weight_decay)
    elif oc.name == "adam":
        tx = optax.chain(optax.add_decayed_weights(oc.weight_decay), optax.scale_by_adam(),
                         optax.scale_by_learning_rate(lr))
    else:  # sgd
        tx = optax.chain(optax.add_decayed_weights(oc.weight_decay), optax.sgd(lr, momentum=oc.momentum or None))
    if oc.head_lr_mult != 1.0:  # ASGNet's x10 lr on the new layers: a final scale of their (linear in lr) updates
        tx = optax.chain(tx, optax.masked(optax.scale(float(oc.head_lr_mult)), head_mask))
    if oc.clip_norm is None:  # upstream: no clipping
        return tx
    return optax.chain(optax.clip_by_global_norm(float(oc.clip_norm)), tx)


# ----------------------------------------------------------------------------------------------------
# jitted steps


def loss_config(config) -> dict:
    """``config.loss`` as the loss functions' settings (hashable: tuples, floats)."""
    lc = config.loss
    opt = lambda v: None if v is None else float(v)  # noqa: E731
    return {"aux_weight": float(lc.aux_weight), "background_bins": bool(lc.background_bins),
            "angle_weights": None if lc.angle_weights is None else tuple(lc.angle_weights),
            "width_bin_weights": lc.width_bin_weights if isinstance(lc.width_bin_weights, str)
            else tuple(lc.width_bin_weights),
            "fss_fg_weight": opt(lc.fss_fg_weight), "quality_pos_weight": opt(lc.quality_pos_weight),
            "quality_loss": str(lc.quality_loss)}


def make_steps(stage: Stage, models: dict, tx, train_modules: set, lcfg: dict, seed: int,
               fast_compile: bool = False):
    """(train_step, eval_step), both jitted; train_step donates its state."""
    base = jax.random.PRNGKey(seed)

    def train_step(state, frozen, batch):
        rng = jax.random.fold_in(base, state["step"])

        def loss_fn(params):
            variables = partition.merge(partition.with_params(state["vars"], params), frozen)
            loss, metrics, stats = stage_loss(stage, models, variables, batch, rng, train_modules, lcfg)
            return loss, (metrics, stats)

        params = partition.params_of(state["vars"])
        (loss, (metrics, stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt = tx.update(grads, state["opt"], params)
        new_vars = partition.with_params(state["vars"], optax.apply_updates(params, updates))
        # updated running averages of the trainable modules' trainable BN leaves
        new_vars = partition.with_batch_stats(new_vars, stats)
        gnorm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm) & jnp.isfinite(optax.tree.norm(partition.params_of(new_vars)))
        metrics = {**metrics, "loss": loss, "grad_norm": gnorm, "finite": finite}
        return {"vars": new_vars, "opt": opt, "step": state["step"] + 1}, metrics

    def eval_step(state_vars, frozen, batch):
        variables = partition.merge(state_vars, frozen)
        loss, metrics, _ = stage_loss(stage, models, variables, batch, base, set(), lcfg)
        return {**metrics, "loss": loss}

    opts = FAST_COMPILE if fast_compile else RUN_FAST
    return (jax.jit(train_step, donate_argnums=(0,), compiler_options=opts),
            jax.jit(eval_step, compiler_options=opts))


# ----------------------------------------------------------------------------------------------------
# data


HIGHER_IS_BETTER = ("iou", "miou", "acc")  # train.best_metric values maximised; any other (loss, ce, ...) minimised


def make_sampler(ds, config, stage: Stage, split: str, train: bool) -> EpisodeSampler:
    return EpisodeSampler(ds, stage.episode_spec(config, split, train))


def open_dataset(path: str) -> OfflineDataset:
    if not path:
        raise ValueError("config.data.path is empty: point it at an offline dataset (fsg-jax convert --out ...)")
    return OfflineDataset(path)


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
    """JSONL lines {'step', 'split', ...scalars} in W/metrics.jsonl, the source of truth (appends; a resumed
    run drops the lines past its restored step first, so the file describes one uninterrupted run), and the
    same scalars as TensorBoard events in W/tensorboard (`tensorboard --logdir runs`)."""

    def __init__(self, workdir: str, resume_step: int):
        self.path = os.path.join(workdir, "metrics.jsonl")
        if os.path.exists(self.path):
            keep = [ln for ln in open(self.path) if ln.strip() and json.loads(ln)["step"] <= resume_step]
            with open(self.path, "w") as f:
                f.writelines(keep)
        self.f = open(self.path, "a")
        self.tb = run_guards.TensorBoardScalars(workdir, purge_step=resume_step + 1 if resume_step else None)

    def write(self, step: int, split: str, metrics: dict) -> None:
        scalars = {k: float(v) for k, v in metrics.items()}
        self.f.write(json.dumps({"step": int(step), "split": split, **scalars}) + "\n")
        self.f.flush()
        self.tb.write(step, split, scalars)

    def close(self):
        self.f.close()
        self.tb.close()


def parameter_overview(variables: dict, mask: dict) -> str:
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
    """Metrics of the first `steps` validation batches: epoch 0 of `sampler`, then its epochs 1, 2, ... where
    `steps` exceeds one pass (ASGNet's loader repeats until its 2,000 episodes)."""
    acc: dict = {}
    n = sampler.steps_per_epoch
    for b in range(steps):
        m = jax.device_get(eval_step(state_vars, frozen, device_batch(sampler.batch(b // n, b % n), sharding)))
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


WORKDIR_MARKERS = ("config.json", "ckpt", "best", "metrics.jsonl")  # what makes a folder a work dir of ours
HOST_ONLY_KEYS = ("data.workers", "data.prefetch", "data.worker_kind")  # how fast batches are made, not which: free to change
RECORDED_KEYS = ("data_summary",)  # what the trainer adds to config.json (not a config key)


def open_workdir(config, workdir: str, allow_changes: bool = False):
    """Checks `workdir` (new, empty or a work dir of ours) and writes its config.json (process 0). A run
    that resumes a checkpoint keeps the recorded config.json: changed values are refused, naming each key,
    unless `allow_changes`, which appends them to W/config_history.jsonl. Returns (primary, log)."""
    primary = distributed.is_primary()  # with several processes only process 0 writes the shared files
    log = (lambda m: print(m, file=sys.stderr)) if primary else (lambda m: None)
    os.makedirs(workdir, exist_ok=True)
    path, ckpt_dir = os.path.join(workdir, "config.json"), os.path.join(workdir, "ckpt")
    if os.path.isfile(path) and ckpt.has_checkpoint(ckpt_dir):
        recorded = ckpt.read_workdir_config(workdir)
        if recorded.get("stage") != config.stage:  # another stage's work dir: not a resume at all
            raise ValueError(f"{workdir} holds a checkpoint of stage {recorded.get('stage')!r}, not "
                             f"{config.stage!r}: use another --workdir")
        changes = run_guards.config_changes(recorded, json.loads(config.to_json_best_effort()),
                                            HOST_ONLY_KEYS + RECORDED_KEYS)
        if changes and not allow_changes:
            raise ValueError(f"{workdir} resumes a run made with other config values: "
                             f"{run_guards.describe_changes(changes)}; give the recorded values, another "
                             "--workdir, or --allow-config-changes (kept in the work dir's config_history.jsonl)")
        if changes and primary:
            step = max((int(n) for n in os.listdir(ckpt_dir) if n.isdigit()), default=0)
            history = run_guards.append_history(workdir, step, changes)
            log(f"resuming with changed config values ({run_guards.describe_changes(changes)}), recorded in "
                f"{history}; config.json keeps the original")
        return primary, log
    if primary:
        with open(path, "w") as f:
            f.write(config.to_json_best_effort(indent=2, sort_keys=True))
    return primary, log


def validation_plan(tc, sampler, val_sampler) -> dict | None:
    """{'every_steps', 'batches', 'episodes'} of the validation, None without one: every
    ``train.val_every_epochs`` x the training epoch's steps (else every ``train.val_every`` steps) and after
    the last step, on ``train.val_steps`` batches from the validation epoch 0 on (None = one pass; more than
    one pass goes on into epochs 1, 2, ...), so every validation sees the same episodes."""
    if val_sampler is None:
        return None
    every = (sampler.steps_per_epoch * int(tc.val_every_epochs) if tc.val_every_epochs is not None
             else int(tc.val_every))
    n = val_sampler.steps_per_epoch
    batches = n if tc.val_steps is None else int(tc.val_steps)
    return {"every_steps": every, "batches": batches, "episodes": batches * int(tc.batch_size)}


def record_data_summary(workdir: str, sampler, val_sampler, primary: bool, log, val_plan: dict | None = None) -> dict:
    """{'train' / 'val': {'query_frames', 'frames', 'steps_per_epoch'}}, the validation's also with its
    `validation_plan` ('every_steps', 'episodes'): printed, and kept in config.json as 'data_summary' (what an
    epoch and a validation mean for this run)."""
    summary = {name: {"query_frames": len(s.queries), "frames": s.frames_used, "steps_per_epoch": s.steps_per_epoch}
               for name, s in (("train", sampler), ("val", val_sampler)) if s is not None}
    if val_plan is not None:
        summary["val"].update(every_steps=val_plan["every_steps"], episodes=val_plan["episodes"])
    log("data: " + "; ".join(f"{k} {v['query_frames']} query frames of {v['frames']}, {v['steps_per_epoch']} steps "
                             "per epoch" for k, v in summary.items())
        + ("" if val_plan is None else f"; validation every {val_plan['every_steps']} steps on "
           f"{val_plan['episodes']} episodes"))
    recorded = (ckpt.read_workdir_config(workdir) or {}) if primary else {}
    if primary and recorded.get("data_summary") != summary:
        with atomic_path(os.path.join(workdir, "config.json")) as tmp, open(tmp, "w") as f:
            json.dump({**recorded, "data_summary": summary}, f, indent=2, sort_keys=True)
    return summary


def freeze(config, stage: Stage, variables: dict) -> tuple[dict, set]:
    """({flat path: frozen} from ``config.train.frozen``, the modules with a trainable leaf)."""
    mask = partition.frozen_mask(variables, config.train.frozen)
    train_modules = partition.trainable_modules(mask)
    if not train_modules:
        raise ValueError(f"config.train.frozen {list(config.train.frozen)} freezes every module of stage "
                         f"{stage.name!r} ({stage.modules})")
    return mask, train_modules


def count_steps(config, sampler, log) -> int:
    """``train.num_steps``, or ``train.num_epochs`` x the epoch's steps (upstream's unit)."""
    tc = config.train
    if tc.num_epochs is None:
        return int(tc.num_steps)
    total = int(tc.num_epochs) * sampler.steps_per_epoch
    log(f"{config.stage}: {tc.num_epochs} epochs x {sampler.steps_per_epoch} steps ({len(sampler.queries)} episodes "
        f"// batch {tc.batch_size}) = {total} steps")
    return total


def load_init(config, stage: Stage, variables: dict, log) -> dict:
    """`variables` with each ``config.init.<module>`` loaded (a work dir, or an import-weights dir)."""
    for name, path in config.init.items():
        if not path or name == "allow_random":
            continue
        loaded, meta = ckpt.load_module_variables(path, name)
        current = variables_layout.module_variables(variables, name)
        if name == "fss" and is_trunk_only(loaded, current):  # `import-weights --trunk-only`: ImageNet trunk
            loaded = {c: {**current.get(c, {}), **loaded.get(c, {})} for c in current}
            log(f"initialised the fss trunk (layer0..layer4) from {path}; its head starts random")
        ckpt.check_same_tree(current, loaded, f"config.init.{name}={path}")
        variables = variables_layout.with_module(variables, name, loaded)
        log(f"initialised {name} from {path} (stage {meta.get('stage', '?')}, step {meta.get('step', '?')})")
    return variables


def resume(workdir: str, stage: Stage, variables: dict, log) -> dict | None:
    """{'vars', 'step', 'best', 'opt_leaves'} of the newest readable checkpoint in `workdir`, or None."""
    if not ckpt.has_checkpoint(os.path.join(workdir, "ckpt")):
        return None
    r = ckpt.restore(os.path.join(workdir, "ckpt"), set_aside_broken=True)
    if r["meta"].get("stage") != stage.name:
        raise ValueError(f"{workdir} holds a checkpoint of stage {r['meta'].get('stage')!r}, not {stage.name!r}: "
                         "use another --workdir")
    ckpt.check_same_tree(variables, r["params"], f"{workdir}/ckpt/{r['step']}")
    log(f"resumed {stage.name} from {workdir}/ckpt at step {r['step']}")
    return {"vars": jax.tree.map(np.asarray, r["params"]), "step": r["step"], "best": r["meta"].get("best", math.inf),
            "opt_leaves": r["opt_state"]}


def place(tc, state: dict, frozen: dict, sampler, val_sampler):
    """(sharding of a batch, state, frozen, sampler, val_sampler) on the devices: with ``train.data_parallel``
    and several devices the batch is sharded over a 1-D mesh ('data') and the state replicated; with
    several processes each loads only its rows of every batch."""
    devices = jax.devices()  # every process's (== jax.local_devices() with one process)
    if jax.process_count() > 1:
        if not tc.data_parallel:
            raise ValueError(f"config.train.data_parallel is off but {jax.process_count()} processes were started")
        lo, hi = distributed.local_rows(tc.batch_size)  # this process loads rows [lo, hi) of every batch
        sampler = distributed.ProcessRows(sampler, lo, hi)
        if val_sampler is not None:
            val_sampler = distributed.ProcessRows(val_sampler, lo, hi)
    if not (tc.data_parallel and len(devices) > 1):
        return None, *jax.device_put((state, frozen)), sampler, val_sampler
    if tc.batch_size % len(devices):
        raise ValueError(f"config.train.batch_size {tc.batch_size} is not divisible by {len(devices)} devices")
    mesh = Mesh(np.array(devices), ("data",))
    state, frozen = jax.device_put((state, frozen), NamedSharding(mesh, P()))
    return NamedSharding(mesh, P("data")), state, frozen, sampler, val_sampler


def check_best_metric(best_key: str, stage: Stage, eval_step, state, frozen, val_sampler, sharding) -> None:
    """A wrong ``train.best_metric`` fails before the loop, not at the first validation."""
    shapes = jax.eval_shape(eval_step, state["vars"], frozen, device_batch(val_sampler.batch(0, 0), sharding))
    names = sorted(_summarise({k: [np.zeros(shapes[k].shape)] for k in shapes}))
    if best_key not in names:
        raise ValueError(f"config.train.best_metric {best_key!r} is not a validation metric of stage "
                         f"{stage.name!r} ({names})")


def loop(config, workdir: str, stage: Stage, steps, state: dict, frozen: dict, loader, val_sampler, sharding,
         span: tuple, best: float, primary: bool, progress: bool, val_plan: dict | None):
    """The training loop: steps `span` = (start, total, stop_after), logging, validation (`validation_plan`),
    best/ and ckpt/ checkpoints, the NaN guard. Returns (state, step, last train metrics, last validation
    metrics)."""
    tc, (train_step, eval_step), (start_step, total_steps, stop_after) = config.train, steps, span
    sign = -1.0 if tc.best_metric in HIGHER_IS_BETTER else 1.0  # `best` holds sign * metric: lower is better
    meta_model = json.loads(config.model.to_json_best_effort())
    writer = MetricsWriter(workdir, start_step) if primary else None

    def meta(step, extra=None):
        return {"step": int(step), "stage": stage.name, "model": meta_model, "best": best, **(extra or {})}

    def all_vars():
        return partition.merge(jax.device_get(state["vars"]), jax.device_get(frozen))

    # opened last, so that no error before the loop leaves orbax threads running at interpreter exit
    mngr = ckpt.manager(os.path.join(workdir, "ckpt"), tc.max_to_keep)
    best_mngr = ckpt.manager(os.path.join(workdir, "best"), 1, items=("params", "meta"))
    bar = tqdm(total=total_steps, initial=start_step, disable=not progress, desc=stage.name, dynamic_ncols=True)
    last, val, stopped = {}, {}, None
    step, ran, t0 = start_step, 0, time.perf_counter()
    try:
        with run_guards.StopOnSignal() as stop:  # SIGINT / SIGTERM: finish the step, save, stop
            while step < total_steps and stopped is None:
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
                if writer and (step % tc.log_every == 0 or step == total_steps):
                    writer.write(step, "train", {**last, "steps_per_s": rate})
                bar.set_postfix(loss=f"{last['loss']:.4f}", it_s=f"{rate:.2f}")
                bar.update(1)
                if val_sampler is not None and (step % val_plan["every_steps"] == 0 or step == total_steps):
                    val = _validate(eval_step, state["vars"], frozen, val_sampler, val_plan["batches"], sharding)
                    if writer:
                        writer.write(step, "val", val)
                    if sign * val[tc.best_metric] < best:
                        best = sign * val[tc.best_metric]
                        ckpt.save(best_mngr, step, all_vars(), meta(step, {"val": val}))
                stopped = stop.signum  # read once: a signal from here on is seen after the next step
                if step % tc.ckpt_every == 0 or step == total_steps or stopped is not None:
                    ckpt.save(mngr, step, all_vars(), meta(step), jax.device_get(state["opt"]))
                if stop_after is not None and ran >= stop_after:
                    break
    finally:
        bar.close()
        loader.close()
        if writer:
            writer.close()
        mngr.close()  # waits for the last save
        best_mngr.close()
    if stopped is not None:
        raise run_guards.Stopped(stopped, step, os.path.join(workdir, "ckpt", str(step)))
    return state, step, last, val


def train(config, workdir: str, stop_after: int | None = None, progress: bool = True, dataset=None,
          allow_changes: bool = False) -> dict:
    """Train `config.stage` in `workdir`; returns {'step', 'vars' (all modules), 'last_metrics', 'val', 'devices'}.

    `dataset` (default: the offline dataset at ``config.data.path``) is any object with the dataset's
    `example` / `frames` / `class_frames` (tests pass an in-memory one). `stop_after` ends the run after that
    many steps of *this* invocation (a simulated kill, for tests). `allow_changes`: resume a checkpoint with
    changed config values (recorded in W/config_history.jsonl). The work dir is locked for the run (one
    writer); SIGINT / SIGTERM save a checkpoint after the current step and raise `run_guards.Stopped`.
    """
    validate_config(config)  # every key's type and range, before anything is built
    check_pretrained(config, workdir)  # no frozen or pretrained-trunk module silently random
    check_replaceable(workdir, "--workdir", WORKDIR_MARKERS, resumable=True)  # before the lock creates it
    primary = distributed.is_primary()
    lock = hold_lock(workdir, f"fsg-jax train, stage {config.stage}") if primary else contextlib.nullcontext()
    with lock:
        return _train(config, workdir, stop_after, progress, dataset, allow_changes)


def _train(config, workdir: str, stop_after, progress: bool, dataset, allow_changes: bool) -> dict:
    # ---- work dir ----
    stage, tc = get_stage(config.stage), config.train
    primary, log = open_workdir(config, workdir, allow_changes)

    # ---- data first: a wrong path or class rule fails before anything is compiled ----
    ds = open_dataset(config.data.path) if dataset is None else dataset
    sampler = make_sampler(ds, config, stage, config.data.train_split, train=True)
    validates = bool(tc.val_every) or tc.val_every_epochs is not None
    val_sampler = make_sampler(ds, config, stage, config.data.val_split, train=False) if validates else None
    val_plan = validation_plan(tc, sampler, val_sampler)
    record_data_summary(workdir, sampler, val_sampler, primary, log, val_plan)

    # ---- models, trainable / frozen partition, optimizer, variables (resume > init paths > random) ----
    models = build_models(config, stage)
    variables = init_variables(models, config)
    mask, train_modules = freeze(config, stage, variables)
    models = mark_frozen_trunk(models, mask)  # a frozen fss trunk normalises on running averages
    total_steps = count_steps(config, sampler, log)
    tx = make_optimizer(config.optimizer, total_steps)
    resumed = resume(workdir, stage, variables, log)
    variables = resumed["vars"] if resumed else load_init(config, stage, variables, log)
    log(parameter_overview(variables, mask))
    train_vars, frozen = partition.split(variables, mask)
    opt_state = tx.init(partition.params_of(train_vars))
    if resumed:
        opt_state = ckpt.rebuild_opt_state(opt_state, resumed["opt_leaves"])
    start_step = resumed["step"] if resumed else 0
    state = {"vars": train_vars, "opt": opt_state, "step": jnp.asarray(start_step, jnp.int32)}

    # ---- devices, loader, jitted steps ----
    sharding, state, frozen, sampler, val_sampler = place(tc, state, frozen, sampler, val_sampler)
    loader = BatchLoader(sampler, start_step, workers=config.data.workers, prefetch=config.data.prefetch,
                         kind=config.data.worker_kind)
    train_step, eval_step = make_steps(stage, models, tx, train_modules, loss_config(config), config.seed,
                                       tc.fast_compile)
    if val_sampler is not None:
        check_best_metric(tc.best_metric, stage, eval_step, state, frozen, val_sampler, sharding)

    # ---- loop ----
    best = resumed["best"] if resumed else math.inf
    state, step, last, val = loop(config, workdir, stage, (train_step, eval_step), state, frozen, loader,
                                  val_sampler, sharding, (start_step, total_steps, stop_after), best,
                                  primary, progress and primary, val_plan)
    all_vars = partition.merge(jax.device_get(state["vars"]), jax.device_get(frozen))
    return {"step": step, "vars": all_vars, "last_metrics": last, "val": val,
            "devices": len(jax.devices()) if sharding is not None else 1}
