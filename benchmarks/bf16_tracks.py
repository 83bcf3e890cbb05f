"""bfloat16 against float32 training (`make bench-bf16`, issue 30): the loss of every stage's first steps with
`train.compute_dtype` 'float32' and 'bfloat16', from the same variables and the same batches.

    PYTHONPATH=. python benchmarks/bf16_tracks.py [--steps 8] [--stages backbone,...] \
        [--json benchmarks/results/bf16_tracks.json]

Each stage runs the trainer (`fsg_jax.train.trainer.train`, a fresh work dir per side) on its `:quick`
config over the small synthetic 320 x 180 dataset of `benchmarks/input_pipeline.py` (`--tiny`), logging
every step, in the stages' order; a stage that starts from earlier stages (Angle / Width / Quality / Joint)
loads their float32 work dirs on both sides, so the two sides differ only in the compute dtype. The table
gives each step's relative loss difference |bf16 - f32| / |f32|; the JSON keeps both tracks.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
if ROOT not in sys.path and not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

ORDER = ("backbone", "angle", "width", "fss_asgnet", "quality", "joint", "ggcnn", "grconvnet")
INIT_STAGE = {"backbone": "backbone", "fss": "fss_asgnet", "angle": "angle", "width": "width", "quality": "quality"}


def stage_config(name: str, data: str, dtype: str, steps: int, workdirs: dict):
    """`name`'s `:quick` config on `data` (gpu.py's --tiny config) for `steps` logged steps in `dtype`,
    its earlier stages loaded from `workdirs` (float32 runs of this script)."""
    import gpu

    c = gpu.stage_config(name, data, True, dtype)
    c.train.num_steps, c.train.num_epochs, c.train.log_every = steps, None, 1
    c.train.val_every, c.train.val_every_epochs, c.train.val_steps, c.train.ckpt_every = 0, None, 1, steps
    for key in [k for k in c.init if k != "allow_random"]:
        if INIT_STAGE.get(key) in workdirs:
            c.init[key] = workdirs[INIT_STAGE[key]]
        else:
            raise SystemExit(f"--stages: {name} starts from {INIT_STAGE.get(key, key)}; list it before {name}")
    return c


def train_losses(config, workdir: str) -> list[float]:
    from fsg_jax.train import trainer

    trainer.train(config, workdir, progress=False)
    rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    return [float(r["loss"]) for r in rows if r["split"] == "train"]


def summarise(name: str, f32: list[float], bf16: list[float]) -> dict:
    a, b = np.asarray(f32), np.asarray(bf16)
    rel = np.abs(b - a) / np.abs(a)
    return {"stage": name, "float32": f32, "bfloat16": bf16, "rel_diff": rel.tolist(),
            "max_rel_diff": float(rel.max()), "first_rel_diff": float(rel[0]), "last_rel_diff": float(rel[-1])}


def print_table(rows: list[dict]) -> None:
    head = f"{'stage':<11} {'steps':>5} {'f32 first':>10} {'bf16 first':>10} {'f32 last':>10} {'bf16 last':>10} " \
           f"{'max |rel|':>9}"
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['stage']:<11} {len(r['float32']):>5} {r['float32'][0]:>10.4g} {r['bfloat16'][0]:>10.4g} "
              f"{r['float32'][-1]:>10.4g} {r['bfloat16'][-1]:>10.4g} {100 * r['max_rel_diff']:>8.2f}%")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=8, help="logged training steps per side")
    p.add_argument("--stages", default=",".join(ORDER), help="comma-separated experiment names, in training order")
    p.add_argument("--data-dir", default="/tmp/fsg_bf16_data", help="folder for (or with) the synthetic dataset")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    stages = [s for s in args.stages.split(",") if s]
    if set(stages) - set(ORDER):
        p.error(f"--stages: unknown {sorted(set(stages) - set(ORDER))}; known: {','.join(ORDER)}")
    if args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    import jax

    import input_pipeline

    data = input_pipeline.make_data(os.path.abspath(args.data_dir), True)
    rows, t0 = [], time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fsg_bf16_") as tmp:
        workdirs: dict = {}
        for name in stages:
            tracks = {}
            for dtype in ("float32", "bfloat16"):
                w = os.path.join(tmp, f"{name}_{dtype}")
                tracks[dtype] = train_losses(stage_config(name, data, dtype, args.steps, workdirs), w)
                if dtype == "float32":
                    workdirs[name] = w
            rows.append(summarise(name, tracks["float32"], tracks["bfloat16"]))
            print(f"[bf16] {name}: max relative loss difference {100 * rows[-1]['max_rel_diff']:.2f} % "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    out = {"what": "issue 30: bfloat16 vs float32 loss tracks of every stage's first steps (same variables, "
                   "same batches)",
           "method": "benchmarks/bf16_tracks.py (module docstring)", "steps": args.steps,
           "machine": {"device": str(jax.devices()[0]), "jax": jax.__version__, "python": platform.python_version()},
           "elapsed_s": time.perf_counter() - t0, "stages": rows}
    print_table(rows)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json + ".tmp", "w") as f:
            json.dump(out, f, indent=1)
        os.replace(args.json + ".tmp", args.json)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
