"""FSG-Net inference throughput and memory: full episode vs cached-support query, float32 / bfloat16, JAX
against the same-size PyTorch forward pass of equivalent modules, measured in the same run.

    PYTHONPATH=. python benchmarks/inference.py                 # CPU quick size, ASGNet (a few minutes)
    PYTHONPATH=. python benchmarks/inference.py --paper         # 721 x 721 query, internal 512, K = 5
    PYTHONPATH=. python benchmarks/inference.py --fss prototype_fss   # heads + the tiny stand-in FSS

Both sides are the full-size modules (upstream's filters; ASGNet with the ResNet-50 deep-stem trunk,
reduce_dim 256) with random weights. The PyTorch side is `fsg_jax.testing.torch_fewshot.ASGNetRef` (written
like upstream: Python loops over episodes and shots, data-dependent prototype counts) plus the heads of
`fsg_jax.testing.torch_reference`, wired as upstream's E2E model; `prototype_fss` has its twin
`TorchPrototypeFSS`; pfenet/scl have no PyTorch column. Supports are K rectangles (realistic superpixel
seeds from `place_seed_points`, `--avg-sp-area` scaled to the feature grid so that the quick size gets
~5 seeds per shot like 721 px does with upstream's 100). "episode" = supports + query from scratch;
"cached query" = query with a precomputed support code. The calls of both frameworks are timed round-robin
(one of each per round), so a shared machine's slow phases hit every side alike; the speed-up is printed
for the best and for the median runs. Memory: JAX = XLA's buffer estimate of the
compiled program (arguments + outputs + temporaries, `memory_analysis()`); PyTorch = growth of the process
max-RSS while running it (coarse, includes allocator caching; 0 once an earlier run reached that peak).
PyTorch runs at each `--threads` count (default 1 and all cpus: on a loaded machine one thread is often
fastest) and the speed-up is against the fastest. "cpu s" columns are process CPU seconds per call (all
threads): with one thread on each side (`XLA_FLAGS="--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1"`) they compare the work itself, nearly independent of the load.

Allocator: the benchmark opts in to fsg_jax's glibc malloc settings at start (`fsg_jax.malloc_tuning`;
importing fsg_jax never applies them; ``FSG_JAX_MALLOC_TUNING=0`` keeps glibc's defaults). The headline
speed-up is against PyTorch in this process, under the same allocator as JAX; the 'own process' PyTorch
side runs in a spawned process on glibc's defaults, as upstream runs.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from fsg_jax import malloc_tuning, models  # noqa: E402
from fsg_jax.inference import BoundProgram  # noqa: E402
from fsg_jax.data.seeds import feature_grid_size, place_seed_points_batch  # noqa: E402
from fsg_jax.xla_options import RUN_FAST  # noqa: E402
from fsg_jax.models import torch_import  # noqa: E402
from fsg_jax.testing.random_variables import random_like  # noqa: E402


def timed_interleaved(fns: dict, min_rounds=3, min_seconds=2.0) -> tuple[dict, dict, dict]:
    """Wall and process-CPU seconds per call of each function, called round-robin (one warm-up call each,
    then rounds of one call per function) so that a shared machine's slow phases hit every side alike.
    Returns ({name: min wall s}, {name: median wall s}, {name: min cpu s}): the minimum is the least
    contended run; the CPU seconds (all threads) are, with one thread per side, the work itself."""
    for fn in fns.values():
        fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    start, rounds = time.perf_counter(), 0
    while rounds < 50 and (rounds < min_rounds or time.perf_counter() - start < min_seconds):
        for k, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            out = fn()
            wall[k].append(time.perf_counter() - t)
            # a call that runs in another process returns its own (wall, cpu) seconds
            cpu[k].append(out[1] if getattr(fn, "remote", False) else time.process_time() - c)
        rounds += 1
    return ({k: float(np.min(v)) for k, v in wall.items()}, {k: float(np.median(v)) for k, v in wall.items()},
            {k: float(np.min(v)) for k, v in cpu.items()})


def jax_memory_mb(compiled) -> float | None:
    try:
        m = compiled.memory_analysis()
        return (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes) / 2**20
    except Exception:  # not every backend reports it
        return None


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_inputs(batch, size, shots, avg_sp_area, seed=0):
    """Normalised RGB / depth and K rectangular support masks (20..60 % of each side) with their seeds."""
    r = np.random.default_rng(seed)
    masks = np.zeros((batch, shots, size, size), np.float32)
    for b in range(batch):
        for k in range(shots):
            h, w = (r.uniform(0.2, 0.6, 2) * size).astype(int) + 1
            y, x = r.integers(0, size - h), r.integers(0, size - w)
            masks[b, k, y:y + h, x:x + w] = 1
    return dict(
        rgb=r.normal(size=(batch, size, size, 3)).astype(np.float32),
        depth=r.uniform(1.5, 4.5, size=(batch, size, size, 1)).astype(np.float32),
        supports=r.normal(size=(batch, shots, size, size, 3)).astype(np.float32), masks=masks,
        seeds=place_seed_points_batch(masks, feature_grid_size(size), avg_sp_area=avg_sp_area))


def setup_jax(args, dtype: str, x: dict) -> tuple[dict, dict]:
    """(row metadata, {"full": call, "query": call}) of the compiled JAX episode and cached-support query."""
    model = models.build("fsgnet", fss_name=args.fss, dtype=dtype, internal_size=args.internal_size,
                         width_classes=args.width_classes)
    template, _ = torch_import.template("fsgnet", model, inputs=(
        x["rgb"][:1], x["depth"][:1], x["supports"][:1], x["masks"][:1], x["seeds"][:1]))
    variables = jax.device_put(random_like(template))
    opts = RUN_FAST  # the Predictor's programs: these options, variables fixed (`BoundProgram`)
    if args.plain_jit:  # the variables passed on every call, leaf by leaf
        def jit(f):
            jitted = jax.jit(f, compiler_options=opts)
            call = functools.partial(jitted, variables)
            call.lower = functools.partial(jitted.lower, variables)
            return call
    else:
        jit = lambda f: BoundProgram(f, variables, compiler_options=opts)  # noqa: E731
    full = jit(lambda v, *a: model.apply(v, *a, train=False))
    encode = jit(lambda v, *a: model.apply(v, *a, method=model.encode_support))
    query = jit(lambda v, *a: model.apply(v, *a, method=model.predict_with_support))
    ep_args = (x["rgb"], x["depth"], x["supports"], x["masks"], x["seeds"])
    t0 = time.perf_counter()
    full_mem = full.lower(*ep_args).compile()
    code = encode(x["supports"], x["masks"], x["seeds"])
    query_mem = query.lower(x["rgb"], x["depth"], code).compile()
    # the calls run jit's own cached executables (compiled by the first, untimed call)
    full_c, query_c = full, query
    compile_s = time.perf_counter() - t0
    meta = {"framework": "jax", "malloc_tuning": malloc_tuning.applied, "dtype": dtype, "compile_s": compile_s,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "compiler_options": dict(opts),
            "program": "plain jax.jit" if args.plain_jit else "BoundProgram",
            "episode_mem_mb": jax_memory_mb(full_mem), "cached_query_mem_mb": jax_memory_mb(query_mem)}
    return meta, {"full": lambda: jax.block_until_ready(full_c(*ep_args)),
                  "query": lambda: jax.block_until_ready(query_c(x["rgb"], x["depth"], code))}


def setup_torch(args, dtype: str, x: dict, threads: int, device: str = "cpu") -> tuple[dict, dict] | None:
    """As `setup_jax` for the PyTorch modules at `threads` intra-op threads (set before every call), on
    `device` ('cpu' or 'cuda'; a CUDA call waits for its kernels)."""
    if args.fss not in ("prototype_fss", "asgnet"):
        return None
    try:
        import torch
    except ImportError:
        return None
    from fsg_jax.testing import torch_reference as tr

    torch.set_num_threads(threads)
    tdtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype]
    if args.fss == "asgnet":
        from fsg_jax.testing.torch_fewshot import ASGNetRef

        torch.manual_seed(0)
        fss = tr.randomize_(ASGNetRef((3, 4, 6, 3), 64, 64, rd=256))
    else:
        fss = tr.TorchPrototypeFSS(16)
    m = tr.TorchFSGNet(fss, tr.TorchBackbone(internal_size=args.internal_size),
                       tr.TorchDepthLogitsHead((3, 32, 64, 128, 256, 512, 18)),
                       tr.TorchDepthLogitsHead((3, 16, 32, 64, 128, 256, args.width_classes)),
                       tr.TorchQuality(internal_size=args.internal_size)).eval().to(device=device, dtype=tdtype)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=tdtype)  # noqa: E731
    rgb, depth = t(np.moveaxis(x["rgb"], -1, 1)), t(np.moveaxis(x["depth"], -1, 1))
    sup, masks = t(np.moveaxis(x["supports"], -1, 2)), t(x["masks"])
    seeds = (torch.from_numpy(x["seeds"]).long().to(device),) if args.fss == "asgnet" else ()
    support_args = (sup, masks) + seeds

    def call(fn, *a):
        def run():
            torch.set_num_threads(threads)
            with torch.inference_mode():
                out = fn(*a)
            if device != "cpu":
                torch.cuda.synchronize()
            return out
        return run

    rss0 = max_rss_mb()
    if device != "cpu":
        torch.cuda.reset_peak_memory_stats()
    call(m, rgb, depth, *support_args)()
    rss1 = max_rss_mb() if device == "cpu" else rss0 + torch.cuda.max_memory_allocated() / 2**20  # device peak
    proto = call(m.fss.encode_support, *support_args)()
    meta = {"framework": f"torch/{threads}t" if device == "cpu" else f"torch/{device}", "threads": threads,
            "dtype": dtype, "compile_s": 0.0,
            "episode_mem_mb": rss1 - rss0, "cached_query_mem_mb": None}
    return meta, {"full": call(m, rgb, depth, *support_args), "query": call(m.predict_with_support, rgb, depth, proto)}


def _torch_setup(args, dtype, x, threads):
    """In the child: the PyTorch side, whose handle runs 'full' / 'query' and returns its (wall, cpu) s."""
    side = setup_torch(args, dtype, x, threads)
    if side is None:
        return None

    def handle(what):
        t, c = time.perf_counter(), time.process_time()
        side[1][what]()
        return time.perf_counter() - t, time.process_time() - c

    return side[0], handle


def setup_torch_process(args, dtype: str, x: dict, threads: int):
    """The PyTorch side in a fresh process on glibc's default malloc (FSG_JAX_MALLOC_TUNING=0), as
    upstream runs; each call is one request over a pipe (the reply carries the child's CPU seconds)."""
    from own_process import OwnProcess

    proc = OwnProcess(_torch_setup, args, dtype, x, threads)
    if proc.meta is None:
        return None
    meta = {**proc.meta, "framework": proc.meta["framework"] + " (own process, default malloc)",
            "malloc_tuning": False}

    def call(what):
        def run():
            return proc.call(what)
        run.remote = True
        return run

    return meta, {"full": call("full"), "query": call("query")}, proc.close


def measure(sides: list, args, batch: int) -> list[dict]:
    """Time every side's full episode and cached query round-robin; one result row per side."""
    fns = {(i, k): fn for i, (_, calls) in enumerate(sides) for k, fn in calls.items()}
    best, median, cpu = timed_interleaved(fns, args.min_runs, args.min_seconds)
    rows = []
    for i, (meta, _) in enumerate(sides):
        full, query = best[(i, "full")], best[(i, "query")]
        rows.append({**meta, "episode_per_s": batch / full, "cached_query_per_s": batch / query,
                     "episode_per_s_median": batch / median[(i, "full")],
                     "cached_query_per_s_median": batch / median[(i, "query")],
                     "cached_over_full": query / full,
                     "episode_cpu_s": cpu[(i, "full")] / batch, "cached_query_cpu_s": cpu[(i, "query")] / batch})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--paper", action="store_true", help="721 x 721 query, internal size 512, 5 shots")
    p.add_argument("--size", type=int, default=65, help="query size of the quick run")
    p.add_argument("--internal-size", type=int, default=48, help="Backbone/Quality internal size (quick run)")
    p.add_argument("--shots", type=int, default=5)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--width-classes", type=int, default=15)
    p.add_argument("--fss", default="asgnet", choices=list(models.FEW_SHOT_NAMES))
    p.add_argument("--avg-sp-area", type=int, default=None,
                   help="feature-grid cells per superpixel seed (default: upstream's 100 at 91 x 91, scaled "
                        "by the grid's area)")
    p.add_argument("--threads", default=None,
                   help="comma-separated PyTorch intra-op thread counts, each measured (default: 1 and all cpus; "
                        "on a loaded machine one thread can be much faster); the speed-up uses the fastest")
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--no-torch", action="store_true")
    p.add_argument("--plain-jit", action="store_true",
                   help="plain jax.jit programs taking the variables leaf by leaf on every call, instead of the "
                        "Predictor's fsg_jax.inference.BoundProgram")
    p.add_argument("--torch-sides", default="shared,process",
                   help="comma-separated: 'shared' = PyTorch in this process (with fsg_jax's malloc settings), "
                        "'process' = PyTorch in its own process on glibc's default malloc, as upstream runs")
    p.add_argument("--min-runs", type=int, default=3)
    p.add_argument("--min-seconds", type=float, default=1.0)
    p.add_argument("--out", default="benchmarks/results/inference.json")
    args = p.parse_args(argv)
    malloc_tuning.apply_if_enabled()  # this program's opt-in, before JAX starts its threads (see the docstring)
    if args.paper:
        args.size, args.internal_size = 721, 512
    if args.avg_sp_area is None:
        args.avg_sp_area = max(1, round(100 * (feature_grid_size(args.size) / 91) ** 2))
    x = make_inputs(args.batch, args.size, args.shots, args.avg_sp_area)
    rows = []
    threads = sorted({int(t) for t in (args.threads or f"1,{os.cpu_count() or 1}").split(",")})
    device = f"{jax.devices()[0].platform} x{len(jax.devices())}, {os.cpu_count()} cpus"
    if malloc_tuning.applied:  # the process's malloc, which the PyTorch side shares (fsg_jax.malloc_tuning)
        device += ", fsg_jax malloc tuning on (both frameworks)"
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)

    def add(row):  # print and save each row as soon as it is measured (long --paper runs)
        rows.append(row)
        print(json.dumps(row), flush=True)
        with open(args.out, "w") as f:
            json.dump({"config": vars(args), "device": device, "partial": True, "rows": rows}, f, indent=2)

    torch_sides = [] if args.no_torch else args.torch_sides.split(",")
    for dtype in args.dtypes.split(","):
        sides, closers = [setup_jax(args, dtype, x)], []
        for n in threads:
            if "shared" in torch_sides:
                side = setup_torch(args, dtype, x, n)
                if side is not None:
                    sides.append(({**side[0], "malloc_tuning": malloc_tuning.applied}, side[1]))
            if "process" in torch_sides:
                side = setup_torch_process(args, dtype, x, n)
                if side is not None:
                    sides.append(side[:2])
                    closers.append(side[2])
        for row in measure(sides, args, args.batch):
            add(row)
        for close in closers:
            close()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"FSG-Net inference, query {args.size}x{args.size}, internal {args.internal_size}, K={args.shots}, "
          f"batch {args.batch}, fss={args.fss}, {device}, load average {load}")
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    print(f"{'framework':9} {'dtype':9} {'episodes/s':>10} {'(median)':>8} {'cached q/s':>10} {'(median)':>8} "
          f"{'cached/full':>11} {'ep cpu s':>8} {'q cpu s':>8} {'ep MB':>8} {'q MB':>8} {'compile s':>9}")
    for r in rows:
        print(f"{r['framework']:9} {r['dtype']:9} {r['episode_per_s']:10.3f} {r['episode_per_s_median']:8.3f} "
              f"{r['cached_query_per_s']:10.3f} {r['cached_query_per_s_median']:8.3f} "
              f"{r['cached_over_full']:11.2f} {r['episode_cpu_s']:8.3f} {r['cached_query_cpu_s']:8.3f} "
              f"{fmt(r['episode_mem_mb'], '8.1f')} {fmt(r['cached_query_mem_mb'], '8.1f')} {r['compile_s']:9.1f}")
    for dtype in args.dtypes.split(","):
        j = [r for r in rows if r["framework"] == "jax" and r["dtype"] == dtype]
        for own in (False, True):
            t = [r for r in rows if r["framework"].startswith("torch") and r["dtype"] == dtype
                 and ("own process" in r["framework"]) == own]
            if not (j and t):
                continue
            print(f"vs PyTorch {'in its own process, default malloc' if own else 'in this process (headline: same allocator)'}:")
            for stat in ("", "_median"):
                ep, q = f"episode_per_s{stat}", f"cached_query_per_s{stat}"
                best_ep, best_q = max(t, key=lambda r: r[ep]), max(t, key=lambda r: r[q])
                print(f"  jax/torch speed-up ({dtype}, {'best' if not stat else 'median'} runs, vs the fastest torch "
                      f"thread count): episode {j[0][ep] / best_ep[ep]:.2f}x ({best_ep['framework']}), "
                      f"cached query {j[0][q] / best_q[q]:.2f}x ({best_q['framework']})")
    with open(args.out, "w") as f:
        json.dump({"config": vars(args), "device": device, "load_average": load, "rows": rows}, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
