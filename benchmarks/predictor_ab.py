"""A / B of the `Predictor` between two source trees: cached-query and episode calls per second.

Each side runs in its own process on its tree (``PYTHONPATH=TREE``), the sides alternating round by round
(A, B, A, B, ...) on the same machine, the same thread count and glibc's default malloc on both sides, so
load drifts hit both alike. One side: a small FSG-Net (ASGNet few-shot module, 97 px by default) with
random weights, `encode_support` once, then `calls` timed calls each of `predict` (the cached query,
host decoding included) and `predict_episodes` (the whole episode) after two warm-up calls.

    python benchmarks/predictor_ab.py --a /path/to/old/tree --b . --json benchmarks/results/predictor_ab.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

# the side's program, run with the tree on PYTHONPATH; prints one JSON line
SIDE = r"""
import json, sys, time
import jax
import numpy as np
from fsg_jax import models
from fsg_jax.inference import Predictor

size, calls = int(sys.argv[1]), int(sys.argv[2])
parts = dict(backbone={"filters": (4, 8, 16, 32, 64), "internal_size": 64}, angle={"filters": (4, 8, 16, 32, 64)},
             width={"filters": (4, 8, 16, 32, 64)}, quality={"filters": (8, 8, 8)})
fss = {"layers": (1, 1, 1, 1), "width": 8, "stem_width": 8, "reduce_dim": 64, "build_layer4": False}
try:
    fsg = models.build("fsgnet", fss_name="asgnet", fss=fss, **parts)
except (TypeError, ValueError):  # trees before the build(fss_name=, fss=) names
    fsg = models.build("fsgnet", fss="asgnet", fss_overrides=fss, **parts)
rng = np.random.default_rng(0)
s, k = size, 5
rgb = rng.integers(0, 256, (1, s, s, 3)).astype(np.float32)
depth = rng.uniform(300, 700, (1, s, s)).astype(np.float32)
supports = rng.integers(0, 256, (1, k, s, s, 3)).astype(np.float32)
masks = np.zeros((1, k, s, s), np.float32)
masks[..., s // 3: 2 * s // 3, s // 3: 2 * s // 3] = 1
variables = fsg.init(jax.random.PRNGKey(0), rgb, depth[..., None], supports, masks, np.zeros((1, k, 5, 2), np.int32))
cam = np.array([[300.0, 0, s / 2], [0, 300.0, s / 2], [0, 0, 1]])
p = Predictor(fsg, variables, batch_size=1)
code = p.encode_support(supports[0], masks[0])
out = {}
for name, call in (("cached_query", lambda: p.predict(rgb, depth, code, cam)),
                   ("episode", lambda: p.predict_episodes(rgb, depth, supports, masks, None, cam))):
    call(); call()
    wall, cpu = [], []
    for _ in range(calls):
        t, c = time.perf_counter(), time.process_time()
        call()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    out[name] = {"wall_s": wall, "cpu_s": cpu}
print(json.dumps(out))
"""


def run_side(tree: str, size: int, calls: int) -> dict:
    env = {**os.environ, "PYTHONPATH": os.path.abspath(tree), "FSG_JAX_MALLOC_TUNING": "0"}
    res = subprocess.run([sys.executable, "-c", SIDE, str(size), str(calls)], env=env, capture_output=True,
                         text=True, cwd=os.path.abspath(tree))
    if res.returncode:
        raise SystemExit(f"side {tree} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def git_rev(tree: str) -> str:
    r = subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return r.stdout.strip() or "?"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", required=True, help="tree A (the baseline)")
    ap.add_argument("--b", default=".", help="tree B (default: this tree)")
    ap.add_argument("--size", type=int, default=97)
    ap.add_argument("--calls", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    sides = {"A": {"tree": args.a, "rev": git_rev(args.a), "runs": []},
             "B": {"tree": args.b, "rev": git_rev(args.b), "runs": []}}
    for r in range(args.rounds):
        for name, side in sides.items():
            t = time.perf_counter()
            side["runs"].append(run_side(side["tree"], args.size, args.calls))
            print(f"round {r + 1}/{args.rounds} {name} ({side['rev']}): {time.perf_counter() - t:.0f} s "
                  f"(load {os.getloadavg()[0]:.1f})", file=sys.stderr, flush=True)
    rows = []
    for prog in ("cached_query", "episode"):
        cells = {}
        for name, side in sides.items():
            wall = [w for run in side["runs"] for w in run[prog]["wall_s"]]
            cpu = [c for run in side["runs"] for c in run[prog]["cpu_s"]]
            cells[name] = {"per_s_median": 1.0 / statistics.median(wall), "per_s_best": 1.0 / min(wall),
                           "cpu_ms_median": 1e3 * statistics.median(cpu)}
        rows.append({"program": prog, **cells, "b_over_a_median": cells["B"]["per_s_median"] / cells["A"]["per_s_median"]})
    print(f"\n| program | A {sides['A']['rev']} calls/s (median, best) | B {sides['B']['rev']} calls/s (median, best) "
          "| B / A | CPU ms per call A / B |\n|---|---|---|---|---|")
    for row in rows:
        a, b = row["A"], row["B"]
        print(f"| {row['program']} | {a['per_s_median']:.1f}, {a['per_s_best']:.1f} | {b['per_s_median']:.1f}, "
              f"{b['per_s_best']:.1f} | {row['b_over_a_median']:.2f} | {a['cpu_ms_median']:.1f} / {b['cpu_ms_median']:.1f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"size": args.size, "calls": args.calls, "rounds": args.rounds, "cpus": os.cpu_count(),
                       "load_end": os.getloadavg()[0], "A": {k: v for k, v in sides["A"].items() if k != "runs"},
                       "B": {k: v for k, v in sides["B"].items() if k != "runs"}, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
