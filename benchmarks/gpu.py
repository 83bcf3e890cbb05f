"""One-GPU benchmark (`make bench-gpu`, issue 30): the Predictor's programs and every stage's train step at
paper size, float32 and bfloat16, against the PyTorch twins in the same run, with the input pipeline feeding
the train steps; one JSON in --out, a short table on stdout, all within a time budget.

    bash benchmarks/run_gpu.sh OUT          # the GPU machine: installs gpu_bundle/wheels into /tmp, runs this
    PYTHONPATH=. python benchmarks/gpu.py --data gpu_bundle/data --out OUT [--budget-s 420]
    PYTHONPATH=. python benchmarks/gpu.py --platform cpu --tiny --out /tmp/gpu_dry      # the CPU dry run

`make gpu-wheels` writes gpu_bundle/ (the wheels the GPU machine lacks and the synthetic 1280 x 720 dataset;
docs/performance.md, "The GPU benchmark"). Items, in this order, each skipped with a note once the budget
left is below what the item is expected to take (the last measured item of its kind):

* **predictor**: `fsg_jax.inference.Predictor`'s episode program (supports + query) and cached query
  (query with a precomputed support code) of FSG-Net with ASGNet at 721 px, internal size 512, 5 shots, batch
  1, random variables; the PyTorch twin is `benchmarks/inference.py::setup_torch` (`ASGNetRef` + the heads
  of `fsg_jax.testing.torch_reference`) on the same device, float32 and bfloat16 (the modules cast). The
  programs are timed on device-resident inputs, without the host's decoding;
* **train**: per stage (paper config, `experiments/<stage>.py`, on the synthetic dataset's folds) and
  `train.compute_dtype`: the trainer's step (`trainer.make_steps`, frozen parts and optimizer as the trainer
  builds them) timed on one device-resident batch ('device' steps/s), then fed by the trainer's loader
  (`EpisodeSampler` + `BatchLoader` with every CPU as a worker, metrics fetched every step as the trainer
  does: 'fed' steps/s); the loader alone (`benchmarks/input_pipeline.py::time_loader`: items/s); the PyTorch
  twin step (`benchmarks/train_step.py`: backbone, angle, width, quality, fss; bfloat16 = `torch.autocast`)
  on a random batch of the same shapes;
* **bn_ab** (issue 28): the float32 Backbone / GR-ConvNet steps with train-mode BatchNorm as plain autodiff
  (the GPU path now) against the custom-VJP op of `fsg_jax.models.cpu.batchnorm` (`fast_batch_norm_train`,
  passed as the modules' `norm`).

`--tiny` (the dry run): 320 x 180 frames, the `:quick` configs (97 px, small modules), the Predictor at 65 px
(internal 48) with the paper-size heads and the tiny `prototype_fss` few-shot module (PyTorch twin
`TorchPrototypeFSS`) in float32 only, 2 timed steps. Timings are wall seconds after one untimed
call (the first, compiling one is reported as compile_s); JAX calls wait for their results
(`block_until_ready`), CUDA PyTorch calls for `torch.cuda.synchronize` (or `.item()`).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)  # the other benchmarks, whose timing code this reuses
if ROOT not in sys.path and not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

STAGES = ("fss_asgnet", "backbone", "quality", "angle", "width", "joint", "ggcnn", "grconvnet")
TORCH_STAGES = {"fss_asgnet": "fss", "backbone": "backbone", "angle": "angle", "width": "width", "quality": "quality"}
BN_AB_STAGES = ("backbone", "grconvnet")  # trained modules with BatchNorm in train mode
DTYPES = ("float32", "bfloat16")
# first guesses of an item's seconds (compile + timing) before one of its kind was measured
FIRST_GUESS_S = {"predictor": 60.0, "train": 45.0, "loader": 10.0, "torch_train": 10.0, "bn_ab": 45.0}


class Budget:
    """Wall seconds left of `seconds`; `allows(kind, what)` is False (and notes the skip) when less is left
    than the item is expected to take: `expected_s`, or the last measured item of its kind (`FIRST_GUESS_S`
    before the first)."""

    def __init__(self, seconds: float):
        self.t0, self.seconds = time.perf_counter(), float(seconds)
        self.cost: dict = {}
        self.skipped: list = []

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def allows(self, kind: str, what: str, expected_s: float | None = None) -> bool:
        need = self.cost.get(kind, FIRST_GUESS_S[kind]) if expected_s is None else expected_s
        left = self.seconds - self.elapsed()
        if left < need:
            self.skipped.append({"item": what, "expected_s": round(need, 1), "left_s": round(left, 1)})
            print(f"[gpu] skipped {what}: {left:.0f} s of the budget left, it takes ~{need:.0f} s", flush=True)
            return False
        return True

    def spent(self, kind: str, seconds: float) -> None:
        self.cost[kind] = max(seconds, self.cost.get(kind, 0.0) * 0.5)


def timed(fn, n: int) -> float:
    """Seconds per call of `fn` (which waits for its results) over `n` calls, after one untimed call."""
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


# ----------------------------------------------------------------------------------------------------
# the Predictor


def predictor_sides(args, dtype: str, device: str) -> list:
    """[(meta, {'full': call, 'query': call})] of the Predictor's programs and of the PyTorch twin."""
    import jax

    import inference as inference_bench
    from fsg_jax import models
    from fsg_jax.inference import Predictor
    from fsg_jax.models import torch_import
    from fsg_jax.testing.random_variables import random_like

    size, internal, fss = (65, 48, "prototype_fss") if args.tiny else (721, 512, "asgnet")
    ns = argparse.Namespace(fss=fss, internal_size=internal, width_classes=15)
    x = inference_bench.make_inputs(1, size, 5, max(1, round(100 * (feature_grid(size) / 91) ** 2)))
    model = models.build("fsgnet", fss_name=fss, dtype=dtype, internal_size=internal, width_classes=15)
    template, _ = torch_import.template("fsgnet", model, inputs=(
        x["rgb"], x["depth"], x["supports"], x["masks"], x["seeds"]))
    t0 = time.perf_counter()
    pred = Predictor(model, random_like(template), batch_size=1)
    # the programs' raw inputs (RGB 0..255, depth in mm): values do not change the work
    batch = jax.device_put({"query_rgb": x["rgb"], "query_depth_mm": x["depth"][..., 0] * 1000.0,
                            "supports": x["supports"], "support_masks": x["masks"], "seeds": x["seeds"]})
    jax.block_until_ready(pred._maps(batch))
    code = pred._encode(batch["supports"], batch["support_masks"], batch["seeds"])
    jax.block_until_ready(pred._predict(batch["query_rgb"], batch["query_depth_mm"], code))
    meta = {"framework": "jax", "dtype": dtype, "fss": fss, "size": size, "internal_size": internal, "shots": 5,
            "batch": 1, "compile_s": time.perf_counter() - t0, "program": "Predictor (BoundProgram, RUN_FAST)"}
    sides = [(meta, {"full": lambda: jax.block_until_ready(pred._maps(batch)),
                     "query": lambda: jax.block_until_ready(
                         pred._predict(batch["query_rgb"], batch["query_depth_mm"], code))})]
    if not args.no_torch and torch_available():
        side = inference_bench.setup_torch(ns, dtype, x, os.cpu_count() or 1, device=device)
        if side is not None:
            sides.append(side)
    return sides


def feature_grid(size: int) -> int:
    from fsg_jax.data.seeds import feature_grid_size

    return feature_grid_size(size)


def bench_predictor(args, dtype: str, device: str) -> list[dict]:
    import inference as inference_bench

    sides = predictor_sides(args, dtype, device)
    timing = argparse.Namespace(min_runs=3 if args.tiny else 10, min_seconds=1.0 if args.tiny else 3.0)
    rows = inference_bench.measure(sides, timing, 1)
    del sides
    if device != "cpu" and torch_available():
        import torch

        torch.cuda.empty_cache()  # JAX allocates next
    return rows


# ----------------------------------------------------------------------------------------------------
# train steps


def stage_config(name: str, data: str, tiny: bool, dtype: str):
    """The stage's paper config (`:quick` with --tiny) on the synthetic dataset, computing in `dtype`."""
    import input_pipeline
    from fsg_jax.train.config import experiment_path, load_config

    if tiny:
        c = load_config(experiment_path(name + ".py:quick"))
        c.data.path, c.data.folds = data, input_pipeline.SYNTH_FOLDS
        c.train.fast_compile = True
    else:
        c = input_pipeline.stage_config(name, data, False)
    c.train.compute_dtype = dtype
    return c


def jax_train_side(config, variables=None, norm=None) -> dict:
    """The trainer's pieces of one stage's step: models (their `norm` replaced where given), variables (random,
    or `variables`), partition, optimizer, jitted step, state, training sampler."""
    import jax
    import jax.numpy as jnp

    from fsg_jax.train import partition, trainer
    from fsg_jax.train.stages import get_stage, mark_frozen_trunk

    stage = get_stage(config.stage)
    models = trainer.build_models(config, stage)
    if norm is not None:
        models = {k: m.clone(norm=norm) if hasattr(m, "norm") else m for k, m in models.items()}
    if variables is None:
        variables = trainer.init_variables(models, config)
    mask, train_modules = trainer.freeze(config, stage, variables)
    models = mark_frozen_trunk(models, mask)
    tx = trainer.make_optimizer(config.optimizer, 10_000)
    train_vars, frozen = partition.split(variables, mask)
    state = {"vars": train_vars, "opt": tx.init(partition.params_of(train_vars)), "step": jnp.int32(0)}
    step, _ = trainer.make_steps(stage, models, tx, train_modules, trainer.loss_config(config), config.seed,
                                 config.train.fast_compile)
    state, frozen = jax.device_put((state, frozen))
    return {"stage": stage, "variables": variables, "step": step, "state": state, "frozen": frozen}


def bench_jax_train(side: dict, sampler, steps: int, workers: int, fed: bool = True) -> dict:
    """compile_s of the first step, then 'device' steps/s on one resident batch and 'fed' steps/s with the
    trainer's loader (`workers` threads) feeding every step; the loss of the last step."""
    import jax

    from fsg_jax.data.loader import BatchLoader
    from fsg_jax.train import trainer
    from train_step import peak_memory_mb

    step, box = side["step"], {"state": side["state"]}
    batch = trainer.device_batch(sampler.batch(*sampler.position(0)))
    t0 = time.perf_counter()
    box["state"], m = step(box["state"], side["frozen"], batch)
    loss0 = float(m["loss"])
    compile_s = time.perf_counter() - t0

    def one():
        box["state"], metrics = step(box["state"], side["frozen"], batch)
        jax.block_until_ready(metrics)

    out = {"compile_s": compile_s, "first_loss": loss0, "device_steps_per_s": 1.0 / timed(one, steps)}
    if fed:
        loader = BatchLoader(sampler, 1, workers=workers, prefetch=2)
        try:
            def fed_one():  # as the trainer's loop: next batch, step, metrics to the host
                box["state"], metrics = step(box["state"], side["frozen"], trainer.device_batch(next(loader)))
                jax.device_get(metrics)
            out["fed_steps_per_s"] = 1.0 / timed(fed_one, steps)
        finally:
            loader.close()
    out["loss"] = float(jax.device_get(step(box["state"], side["frozen"], batch)[1]["loss"]))
    out["peak_mb"] = peak_memory_mb(jax.devices()[0])
    return out


def bench_torch_train(name: str, config, dtype: str, device: str, steps: int) -> dict | None:
    """The PyTorch twin step (`benchmarks/train_step.py`) on a random batch of the stage's shapes."""
    if name not in TORCH_STAGES or not torch_available():
        return None
    import torch

    import train_step

    torch.manual_seed(0)
    d = config.data
    batch = train_step.random_batch(d.image_size, config.train.batch_size, d.shots, d.max_sp,
                                    np.random.default_rng(0))
    stage = TORCH_STAGES[name]
    t0 = time.perf_counter()
    if stage == "fss":
        one_step = train_step.torch_fss_step(train_step.torch_asgnet(config.model, frozen_trunk=True), config, batch,
                                             device, dtype)
    else:
        one_step = train_step.torch_grasp_step(stage, config, batch, device, dtype)
    first = one_step()
    first_s = time.perf_counter() - t0
    box = {}

    def one():
        box["loss"] = one_step()  # .item(): waits for the step

    res = {"first_step_s": first_s, "first_loss": first, "steps_per_s": 1.0 / timed(one, steps), "loss": box["loss"],
           "autocast": dtype == "bfloat16"}
    if device != "cpu":
        res["peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
        del one_step, one
        torch.cuda.empty_cache()  # JAX allocates next
    return res


def torch_available() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


# ----------------------------------------------------------------------------------------------------
# the run


def machine(args, device: str) -> dict:
    import jax

    import input_pipeline

    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "jax": jax.__version__, "devices": [str(d) for d in jax.devices()], "torch_device": device,
            "code": input_pipeline.code_version()}
    try:
        import torch

        info["torch"] = torch.__version__
        if device != "cpu":  # cuDNN picks its kernels per shape, as XLA autotunes its convolutions
            torch.backends.cudnn.benchmark = True
            info.update(torch_cuda_device=torch.cuda.get_device_name(0), torch_cudnn_benchmark=True,
                        torch_cudnn_allow_tf32=torch.backends.cudnn.allow_tf32,
                        torch_matmul_allow_tf32=torch.backends.cuda.matmul.allow_tf32)
    except ImportError:
        info["torch"] = None
    return info


def write(out: dict, path: str) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1)
    os.replace(tmp, path)


def print_table(out: dict) -> None:
    f = lambda v, spec=".2f": "-" if v is None else format(v, spec)  # noqa: E731
    print(f"\nGPU benchmark on {', '.join(out['machine']['devices'])} (torch on {out['machine']['torch_device']}); "
          f"{out['elapsed_s']:.0f} s of a {out['budget_s']:.0f} s budget")
    print(f"{'predictor':<22} {'dtype':<9} {'episodes/s':>10} {'cached q/s':>10} {'compile s':>9}")
    for r in out["predictor"]:
        print(f"{r['framework']:<22} {r['dtype']:<9} {r['episode_per_s']:>10.2f} {r['cached_query_per_s']:>10.2f} "
              f"{r['compile_s']:>9.1f}")
    print(f"\n{'stage':<11} {'dtype':<9} {'px':>4} {'batch':>5} {'jax st/s':>8} {'fed st/s':>8} {'loader it/s':>11} "
          f"{'torch st/s':>10} {'jax/torch':>9} {'compile s':>9}")
    for r in out["train"]:
        j, t = r["jax"], r.get("torch")
        ratio = j["device_steps_per_s"] / t["steps_per_s"] if t else None
        print(f"{r['stage']:<11} {r['dtype']:<9} {r['image_size']:>4} {r['batch_size']:>5} "
              f"{j['device_steps_per_s']:>8.2f} {f(j.get('fed_steps_per_s')):>8} "
              f"{f((r.get('loader') or {}).get('items_per_s')):>11} {f(t and t['steps_per_s']):>10} "
              f"{f(ratio):>9} {j['compile_s']:>9.1f}")
    for r in out["bn_ab"]:
        print(f"bn_ab {r['stage']:<9} plain autodiff {r['plain_steps_per_s']:.2f} steps/s, custom VJP "
              f"{r['custom_vjp_steps_per_s']:.2f} steps/s ({r['custom_over_plain']:.2f}x)")
    for s in out["skipped"]:
        print(f"skipped: {s['item']} (~{s['expected_s']} s needed, {s['left_s']} s left)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="folder for gpu.json")
    p.add_argument("--data", default=None,
                   help="converted synthetic dataset (gpu_bundle/data of `make gpu-wheels`); default: made with "
                        "benchmarks/input_pipeline.py's --make-data in --data-dir (needs pybullet)")
    p.add_argument("--data-dir", default="/tmp/fsg_gpu_bench_data")
    p.add_argument("--platform", default="cuda", choices=("cuda", "cpu"))
    p.add_argument("--tiny", action="store_true", help="the CPU dry run's sizes (see the module doc)")
    p.add_argument("--budget-s", type=float, default=420.0, help="wall seconds for the whole run")
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--steps", type=int, default=None, help="timed steps per side (default 10; --tiny 2)")
    p.add_argument("--parts", default="predictor,train,bn_ab", help="which items to run (comma-separated)")
    p.add_argument("--no-torch", action="store_true")
    args = p.parse_args(argv)
    parts = set(args.parts.split(","))
    if parts - {"predictor", "train", "bn_ab"}:
        p.error(f"--parts: unknown {sorted(parts - {'predictor', 'train', 'bn_ab'})}; known: predictor,train,bn_ab")
    stages = [s for s in args.stages.split(",") if s]
    if set(stages) - set(STAGES):
        p.error(f"--stages: unknown {sorted(set(stages) - set(STAGES))}; known: {','.join(STAGES)}")
    budget = Budget(args.budget_s)
    import jax

    jax.config.update("jax_platforms", args.platform)  # before the first use of a backend
    import input_pipeline
    from fsg_jax.train import trainer

    device = "cuda" if args.platform == "cuda" else "cpu"
    steps = args.steps or (2 if args.tiny else 10)
    workers = os.cpu_count() or 1
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "gpu.json")
    data = args.data or input_pipeline.make_data(os.path.abspath(args.data_dir), args.tiny)
    ds = trainer.open_dataset(data)
    out = {"what": "issue 30 GPU benchmark: Predictor programs and every stage's train step, float32 / bfloat16, "
                   "JAX vs the PyTorch twins, the input pipeline feeding the train steps",
           "method": "benchmarks/gpu.py (module docstring)", "machine": machine(args, device), "tiny": args.tiny,
           "budget_s": args.budget_s, "steps": steps, "loader_workers": workers,
           "data": {"path": os.path.abspath(data), "frames_train": len(ds.frames("train")),
                    "frame_shape": list(ds.example("train", 0)["rgb"].shape[:2])},
           "predictor": [], "train": [], "bn_ab": [], "skipped": budget.skipped, "errors": []}

    def save():
        out["elapsed_s"] = budget.elapsed()
        write(out, path)

    def attempt(kind: str, what: str, fn, expected_s: float | None = None):
        """fn() within the budget; its cost recorded, an exception kept as an error row (the run goes on)."""
        if not budget.allows(kind, what, expected_s):
            return None
        t0 = time.perf_counter()
        try:
            return fn()
        except Exception as e:  # noqa: BLE001  (one item's failure must not lose the others' numbers)
            out["errors"].append({"item": what, "error": f"{type(e).__name__}: {e}"})
            print(f"[gpu] {what} failed: {type(e).__name__}: {e}", flush=True)
            return None
        finally:
            budget.spent(kind, time.perf_counter() - t0)
            print(f"[gpu] {what}: {time.perf_counter() - t0:.1f} s (elapsed {budget.elapsed():.0f} s)", flush=True)
            save()

    save()
    predictor_dtypes = DTYPES[:1] if args.tiny else DTYPES  # tiny: XLA:CPU compiles the bf16 episode for minutes
    for dtype in predictor_dtypes if "predictor" in parts else ():
        rows = attempt("predictor", f"predictor {dtype}", functools.partial(bench_predictor, args, dtype, device))
        out["predictor"] += rows or []

    train_cost: dict = {}  # stage -> seconds of its first (float32) JAX item
    for name in stages if "train" in parts else ():
        variables = None
        for dtype in DTYPES:
            config = stage_config(name, data, args.tiny, dtype)
            sampler = trainer.make_sampler(ds, config, trainer.get_stage(config.stage), config.data.train_split,
                                           train=True)
            row = {"stage": name, "dtype": dtype, "image_size": config.data.image_size,
                   "batch_size": config.train.batch_size}

            def run_jax(config=config, sampler=sampler, variables=variables):
                side = jax_train_side(config, variables)
                return side["variables"], bench_jax_train(side, sampler, steps, workers)

            # expected: this stage's float32 item for its bfloat16 one, else the median stage so far
            expected = train_cost.get(name) or (float(np.median(list(train_cost.values()))) if train_cost else None)
            t0 = time.perf_counter()
            got = attempt("train", f"train {name} {dtype} (jax)", run_jax, expected)
            if got is None:
                continue
            train_cost.setdefault(name, time.perf_counter() - t0)
            variables, row["jax"] = got
            if dtype == "float32":  # the loader's rate does not depend on the step's dtype
                row["loader"] = attempt("loader", f"loader {name}",
                                        lambda s=sampler: input_pipeline.time_loader(s, workers, 4 * s.spec.batch_size))
            if not args.no_torch and name in TORCH_STAGES:
                row["torch"] = attempt("torch_train", f"train {name} {dtype} (torch)",
                                       lambda c=config, dt=dtype: bench_torch_train(name, c, dt, device, steps))
            out["train"].append(row)
            save()
        if name in BN_AB_STAGES and variables is not None and "bn_ab" in parts:
            def run_ab(name=name, variables=variables):
                from fsg_jax.models import batchnorm
                from fsg_jax.models.cpu.batchnorm import fast_batch_norm_train

                config = stage_config(name, data, args.tiny, "float32")
                sampler = trainer.make_sampler(ds, config, trainer.get_stage(config.stage), "train", train=True)
                custom = functools.partial(batchnorm.BatchNorm, normalize_batch=fast_batch_norm_train)
                if args.platform == "cuda":  # the default ops' BatchNorm is plain autodiff off the CPU: reuse its row
                    plain = next(r for r in out["train"] if r["stage"] == name and r["dtype"] == "float32")["jax"]
                else:  # the CPU lowering of the default ops is the custom VJP: the plain module, explicitly
                    plain = bench_jax_train(jax_train_side(config, variables, norm=batchnorm.BatchNorm), sampler,
                                            steps, workers, fed=False)
                res = bench_jax_train(jax_train_side(config, variables, norm=custom), sampler, steps, workers,
                                      fed=False)
                return {"stage": name, "plain_steps_per_s": plain["device_steps_per_s"],
                        "custom_vjp_steps_per_s": res["device_steps_per_s"], "custom_compile_s": res["compile_s"],
                        "custom_over_plain": res["device_steps_per_s"] / plain["device_steps_per_s"],
                        "loss_plain": plain["first_loss"], "loss_custom": res["first_loss"]}

            ab = attempt("bn_ab", f"bn_ab {name}", run_ab, train_cost.get(name))
            if ab is not None:
                out["bn_ab"].append(ab)
    save()
    print_table(out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
