"""Training of the class-agnostic Table II baselines, GG-CNN (depth) and GR-ConvNet (RGB-D), on our data.

    fsg-jax train-baseline --config experiments/ggcnn.py:quick --workdir runs/ggcnn_quick

The same data, sampler, optimizer, checkpoint layout and resumption as the staged trainer
(`fsg_jax.train.trainer`): the config is a class-agnostic ``backbone``-stage config with
``config.baseline = 'ggcnn' | 'grconvnet'`` and ``config.model.<baseline>`` overrides; the work dir holds
``config.json``, ``metrics.jsonl``, ``ckpt/<step>`` and ``best/<step>`` with the module under its own name,
so `fsg_jax.eval.evaluate.load_modules` reads it like any stage.

Targets (GG-CNN's, from our maps at the model view): pos = 1 on grasp pixels (owner > 0), 0 elsewhere;
cos 2θ / sin 2θ of the angle bin's centre and width = width bin centre / 150 mm on grasp pixels, 0
elsewhere. Loss: MSE of each head (GG-CNN); GR-ConvNet upstream uses smooth L1, so it does here. Inputs:
GG-CNN gets `normalize_depth_ggcnn` depth; GR-ConvNet [depth, RGB / 255 - 0.5]. Outputs are resized
(bilinear) to the input size before the loss and at evaluation (GG-CNN's transposed convolutions give
other sizes for inputs other than 300 px).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np

BASELINES = ("ggcnn", "grconvnet")
WIDTH_SCALE_MM = 150.0


def baseline_inputs(jnp, depth_mm, rgb, name: str):
    from fsg_jax.models.ggcnn import normalize_depth_ggcnn

    d = normalize_depth_ggcnn(depth_mm)[..., None]
    if name == "grconvnet":
        return jnp.concatenate([d, rgb.astype(jnp.float32) / 255.0 - 0.5], -1)
    return d


def baseline_targets(jnp, batch):
    from fsg_jax.inference import angle_bin_centres, width_bin_centres_mm

    on = (batch["grasp"] > 0).astype(jnp.float32)
    theta = angle_bin_centres(18)[batch["angle"].astype(jnp.int32)]
    width = width_bin_centres_mm(15)[jnp.clip(batch["width"].astype(jnp.int32), 0, 14)] / WIDTH_SCALE_MM
    return {"pos": on, "cos": jnp.cos(2 * theta) * on, "sin": jnp.sin(2 * theta) * on, "width": width * on}


def resize_heads(jax, out, hw):
    return {k: jax.image.resize(v.astype("float32"), (v.shape[0], *hw, v.shape[-1]), "bilinear")[..., 0]
            for k, v in out.items()}


def train_baseline(config, workdir: str, progress: bool = True, stop_after: int | None = None) -> dict:
    import jax
    import jax.numpy as jnp
    import optax

    from fsg_jax.data.episodes import BatchLoader
    from fsg_jax.models import build
    from fsg_jax.train import checkpoint as ckpt
    from fsg_jax.train import trainer
    from fsg_jax.train.stages import get_stage

    name = config.get("baseline")
    if name not in BASELINES:
        raise ValueError(f"config.baseline must be one of {BASELINES}, got {name!r}")
    tc = config.train
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "config.json"), "w") as f:
        f.write(config.to_json_best_effort(indent=2, sort_keys=True))
    model = build(name, **dict(config.model.get(name) or {}))
    size = config.data.image_size
    x0 = baseline_inputs(jnp, jnp.zeros((1, size, size)), jnp.zeros((1, size, size, 3)), name)
    variables = jax.tree.map(np.asarray, dict(jax.jit(lambda k, x: model.init(k, x, train=False))(
        jax.random.PRNGKey(config.seed), x0)))
    tx = trainer.make_optimizer(config.optimizer, int(tc.num_steps))
    mngr = ckpt.manager(os.path.join(workdir, "ckpt"), tc.max_to_keep)
    best_mngr = ckpt.manager(os.path.join(workdir, "best"), 1, items=("params", "meta"))
    meta_model = json.loads(config.model.to_json_best_effort())
    start, best = 0, math.inf
    opt_state = tx.init(variables["params"])
    if mngr.latest_step() is not None:
        r = ckpt.restore(mngr)
        if r["meta"].get("stage") != name:
            raise ValueError(f"{workdir} holds a checkpoint of {r['meta'].get('stage')!r}, not {name!r}")
        variables = {**variables, **r["params"][name]}
        opt_state = ckpt.rebuild_opt_state(opt_state, r["opt_state"])
        start, best = r["step"], r["meta"].get("best", math.inf)
        print(f"resumed {name} from {workdir}/ckpt at step {start}", file=sys.stderr)
    loss_kind = "smooth_l1" if name == "grconvnet" else "mse"

    def loss_fn(params, other, batch, train):
        x = baseline_inputs(jnp, batch["query_depth_mm"], batch["query_rgb"], name)
        v = {"params": params, **other}
        if train and "batch_stats" in other:
            out, upd = model.apply(v, x, train=True, mutable=["batch_stats"])
        else:
            out, upd = model.apply(v, x, train=False), {}
        out = resize_heads(jax, out, x.shape[1:3])
        tgt = baseline_targets(jnp, batch)
        per = {}
        for k in out:
            d = out[k] - tgt[k]
            ad = jnp.abs(d)  # smooth L1 (torch's, beta 1) or squared error
            per[k] = jnp.mean(jnp.where(ad < 1.0, 0.5 * d * d, ad - 0.5)) if loss_kind == "smooth_l1" else jnp.mean(d * d)
        loss = sum(per.values())
        return loss, ({f"{k}_loss": v for k, v in per.items()}, upd)

    @jax.jit
    def step(params, other, opt, batch):
        (loss, (m, upd)), g = jax.value_and_grad(loss_fn, has_aux=True)(params, other, batch, True)
        updates, opt = tx.update(g, opt, params)
        params = optax.apply_updates(params, updates)
        if upd.get("batch_stats"):
            other = {**other, "batch_stats": upd["batch_stats"]}
        return params, other, opt, {**m, "loss": loss}

    @jax.jit
    def eval_step(params, other, batch):
        loss, (m, _) = loss_fn(params, other, batch, False)
        return {**m, "loss": loss}

    ds = trainer.open_dataset(config)
    stage = get_stage("backbone")  # class-agnostic frames, no supports
    sampler = trainer.make_sampler(ds, config, stage, config.data.train_split, train=True)
    val_sampler = trainer.make_sampler(ds, config, stage, config.data.val_split, train=False) if tc.val_every else None
    loader = BatchLoader(sampler, start, workers=config.data.workers, prefetch=config.data.prefetch)
    keys = ("query_rgb", "query_depth_mm", "grasp", "angle", "width")
    params = variables["params"]
    other = {k: v for k, v in variables.items() if k != "params"}
    writer = trainer.MetricsWriter(workdir, start)

    def meta(s, extra=None):
        return {"step": int(s), "stage": name, "model": meta_model, "best": best, **(extra or {})}

    from tqdm import tqdm

    bar = tqdm(total=int(tc.num_steps), initial=start, desc=name, disable=not progress, dynamic_ncols=True)
    s, ran, last = start, 0, {}
    try:
        while s < int(tc.num_steps):
            b = next(loader)
            params, other, opt_state, m = step(params, other, opt_state, {k: b[k] for k in keys})
            m = {k: float(v) for k, v in jax.device_get(m).items()}
            if not np.isfinite(m["loss"]):
                raise FloatingPointError(f"non-finite {name} loss at step {s + 1}")
            s, ran, last = s + 1, ran + 1, m
            bar.set_postfix(loss=f"{m['loss']:.4f}")
            bar.update(1)
            if s % tc.log_every == 0 or s == tc.num_steps:
                writer.write(s, "train", m)
            if val_sampler is not None and (s % tc.val_every == 0 or s == tc.num_steps):
                acc = []
                for vs in range(min(tc.val_steps, val_sampler.steps_per_epoch)):
                    vb = val_sampler.batch(0, vs)
                    acc.append(float(eval_step(params, other, {k: vb[k] for k in keys})["loss"]))
                val = {"loss": float(np.mean(acc))}
                writer.write(s, "val", val)
                if val["loss"] < best:
                    best = val["loss"]
                    ckpt.save(best_mngr, s, {name: jax.device_get({"params": params, **other})}, meta(s, {"val": val}))
            if s % tc.ckpt_every == 0 or s == tc.num_steps:
                ckpt.save(mngr, s, {name: jax.device_get({"params": params, **other})}, meta(s),
                          jax.device_get(opt_state))
            if stop_after is not None and ran >= stop_after:
                break
    finally:
        bar.close()
        loader.close()
        writer.close()
        mngr.close()
        best_mngr.close()
    return {"step": s, "vars": {name: jax.device_get({"params": params, **other})}, "last_metrics": last}


ACCEPTS_CONFIG_OVERRIDES = True  # fsg_jax.cli passes --config.key=value items as args.overrides


def add_arguments(parser) -> None:
    parser.add_argument("--config", required=True, help="experiments/ggcnn.py[:quick] or grconvnet.py[:quick]")
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    from fsg_jax.train.config import load_config

    config = load_config(args.config, getattr(args, "overrides", []))
    t = time.perf_counter()
    r = train_baseline(config, args.workdir, progress=not args.no_progress)
    print(f"{config.baseline}: step {r['step']}, loss {r['last_metrics'].get('loss', float('nan')):.4f} "
          f"({time.perf_counter() - t:.0f} s)")
    return 0
