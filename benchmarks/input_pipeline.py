"""Input pipeline throughput (`make bench-input`): items/s and CPU ms per item of every stage's training
batches at paper size, for 1, 2, ... workers, next to the rate a GPU would consume them.

    python benchmarks/input_pipeline.py (--data DIR | --make-data DIR) [--stages fss_asgnet,backbone,...]
        [--workers 1,2] [--kinds thread,process] [--repeats 1] [--items 32] [--peak-fraction 0.4]
        [--device-measured GPU.json] [--tiny] [--json benchmarks/results/input_pipeline.json]

Host side. For each stage's paper config (`experiments/<stage>.py`, no :quick; only the dataset path and
its few-shot folds are overridden) the trainer's own sampler (`trainer.make_sampler`, training split,
augmentation on) feeds the trainer's loader (`loader.BatchLoader`) with `workers` workers of each kind
(`data.worker_kind`). Thread workers: one untimed batch warms up, then ceil(items / batch size) batches are
timed with prefetch 1 (the thread loader makes its batches one after another either way, so the rate is the
loader's). Process workers: `workers` untimed batches start the processes, then a multiple of `workers`
batches is timed between two batches' arrivals, `workers` batches in flight (`time_loader`). Reported per
setting, the median of `--repeats` runs (each run is kept in the JSON): items/s (wall) and CPU ms per item
= CPU time of this process (every thread) and of the worker processes / items. On a shared machine the wall
rate moves with the load (`os.getloadavg` is recorded with every row); CPU ms per item is the steadier one.

Device side. The stage's jitted train step at the config's batch size, lowered for CUDA (`jax.jit(...)
.trace(...).lower(lowering_platforms=('cuda',))`, which needs no GPU and compiles nothing), gives XLA's
cost-analysis FLOPs of one step; at `--peak-fraction` of an H100 SXM's dense peak (bf16, TF32, fp32) that
is the items/s a GPU consumes. `--device-measured FILE` (JSON ``{"device": ..., "stages": {"<stage>":
{"items_per_s": x}}}`` or ``{"steps_per_s": s, "batch_size": b}`` per stage) adds measured rates.

Data. `--make-data DIR` writes a small synthetic GraspNet-format set (`fsg-jax synth`: 4 train and 2
test_seen scenes, 6 views, 1280 x 720) and converts it (`fsg_jax.data.convert.convert`, what `fsg-jax convert`
runs, with the class-index threshold scaled to the frame area); `--data DIR` reads an existing dataset.
`--tiny` is the end-to-end smoke run: 320 x 180 frames, 97 px items, 4 items per setting.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import multiprocessing
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path and not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, ROOT)  # run from a checkout without an install; PYTHONPATH picks another tree

import jax  # noqa: E402

import fsg_jax  # noqa: E402
from fsg_jax.data.loader import WORKER_KINDS, BatchLoader  # noqa: E402
from fsg_jax.train import partition, trainer  # noqa: E402
from fsg_jax.train.config import experiment_path, load_config  # noqa: E402
from fsg_jax.train.stages import DEVICE_KEYS, get_stage, mark_frozen_trunk  # noqa: E402

# every stage's paper config: experiments/<name>.py
STAGES = ("fss_asgnet", "backbone", "angle", "width", "quality", "joint", "ggcnn", "grconvnet")
SYNTH_FOLDS = [[0, 1], [2, 3], [4, 5], [6, 7, 8]]  # the seen classes of `fsg-jax synth --classes 12`
SYNTH_SCENES = "0,1,2,3,100,101"  # 4 train + 2 test_seen scenes
# H100 SXM5 dense peaks (NVIDIA's datasheet, without sparsity), FLOP/s
H100_PEAK_FLOPS = {"bf16": 989.4e12, "tf32": 494.7e12, "fp32": 66.9e12}
TINY_SIZE = 97


def parse_workers(text: str) -> list[int]:
    """'1,2,4' -> [1, 2, 4]; every count >= 1."""
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--workers {text!r}: expected comma-separated integers, e.g. 1,2") from None
    if not counts or min(counts) < 1:
        raise SystemExit(f"--workers {text!r}: every count must be >= 1")
    return counts


def parse_stages(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = sorted(set(names) - set(STAGES))
    if unknown or not names:
        raise SystemExit(f"--stages {text!r}: unknown {unknown}; known: {','.join(STAGES)}")
    return names


def device_rates(step_flops: float, batch_size: int, fraction: float) -> dict:
    """Items/s a device consumes at `fraction` of each H100 peak, for a step of `step_flops` over a batch."""
    per_item = step_flops / batch_size
    return {dtype: fraction * peak / per_item for dtype, peak in H100_PEAK_FLOPS.items()}


def measured_rates(path: str | None) -> tuple[str | None, dict]:
    """(device, {stage: items/s}) of a --device-measured file."""
    if not path:
        return None, {}
    try:
        with open(path) as f:
            d = json.load(f)
        rates = {stage: float(r["items_per_s"]) if "items_per_s" in r
                 else float(r["steps_per_s"]) * int(r["batch_size"]) for stage, r in d["stages"].items()}
        return d.get("device"), rates
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"--device-measured {path}: not a device-rates file ({type(e).__name__}: {e}); see --help")


def cpu_seconds() -> float:
    """CPU time of this process (every thread) and of its reaped children."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def code_version() -> dict:
    """The measured fsg_jax tree (PYTHONPATH may point at another checkout than this script's) and its commit."""
    tree = os.path.dirname(os.path.dirname(os.path.abspath(fsg_jax.__file__)))
    rev = subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return {"tree": tree, "commit": rev.stdout.strip() or None}


# ----------------------------------------------------------------------------------------------------
# data and configs


def fsg(*argv) -> list[str]:
    return [sys.executable, "-m", "fsg_jax.cli", *argv]


def make_data(out: str, tiny: bool) -> str:
    """A small synthetic dataset in `out` (kept once converted); returns its converted folder."""
    root, data = os.path.join(out, "synthetic_root"), os.path.join(out, "dataset")
    if glob.glob(os.path.join(data, "**", "dataset_info.json"), recursive=True):
        return data
    min_pixels = 128 if tiny else 2048  # the dataset's class index threshold (2048 at 1280 x 720), by area
    steps = {"synth": fsg("synth", "--out", root, "--scene-ids", SYNTH_SCENES, "--frames", "6", "--objects", "4",
                          "--classes", "12", "--points", "8", "--resolution", "320x180" if tiny else "1280x720",
                          "--workers", "1", "--no-progress", "--force"),
             "convert": [sys.executable, "-c", "from fsg_jax.data.convert import convert, ConvertParams; "
                         f"convert({root!r}, {data!r}, params=ConvertParams(min_class_pixels={min_pixels}), "
                         "progress=False)"]}
    for what, cmd in steps.items():
        print("[input-pipeline]", " ".join(cmd), flush=True)
        done = subprocess.run(cmd, stdout=subprocess.DEVNULL)
        if done.returncode:
            sys.exit(f"[input-pipeline] {what} of the synthetic dataset in {out} failed (exit {done.returncode}); "
                     "see its output above")
    return data


def stage_config(name: str, data: str, tiny: bool):
    c = load_config(experiment_path(name + ".py"))
    c.data.path, c.data.folds = data, SYNTH_FOLDS
    if tiny:
        c.data.image_size, c.data.crop_size = TINY_SIZE, None
    return c


# ----------------------------------------------------------------------------------------------------
# host: the loader's rate


def worker_cpu_seconds() -> float:
    """CPU time of this process's live multiprocessing children (the loader's worker processes), from
    /proc/<pid>/stat (Linux); 0 where that cannot be read."""
    total = 0.0
    for child in multiprocessing.active_children():
        try:
            with open(f"/proc/{child.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
        except (OSError, ValueError, IndexError):
            pass
    return total


def time_loader(sampler, workers: int, items: int, kind: str = "thread") -> dict:
    """Wall and CPU time of about `items` items of the trainer's loader in steady state.

    Thread kind: a warm-up batch, then ceil(items / batch) batches of a new loader (prefetch 1). Process
    kind: the loader (`workers` processes, `workers` batches in flight) first makes `workers` untimed batches
    (process start, imports, shard handles), then a multiple of `workers` batches is timed from one batch's
    arrival to another's, so every worker is busy throughout; CPU = this process's + its workers'."""
    batch = sampler.spec.batch_size
    sampler.batch(*sampler.position(0))  # imports, shard handles, first-call costs
    if kind == "thread":
        n, warm = max(1, math.ceil(items / batch)), 0
    else:
        n, warm = workers * max(1, math.ceil(items / (batch * workers))), workers
    loader = BatchLoader(sampler, 1, workers=workers, prefetch=1, kind=kind)
    try:
        for _ in range(warm):
            next(loader)
        load = os.getloadavg()[0]
        cpu0, t0 = cpu_seconds() + worker_cpu_seconds(), time.perf_counter()
        for _ in range(n):
            next(loader)
        wall = time.perf_counter() - t0
        cpu = cpu_seconds() + worker_cpu_seconds() - cpu0
    finally:
        loader.close()
    done = n * batch
    return {"workers": workers, "kind": kind, "items": done, "batches": n, "wall_s": wall,
            "items_per_s": done / wall, "cpu_ms_per_item": 1e3 * cpu / done, "wall_ms_per_item": 1e3 * wall / done,
            "loadavg_1min": load}


# ----------------------------------------------------------------------------------------------------
# device: FLOPs of the train step


def step_flops(config, batch: dict) -> float:
    """XLA's cost-analysis FLOPs of the stage's train step on `batch`'s shapes, lowered for CUDA.

    Variables are shapes only (`jax.eval_shape` of each module's init); the freezing, optimizer and step
    are the trainer's."""
    stage = get_stage(config.stage)
    models = trainer.build_models(config, stage)
    variables = trainer.init_variables(models, config, abstract=True)  # shapes only
    mask, train_modules = trainer.freeze(config, stage, variables)
    models = mark_frozen_trunk(models, mask)
    train_vars, frozen = partition.split(variables, mask)
    tx = trainer.make_optimizer(config.optimizer, 10_000)
    state = {"vars": train_vars, "opt": jax.eval_shape(tx.init, partition.params_of(train_vars)),
             "step": jax.ShapeDtypeStruct((), jax.numpy.int32)}
    step, _ = trainer.make_steps(stage, models, tx, train_modules, trainer.loss_config(config), config.seed)
    device_batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in batch.items() if k in DEVICE_KEYS}
    lowered = step.trace(state, frozen, device_batch).lower(lowering_platforms=("cuda",))
    return float(lowered.cost_analysis()["flops"])


# ----------------------------------------------------------------------------------------------------
# report


def one_worker_row(rows: list[dict], r: dict) -> dict | None:
    """The 1-worker row of `r`'s stage and worker kind (rows without a kind are thread rows)."""
    kind = r.get("kind", "thread")
    return next((x for x in rows if x["stage"] == r["stage"] and x["workers"] == 1
                 and x.get("kind", "thread") == kind), None)


def summarise(stage_row: dict, runs: list[dict]) -> dict:
    """One row of repeated `time_loader` runs: the median items/s and CPU ms per item (every run kept)."""
    rates = sorted(r["items_per_s"] for r in runs)
    cpus = sorted(r["cpu_ms_per_item"] for r in runs)
    mid = lambda v: float(statistics.median(v))  # noqa: E731
    return {**stage_row, **runs[0], "items_per_s": mid(rates), "items_per_s_best": rates[-1],
            "cpu_ms_per_item": mid(cpus), "repeats": len(runs), "runs": runs,
            "loadavg_1min": max(r["loadavg_1min"] for r in runs)}


def print_table(rows: list[dict], device: dict, measured: dict) -> None:
    head = (f"{'stage':<11} {'px':>4} {'batch':>5} {'kind':>7} {'workers':>7} {'items':>5} {'items/s':>8} "
            f"{'CPU ms/item':>11} {'x 1 worker':>10} {'load':>5} | {'GPU needs items/s (bf16 / tf32 / fp32)':>40}")
    print(head)
    print("-" * len(head))
    for r in rows:
        one = one_worker_row(rows, r)
        scale = f"{r['items_per_s'] / one['items_per_s']:.2f}" if one else "-"
        need = device.get(r["stage"], {}).get("items_per_s")
        need_s = " / ".join(f"{need[k]:.0f}" for k in H100_PEAK_FLOPS) if need else "-"
        if r["stage"] in measured:
            need_s += f"; measured {measured[r['stage']]:.0f}"
        print(f"{r['stage']:<11} {r['image_size']:>4} {r['batch_size']:>5} {r.get('kind', 'thread'):>7} "
              f"{r['workers']:>7} {r['items']:>5} "
              f"{r['items_per_s']:>8.2f} {r['cpu_ms_per_item']:>11.0f} {scale:>10} {r['loadavg_1min']:>5.1f} | "
              f"{need_s:>40}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="an existing converted dataset (fsg-jax convert --out)")
    src.add_argument("--make-data", help="folder to write (or reuse) the small synthetic dataset in")
    p.add_argument("--stages", default=",".join(STAGES), help="comma-separated experiment names")
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    p.add_argument("--kinds", default="thread,process", help="worker kinds (data.worker_kind), comma-separated")
    p.add_argument("--repeats", type=int, default=1, help="runs per setting (the median is reported)")
    p.add_argument("--items", type=int, default=None, help="items per setting (default 32; --tiny: 4)")
    p.add_argument("--peak-fraction", type=float, default=0.4, help="fraction of the H100 peaks a step reaches")
    p.add_argument("--device-measured", help="JSON of measured device items/s per stage (see the module doc)")
    p.add_argument("--no-flops", action="store_true", help="skip the train steps' FLOP estimates")
    p.add_argument("--tiny", action="store_true", help="smoke run: 320 x 180 frames, 97 px items, 4 items")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    stages, workers = parse_stages(args.stages), parse_workers(args.workers)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    items = args.items or (4 if args.tiny else 32)
    if items < 1 or args.repeats < 1 or not 0 < args.peak_fraction <= 1:
        raise SystemExit("--items and --repeats must be >= 1 and --peak-fraction in (0, 1]")
    if not kinds or set(kinds) - set(WORKER_KINDS):
        raise SystemExit(f"--kinds {args.kinds!r}: expected some of {','.join(WORKER_KINDS)}")
    measured_device, measured = measured_rates(args.device_measured)
    data = make_data(os.path.abspath(args.make_data), args.tiny) if args.make_data else args.data
    try:
        ds = trainer.open_dataset(stage_config(stages[0], data, args.tiny).data.path)
    except FileNotFoundError as e:
        raise SystemExit(f"--data {data}: {e}") from None

    load_start = os.getloadavg()
    rows, device = [], {}
    for name in stages:
        config = stage_config(name, data, args.tiny)
        sampler = trainer.make_sampler(ds, config, get_stage(config.stage), config.data.train_split, train=True)
        runs: dict = {}
        for _ in range(args.repeats):  # repeats interleaved, so that a burst of load spreads over the settings
            for kind in kinds:
                for w in workers:
                    r = time_loader(sampler, w, items, kind)
                    runs.setdefault((kind, w), []).append(r)
                    print(f"[input-pipeline] {name} {w} {kind} worker(s): {r['items_per_s']:.2f} items/s, "
                          f"{r['cpu_ms_per_item']:.0f} CPU ms/item (load {r['loadavg_1min']:.1f})", flush=True)
        stage_row = {"stage": name, "image_size": config.data.image_size, "crop_size": config.data.crop_size,
                     "batch_size": config.train.batch_size}
        rows += [summarise(stage_row, rs) for rs in runs.values()]
        if not args.no_flops:
            t0 = time.perf_counter()
            flops = step_flops(config, sampler.batch(*sampler.position(0)))  # (a batch: the step's input shapes)
            device[name] = {"step_flops": flops, "flops_per_item": flops / config.train.batch_size,
                            "items_per_s": device_rates(flops, config.train.batch_size, args.peak_fraction),
                            "lower_s": time.perf_counter() - t0}
            print(f"[input-pipeline] {name} train step: {flops / 1e12:.3g} TFLOP (batch {config.train.batch_size})",
                  flush=True)
        if name in measured:
            device.setdefault(name, {})["measured_items_per_s"] = measured[name]
    print()
    print_table(rows, device, measured)
    out = {
        "what": "items/s and CPU ms per item of each stage's training batches (paper configs, trainer's sampler "
                "and loader) against the items/s a GPU consumes at a fraction of an H100's peak",
        "method": "benchmarks/input_pipeline.py: thread kind: one warm-up batch, then ceil(items / batch) batches "
                  "of BatchLoader(prefetch=1); process kind: `workers` warm-up batches, then a multiple of `workers` "
                  "batches timed between arrivals; median of --repeats runs; CPU = process CPU time (all threads) "
                  "+ worker processes' (/proc) / items; device "
                  "items/s = peak_fraction x peak / (XLA cost-analysis FLOPs of the train step lowered for CUDA / "
                  "batch)",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "jax": jax.__version__, "loadavg_start": list(load_start), "loadavg_end": list(os.getloadavg())},
        "code": code_version(),
        "data": {"path": os.path.abspath(data), "frames_train": len(ds.frames("train")),
                 "frame_shape": list(ds.example("train", 0)["rgb"].shape[:2]),
                 "made_by": "--make-data" if args.make_data else "--data"},
        "tiny": args.tiny,
        "peak_fraction": args.peak_fraction,
        "peak_flops": H100_PEAK_FLOPS,
        "device_measured_from": measured_device,
        "rows": rows,
        "device": device,
    }
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(out, f, indent=2)
        os.replace(tmp, args.json)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
