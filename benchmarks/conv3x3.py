"""3x3 convolutions on XLA:CPU: direct (`lax.conv_general_dilated`) against Winograd F(4x4, 3x3)
(`fsg_jax.models.cpu.winograd`), forward only (inference) and forward + gradient, in the same run.

    PYTHONPATH=. python benchmarks/conv3x3.py                # the shapes of FSG-Net's trunk and heads
    PYTHONPATH=. python benchmarks/conv3x3.py --shapes 1x91x256x256d2,4x128x32x32

Each case is a (BN-scale + ReLU) -> conv -> (scale + ReLU) block as in the models, so the transforms fuse
with their neighbours as they do there. Times are the minimum of `--runs` calls, the two variants
alternating. Also reports compile seconds and the relative L2 difference between the two outputs.
This is where `winograd.applies`'s thresholds come from.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import fsg_jax.malloc_tuning  # noqa: E402  (main opts in to the malloc settings)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fsg_jax.models.cpu import winograd  # noqa: E402
from fsg_jax.xla_options import RUN_FAST  # noqa: E402

# N x side x Cin x Cout [d dilation]: ResNet stem / layer1 / layer2 / layer3 at 721 px, UNet levels.
DEFAULT_SHAPES = ("1x361x64x64,1x361x64x128,1x181x64x64,1x91x128x128,1x91x256x256d2,1x721x32x32,1x721x64x32,"
                  "1x360x64x64,1x360x128x64,1x180x128x128,1x180x256x128,1x90x256x256,1x90x512x256,1x45x256x256,"
                  "1x23x256x256,4x128x32x32,4x64x64x64,4x256x16x16,4x180x64x64,4x90x128x128")


def parse_shape(s: str):
    s, _, d = s.partition("d")
    n, side, c, co = (int(v) for v in s.split("x"))
    return n, side, c, co, int(d or 1)


def block(conv, grad: bool):
    def f(x, w, s1, s2):
        return jax.nn.relu(conv(jax.nn.relu(x * s1 + s1), w) * s2 + s2)

    return jax.jit(jax.grad(lambda *a: jnp.sum(f(*a)), argnums=(0, 1)) if grad else f, compiler_options=RUN_FAST)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shapes", default=DEFAULT_SHAPES, help="comma-separated NxSIDExCINxCOUT[dDIL]")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--no-grad", action="store_true", help="forward only")
    p.add_argument("--out", default="benchmarks/results/conv3x3.json")
    args = p.parse_args(argv)
    fsg_jax.malloc_tuning.apply_if_enabled()  # the benchmark opts in (importing fsg_jax never applies it)
    rows = []
    print(f"{'shape':>18} {'mode':>8} {'direct ms':>10} {'winograd ms':>11} {'speed-up':>8} "
          f"{'compile s':>11} {'rel diff':>8}", flush=True)
    for spec in args.shapes.split(","):
        n, side, c, co, d = parse_shape(spec)
        r = np.random.default_rng(0)
        x = jnp.asarray(r.normal(size=(n, side, side, c)).astype(np.float32))
        w = jnp.asarray((r.normal(size=(3, 3, c, co)) / np.sqrt(9 * c)).astype(np.float32))
        s1 = jnp.asarray(r.uniform(0.5, 1.5, c).astype(np.float32))
        s2 = jnp.asarray(r.uniform(0.5, 1.5, co).astype(np.float32))
        pads = ((d, d), (d, d))
        for grad in ([False] if args.no_grad else [False, True]):
            fns, compile_s, outs = {}, {}, {}
            for name, conv in (("direct", winograd.direct_conv3x3), ("winograd", winograd.conv3x3)):
                fn = block(lambda a, b, conv=conv: conv(a, b, pads, d), grad)
                t0 = time.perf_counter()
                fns[name] = fn.lower(x, w, s1, s2).compile()
                compile_s[name] = time.perf_counter() - t0
                outs[name] = jax.block_until_ready(fns[name](x, w, s1, s2))
            times = {k: [] for k in fns}
            for _ in range(args.runs):
                for k, fn in fns.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(x, w, s1, s2))
                    times[k].append(time.perf_counter() - t0)
            a = np.concatenate([np.ravel(v) for v in jax.tree_util.tree_leaves(outs["winograd"])])
            b = np.concatenate([np.ravel(v) for v in jax.tree_util.tree_leaves(outs["direct"])])
            row = {"shape": spec, "mode": "fwd+grad" if grad else "forward",
                   "direct_ms": 1e3 * min(times["direct"]), "winograd_ms": 1e3 * min(times["winograd"]),
                   "compile_s": compile_s, "rel_diff": float(np.linalg.norm(a - b) / np.linalg.norm(b))}
            row["speedup"] = row["direct_ms"] / row["winograd_ms"]
            rows.append(row)
            print(f"{spec:>18} {row['mode']:>8} {row['direct_ms']:10.2f} {row['winograd_ms']:11.2f} "
                  f"{row['speedup']:7.2f}x {compile_s['direct']:5.1f}/{compile_s['winograd']:5.1f} "
                  f"{row['rel_diff']:8.1e}", flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"device": f"{jax.devices()[0].platform}, {os.cpu_count()} cpus",
                   "malloc_tuning": fsg_jax.malloc_tuning.applied, "rows": rows}, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
