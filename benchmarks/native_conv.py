"""3x3 "same" convolutions: XLA's (`lax.conv_general_dilated`) against the native kernels
(`fsg_jax.models.cpu.native_conv`) and PyTorch's (oneDNN, if installed), forward, input gradient and kernel
gradient, in the same run.

    PYTHONPATH=. python benchmarks/native_conv.py                      # FSG-Net UNet levels, batch 4
    PYTHONPATH=. python benchmarks/native_conv.py --shapes 4x512x8x8,4x361x32x32 --threads 2

Times are the minimum of `--runs` calls, the sides alternating. Each row also gives the relative L2
difference of the native results from XLA's. This is where `native_conv`'s thresholds come from.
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
import numpy as np  # noqa: E402

from fsg_jax import native  # noqa: E402
from fsg_jax.models.cpu import native_conv  # noqa: E402

# N x side x Cin x Cout: the paper-size Backbone (512 px internal) and Width / Angle (721 px) levels.
DEFAULT_SHAPES = ("4x512x8x8,4x512x16x8,4x256x16x16,4x256x32x16,4x128x32x32,4x64x64x64,4x64x128x64,"
                  "4x721x16x16,4x361x32x32,4x180x64x64,4x90x128x128,4x45x256x128,4x90x256x64")
PARTS = ("forward", "input_grad", "kernel_grad")


def xla_fns():
    conv = native_conv.direct_conv3x3
    return {"forward": jax.jit(conv),
            "input_grad": jax.jit(lambda x, w, g: jax.vjp(lambda a: conv(a, w), x)[1](g)[0]),
            "kernel_grad": jax.jit(lambda x, w, g: jax.vjp(lambda b: conv(x, b), w)[1](g)[0])}


def native_fns():
    return {"forward": jax.jit(native_conv.conv3x3),
            "input_grad": jax.jit(native_conv.input_grad),
            "kernel_grad": jax.jit(native_conv.kernel_grad)}


def torch_fns(x, w, g, threads):
    try:
        import torch
    except ImportError:
        return None
    if threads:
        torch.set_num_threads(threads)
    tx = torch.from_numpy(np.ascontiguousarray(np.asarray(x).transpose(0, 3, 1, 2)))
    tw = torch.from_numpy(np.ascontiguousarray(np.asarray(w).transpose(3, 2, 0, 1)))
    tg = torch.from_numpy(np.ascontiguousarray(np.asarray(g).transpose(0, 3, 1, 2)))

    def backward(mask):
        def run():
            with torch.no_grad():
                return torch.ops.aten.convolution_backward(tg, tx, tw, None, (1, 1), (1, 1), (1, 1), False, (0, 0),
                                                           1, mask)
        return run

    def forward():
        with torch.no_grad():
            return torch.conv2d(tx, tw, padding=1)

    return {"forward": forward, "input_grad": backward((True, False, False)),
            "kernel_grad": backward((False, True, False))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shapes", default=DEFAULT_SHAPES, help="comma-separated NxSIDExCINxCOUT")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (0: torch's default)")
    p.add_argument("--out", default="benchmarks/results/native_conv.json")
    args = p.parse_args(argv)
    fsg_jax.malloc_tuning.apply_if_enabled()  # the benchmark opts in (importing fsg_jax never applies it)
    if not native.available():
        print(f"native kernels unavailable: {native.status()}")
        return 1
    xla, nat = xla_fns(), native_fns()
    rows = []
    print(f"{'shape':>14} {'part':>11} {'XLA ms':>8} {'native ms':>9} {'torch ms':>8} {'x vs XLA':>8} "
          f"{'x vs torch':>10} {'rel diff':>8}", flush=True)
    for spec in args.shapes.split(","):
        n, side, c, co = (int(v) for v in spec.split("x"))
        r = np.random.default_rng(0)
        x = r.standard_normal((n, side, side, c)).astype(np.float32)
        w = (r.standard_normal((3, 3, c, co)) / np.sqrt(9 * c)).astype(np.float32)
        g = r.standard_normal((n, side, side, co)).astype(np.float32)
        x, w, g = jax.device_put((x, w, g))
        tfns = torch_fns(x, w, g, args.threads)
        for part in PARTS:
            a = (x, w) if part == "forward" else (x, w, g)
            sides = {"xla": lambda f=xla[part]: f(*a), "native": lambda f=nat[part]: f(*a)}
            if tfns:
                sides["torch"] = tfns[part]
            outs = {k: jax.block_until_ready(f()) for k, f in sides.items() if k != "torch"}
            if tfns:
                sides["torch"]()
            times = {k: [] for k in sides}
            for _ in range(args.runs):
                for k, f in sides.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(f())
                    times[k].append(time.perf_counter() - t0)
            ms = {k: 1e3 * min(v) for k, v in times.items()}
            ref = np.asarray(outs["xla"], np.float64)
            diff = float(np.linalg.norm(np.asarray(outs["native"], np.float64) - ref) / np.linalg.norm(ref))
            row = {"shape": spec, "part": part, "xla_ms": ms["xla"], "native_ms": ms["native"],
                   "torch_ms": ms.get("torch"), "rel_diff": diff}
            rows.append(row)
            t = ms.get("torch")
            print(f"{spec:>14} {part:>11} {ms['xla']:8.2f} {ms['native']:9.2f} "
                  f"{(t if t else float('nan')):8.2f} {ms['xla'] / ms['native']:7.2f}x "
                  f"{(t / ms['native'] if t else float('nan')):9.2f}x {diff:8.1e}", flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"device": f"{jax.devices()[0].platform}, {os.cpu_count()} cpus", "torch_threads": args.threads,
                   "malloc_tuning": fsg_jax.malloc_tuning.applied, "library": native.status(), "rows": rows},
                  f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
