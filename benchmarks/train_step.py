"""Steps/s and peak memory of each stage's jitted train step, vs the equivalent PyTorch step (if installed).

    python benchmarks/train_step.py [--paper] [--stages backbone,angle,width,quality,fss] [--steps 10]
                                    [--rounds 5] [--batch 4] [--json out.json]

Quick size (default): the `:quick` configs (97 px, small UNets, tiny ASGNet). `--paper`: the paper
setting (721 px crops, batch 4, upstream filters; very slow on a CPU). The batch is random data of the
right shapes, so the numbers measure the step, not the loader. The two frameworks' steps are timed in
alternating rounds (one untimed step, then steps/rounds timed steps of each per round), so that a shared
machine's slow phases hit both alike; steps/s are reported for the best and the median round.

The PyTorch step is what upstream's train.py does per batch for the same module and batch, but with the
frozen modules in eval mode (as ours): frozen forward under no_grad, trainable forward + loss + backward +
the config's optimizer step (`torch_optimizer`: Adam(lr, weight_decay) for the grasp stages). For quality
the frozen forward is the backbone and the few-shot module (ASGNet, `fsg_jax.testing.torch_fewshot.ASGNetRef`
at the config's trunk size, written like upstream with Python loops over episodes and shots), as in ours.
For fss it is the ASGNet fine-tune of ours: `ASGNetRef` at the JAX module's sizes with its trunk (layer0-layer4)
frozen, in eval mode under no_grad, and the head in training mode (10 SGC iterations, Dropout2d after the
reduction and in the classifiers); ImageNet-normalised RGB; loss = CE (ignore 255, the config's foreground
weight) + aux_weight x the mean CE of the per-bin auxiliary logits upsampled to the label size; SGD with
momentum and coupled weight decay on the poly schedule, gradients clipped where the config clips, over the
head parameters only. Both sides get the same random batch; its seeds are all zero, so every shot takes the
masked-average-pooling prototype (ours still runs its static-shape clustering and discards it).

The benchmark opts in to fsg_jax's glibc malloc settings at start (`fsg_jax.malloc_tuning.apply_if_enabled`;
importing fsg_jax never applies them). PyTorch is timed twice by default (`--torch-sides shared,process`):
in this process, under the same allocator as JAX (the headline), and in its own spawned process on glibc's
defaults, as upstream's train.py runs (`run(n)` is then one request over a pipe). `FSG_JAX_MALLOC_TUNING=0`
puts this process on glibc's defaults too.

Memory: device `memory_stats()['peak_bytes_in_use']` where the backend has it (GPU); on a CPU the
process's peak RSS (`ru_maxrss`), which includes everything loaded so far (so it only grows over a run).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fsg_jax import malloc_tuning  # noqa: E402  (main opts in, before JAX starts its threads)

GRASP_STAGES = ("backbone", "angle", "width", "quality")
TORCH_STAGES = GRASP_STAGES + ("fss",)  # the stages with a PyTorch step
SCHEDULE_STEPS = 10_000  # the optimizer schedule's length on both sides (poly decays over it)


def peak_memory_mb(device) -> float:
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        return stats["peak_bytes_in_use"] / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def random_batch(size: int, batch: int, shots: int, max_sp: int, rng) -> dict:
    return {
        "query_rgb": rng.integers(0, 255, (batch, size, size, 3)).astype(np.uint8),
        "query_depth_mm": rng.uniform(300, 700, (batch, size, size)).astype(np.float32),
        "fss_label": rng.integers(0, 2, (batch, size, size)).astype(np.uint8),
        "grasp": (rng.random((batch, size, size)) < 0.2).astype(np.uint8),
        "angle": rng.integers(0, 18, (batch, size, size)).astype(np.uint8),
        "width": rng.integers(0, 15, (batch, size, size)).astype(np.uint8),
        "quality": rng.random((batch, size, size)).astype(np.float32),
        "supports": rng.integers(0, 255, (batch, shots, size, size, 3)).astype(np.uint8),
        "support_masks": rng.integers(0, 2, (batch, shots, size, size)).astype(np.uint8),
        "seeds": np.zeros((batch, shots, max_sp, 2), np.int32),
    }


def stage_config(stage: str, paper: bool, batch: int):
    from fsg_jax.train.config import experiment_path, load_config

    c = load_config(experiment_path(("fss_asgnet" if stage == "fss" else stage) + (".py" if paper else ".py:quick")))
    c.train.batch_size = batch
    return c


def setup_jax(stage_name: str, config, seed: int = 0):
    """(metadata, run(n): n train steps, current loss) for our jitted step, compiled and warmed up."""
    import jax
    import jax.numpy as jnp

    from fsg_jax.train import partition, trainer
    from fsg_jax.train.stages import get_stage, mark_frozen_trunk

    stage = get_stage(stage_name)
    models = trainer.build_models(config, stage)
    variables = trainer.init_variables(models, config)
    mask = partition.frozen_mask(variables, config.train.frozen)
    train_modules = {p[0] for p, fz in mask.items() if not fz}
    models = mark_frozen_trunk(models, mask)  # as the trainer: the frozen trunk on running averages
    tv, frozen = partition.split(variables, mask)
    tx = trainer.make_optimizer(config.optimizer, SCHEDULE_STEPS)
    state = {"vars": tv, "opt": tx.init(partition.params_of(tv)), "step": jnp.int32(0)}
    step, _ = trainer.make_steps(stage, models, tx, train_modules, trainer.loss_config(config), seed)
    d = config.data
    batch = jax.device_put(random_batch(d.image_size, config.train.batch_size, d.shots, d.max_sp,
                                        np.random.default_rng(seed)))
    state, frozen = jax.device_put((state, frozen))
    t0 = time.perf_counter()
    state, m = step(state, frozen, batch)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    state, m = step(state, frozen, batch)
    box = {"state": state, "m": m}

    def run(n):
        st, mm = box["state"], box["m"]
        for _ in range(n):
            st, mm = step(st, frozen, batch)
        jax.block_until_ready((st, mm))
        box["state"], box["m"] = st, mm

    meta = {"first_step_s": compile_s, "peak_mb": peak_memory_mb(jax.devices()[0])}
    return meta, run, lambda: float(box["m"]["loss"])


def setup_torch(stage: str, config, seed: int = 0):
    """As `setup_jax` for the equivalent PyTorch step (None without torch)."""
    try:
        import torch
    except ImportError:
        return None

    torch.manual_seed(seed)
    d = config.data
    batch = random_batch(d.image_size, config.train.batch_size, d.shots, d.max_sp, np.random.default_rng(seed))
    if stage == "fss":
        one_step = torch_fss_step(torch_asgnet(config.model, frozen_trunk=True), config, batch)
    else:
        one_step = torch_grasp_step(stage, config, batch)
    t0 = time.perf_counter()
    one_step()
    first = time.perf_counter() - t0
    one_step()  # oneDNN picks its kernels on the first calls of a shape
    box = {"loss": float("nan")}

    def run(n):
        for _ in range(n):
            box["loss"] = one_step()

    meta = {"first_step_s": first, "threads": torch.get_num_threads(),
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    return meta, run, lambda: box["loss"]


def torch_optimizer(params: list, oc, total_steps: int):
    """The PyTorch counterpart of `trainer.make_optimizer(oc, total_steps)`: (optimizer, step), where `step()`
    clips the gradients' global norm where the config clips, steps the optimizer and advances the schedule.
    torch.optim's Adam / SGD weight decay is the coupled L2 of optax's add_decayed_weights before the moments,
    AdamW is optax.adamw, and the poly LambdaLR gives step i the rate of `trainer.poly_schedule` at i."""
    import torch

    if oc.name == "adam":
        adam = torch.optim.AdamW if oc.get("decoupled", False) else torch.optim.Adam
        opt = adam(params, lr=oc.lr, weight_decay=oc.weight_decay)
    elif oc.name == "sgd":
        opt = torch.optim.SGD(params, lr=oc.lr, momentum=oc.momentum or 0.0, weight_decay=oc.weight_decay)
    else:
        raise ValueError(f"config.optimizer.name must be 'adam' or 'sgd', got {oc.name!r}")
    sched = None
    if oc.schedule == "poly":
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda i: (1.0 - min((i + 1.0) / max(1, total_steps), 1.0)) ** oc.power)
    clip = oc.get("clip_norm")

    def step():
        if clip is not None:
            torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()
        if sched is not None:
            sched.step()

    return opt, step


def torch_asgnet(mc, **kwargs):
    """`ASGNetRef` (random init) at the sizes of the JAX few-shot module that the model config builds."""
    from fsg_jax.models import build
    from fsg_jax.testing.torch_fewshot import ASGNetRef

    if mc.fss_name != "asgnet":
        raise ValueError(f"the PyTorch few-shot module is ASGNet only, the config builds {mc.fss_name!r}")
    ours = build("asgnet", **dict(mc.get("fss") or {}))
    return ASGNetRef(tuple(ours.layers), ours.width, ours.stem_width, rd=ours.reduce_dim, classes=ours.num_classes,
                     scales=tuple(ours.ppm_scales), eval_iter=ours.eval_iter, train_iter=ours.train_iter,
                     feat_dropout=ours.feat_dropout_rate, **kwargs)


def torch_rgb(rgb_255: np.ndarray, channel_axis: int, device: str = "cpu"):
    """Our few-shot input (`fewshot_common.normalize_rgb`) as a PyTorch tensor, channels at `channel_axis`."""
    import torch

    from fsg_jax.models.fewshot_common import normalize_rgb

    x = np.asarray(normalize_rgb(rgb_255))
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(x, -1, channel_axis))).to(device)


def torch_autocast(device: str, dtype: str):
    """PyTorch's mixed precision for `dtype` ('float32': none; 'bfloat16': autocast, float32 parameters),
    the counterpart of ``train.compute_dtype``."""
    import torch

    return torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled=dtype == "bfloat16")


def torch_fss_step(fss, config, batch: dict, device: str = "cpu", dtype: str = "float32"):
    """One PyTorch fss step on `batch` (a function returning the loss before the update), as our fss stage's
    step: `fss` (an `ASGNetRef(frozen_trunk=True)`) with its head in training mode and its trunk in eval
    mode, CE + aux_weight x mean aux CE, the config's optimizer over the head parameters; on `device`, in
    `dtype` (`torch_autocast`)."""
    import torch
    import torch.nn.functional as F

    from fsg_jax.train.trainer import loss_config

    if not fss.frozen_trunk:
        raise ValueError("the fss step trains the head only: pass an ASGNetRef(frozen_trunk=True)")
    fss.to(device).train()  # the head trains; the frozen trunk stays in eval mode
    params = fss.head_parameters()
    opt, opt_step = torch_optimizer(params, config.optimizer, SCHEDULE_STEPS)
    lc = loss_config(config)
    weight = None if lc["fss_fg_weight"] is None else torch.tensor([1.0, lc["fss_fg_weight"]], device=device)

    query, supports = torch_rgb(batch["query_rgb"], 1, device), torch_rgb(batch["supports"], 2, device)
    masks = torch.from_numpy(batch["support_masks"]).to(device)
    seeds = torch.from_numpy(batch["seeds"]).long().to(device)
    label = torch.from_numpy(batch["fss_label"].astype(np.int64)).to(device)

    def ce(logits):  # losses.weighted_cross_entropy, in float32
        return F.cross_entropy(logits.float(), label, weight=weight, ignore_index=255)

    def one_step():
        opt.zero_grad()
        with torch_autocast(device, dtype):
            logits, aux = fss(query, supports, masks, seeds, return_aux=True)
        loss = ce(logits) + lc["aux_weight"] * sum(ce(a) for a in aux) / len(aux)
        loss.backward()
        opt_step()
        return loss.item()

    return one_step


def torch_grasp_step(stage: str, config, batch: dict, device: str = "cpu", dtype: str = "float32"):
    """One PyTorch step of a grasp stage (a function returning the loss): the frozen modules in eval mode
    under no_grad, the trained one in training mode; on `device`, in `dtype` (`torch_autocast`)."""
    import torch
    import torch.nn.functional as F

    from fsg_jax.testing import torch_reference as tr

    mc, size = config.model, config.data.image_size

    def unet(name, cin, n):
        f = tuple(mc[name].get("filters") or (dict(backbone=(8, 16, 32, 64, 128), angle=(32, 64, 128, 256, 512),
                                                   width=(16, 32, 64, 128, 256))[name]))
        return (cin, *f, n)

    internal = mc.backbone.get("internal_size", 512)
    backbone = tr.TorchBackbone(unet("backbone", 1, 2), internal_size=internal)
    heads = {"angle": lambda: tr.TorchDepthLogitsHead(unet("angle", 3, 18)),
             "width": lambda: tr.TorchDepthLogitsHead(unet("width", 3, 15))}
    depth = torch.from_numpy(batch["query_depth_mm"] / 256.0)[:, None].to(device)
    grasp = torch.from_numpy(batch["grasp"].astype(np.int64)).to(device)
    if stage == "backbone":
        trainable, frozen = backbone, []
    elif stage in heads:
        trainable, frozen = heads[stage](), [backbone]
    else:
        qf = tuple(mc.quality.get("filters") or (8, 10, 12))
        trainable = tr.TorchQuality((4, *qf), internal_size=mc.quality.get("internal_size", 512) or size)
        frozen = [backbone]
    for m in frozen:
        m.to(device).eval()
    trainable.to(device).train()
    opt, opt_step = torch_optimizer(list(trainable.parameters()), config.optimizer, SCHEDULE_STEPS)
    target = torch.from_numpy(batch[stage].astype(np.int64)).to(device) if stage in heads else None
    fss = None
    if stage == "quality":
        fss = torch_asgnet(mc).to(device).eval()
        rgb, supports = torch_rgb(batch["query_rgb"], 1, device), torch_rgb(batch["supports"], 2, device)
        support_masks = torch.from_numpy(batch["support_masks"]).float().to(device)
        seeds = torch.from_numpy(batch["seeds"]).long().to(device)
    quality = torch.from_numpy(batch["quality"]).to(device)

    def forward_loss():  # the loss in float32 (as ours) whatever the autocast dtype
        if stage == "backbone":
            return F.cross_entropy(trainable(depth).float(), grasp)
        with torch.no_grad():
            back = backbone(depth)
        if stage in heads:
            logits = trainable(torch.cat([depth, back.to(depth.dtype)], 1)).float()
            return F.cross_entropy(logits, torch.where(grasp > 0, target, -100), ignore_index=-100)
        with torch.no_grad():
            fss_logits = fss(rgb, supports, support_masks, seeds)
        return F.smooth_l1_loss(trainable(back, fss_logits)[:, 0].float(), quality)

    def one_step():
        opt.zero_grad()
        with torch_autocast(device, dtype):
            loss = forward_loss()
        loss.backward()
        opt_step()
        return loss.item()

    return one_step


def _torch_setup(stage: str, config, threads):
    """In the child: the PyTorch step, whose handle runs n steps and returns the last loss."""
    if threads:
        import torch

        torch.set_num_threads(threads)
    side = setup_torch(stage, config)
    if side is None:
        return None
    meta, run, loss = side

    def handle(n):
        run(n)
        return loss()

    return meta, handle


def setup_torch_process(stage: str, config, threads):
    """The PyTorch step in a fresh process on glibc's default malloc (it does not opt in), as upstream
    runs: `run(n)` is one request over a pipe. Returns (meta, run, loss, close) or None without torch."""
    from own_process import OwnProcess

    proc = OwnProcess(_torch_setup, stage, config, threads)
    if proc.meta is None:
        return None
    box = {"loss": float("nan")}

    def run(n):
        box["loss"] = proc.call(n)

    return {**proc.meta, "malloc_tuning": False, "own_process": True}, run, lambda: box["loss"], proc.close


def timed_interleaved(runs: dict, steps: int, rounds: int) -> dict:
    """Steps/s of each side: `rounds` rounds, each running `steps` steps of every side in turn (so that a
    shared machine's slow phases hit every side alike); best and median round. Each side's round starts
    with one untimed step: the first step after the other framework ran is slower (measured at the paper
    size: 2.45 vs 1.65 s for our backbone step), and a training loop runs one framework's steps back to back."""
    times = {k: [] for k in runs}
    for _ in range(rounds):
        for k, run in runs.items():
            run(1)
            t0 = time.perf_counter()
            run(steps)
            times[k].append(time.perf_counter() - t0)
    return {k: {"steps_per_s": steps / min(v), "steps_per_s_median": steps / float(np.median(v))}
            for k, v in times.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--paper", action="store_true", help="paper sizes (721 px, upstream filters)")
    p.add_argument("--stages", default="backbone,angle,width,quality,fss")
    p.add_argument("--steps", type=int, default=10, help="steps per side, split over --rounds")
    p.add_argument("--rounds", type=int, default=5,
                   help="rounds of steps/rounds steps of each side in turn; steps/s from the best and the median")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--no-torch", action="store_true")
    p.add_argument("--torch-threads", type=int, default=None,
                   help="torch.set_num_threads (default: torch's own; on a busy machine OpenMP spinning makes "
                        "the default erratic, 1 is steadier)")
    p.add_argument("--torch-sides", default="shared,process",
                   help="comma-separated: 'shared' = PyTorch in this process (on fsg_jax's malloc settings), "
                        "'process' = PyTorch in its own process on glibc's default malloc, as upstream runs")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    malloc_tuning.apply_if_enabled()  # this program's opt-in (see the docstring)
    torch_sides = [t for t in args.torch_sides.split(",") if t]
    if set(torch_sides) - {"shared", "process"}:
        p.error(f"--torch-sides: unknown side(s) {sorted(set(torch_sides) - {'shared', 'process'})}")
    import jax

    if args.torch_threads and not args.no_torch:
        try:
            import torch

            torch.set_num_threads(args.torch_threads)
        except ImportError:
            pass
    rows = []
    for stage in args.stages.split(","):
        cfg = stage_config(stage, args.paper, args.batch)
        sides, closers = {"jax": setup_jax(stage, cfg)}, []
        if not args.no_torch and stage in TORCH_STAGES:
            if "shared" in torch_sides:
                side = setup_torch(stage, cfg)
                if side is not None:
                    sides["torch"] = side
            if "process" in torch_sides:
                side = setup_torch_process(stage, cfg, args.torch_threads)
                if side is not None:
                    sides["torch_process"] = side[:3]
                    closers.append(side[3])
        rounds = max(1, args.rounds)
        per_round = max(1, args.steps // rounds)
        rates = timed_interleaved({k: s[1] for k, s in sides.items()}, per_round, rounds)
        for close in closers:
            close()
        row = {"stage": stage, "size": cfg.data.image_size, "batch": args.batch, "device": str(jax.devices()[0]),
               "malloc_tuning": malloc_tuning.applied, "rounds": rounds, "steps_per_round": per_round, "torch": None,
               "torch_process": None}
        for k, (meta, _, loss) in sides.items():
            row[k] = {**meta, **rates[k], "loss": loss()}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)

    def ratio(r, side, key):
        return f"{r['jax'][key] / r[side][key]:.2f}x" if r[side] else "-"

    def rate(r, side):
        return f"{r[side]['steps_per_s']:.2f}" if r[side] else "-"

    print("PyTorch 'same process' runs on fsg_jax's malloc settings; 'own process' on glibc's defaults, as upstream."
          " Speed-ups: best round (median round).")
    print(f"{'stage':<9} {'size':>5} {'batch':>5} {'jax steps/s':>12} {'torch same proc':>16} {'speed-up':>15} "
          f"{'torch own proc':>15} {'speed-up':>15} {'jax 1st step s':>15} {'peak MB':>8}")
    for r in rows:
        print(f"{r['stage']:<9} {r['size']:>5} {r['batch']:>5} {r['jax']['steps_per_s']:>12.2f} "
              f"{rate(r, 'torch'):>16} {ratio(r, 'torch', 'steps_per_s'):>7} ({ratio(r, 'torch', 'steps_per_s_median')})"
              f"{'':>1} {rate(r, 'torch_process'):>15} {ratio(r, 'torch_process', 'steps_per_s'):>7} "
              f"({ratio(r, 'torch_process', 'steps_per_s_median')}) {r['jax']['first_step_s']:>15.1f} "
              f"{r['jax']['peak_mb']:>8.0f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
