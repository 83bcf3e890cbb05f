"""`make demo`: the synthetic end-to-end demo.

Today it runs the data pipeline end to end: generate a small synthetic GraspNet-format dataset (pybullet
clutter, 20 scenes x 8 frames), convert it to the offline array_record dataset and inspect it (summary +
a picture). Training and evaluation stages join as they land.

    python -m fsg_jax.demo --out demo_out
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _step(name: str):
    print(f"\n== {name} ==", flush=True)
    return time.perf_counter()


def generate(root: str, seed: int, workers: int) -> str:
    """The synthetic GraspNet-format dataset (20 scenes x 8 frames; kept if already complete)."""
    from fsg_jax.data import synthetic

    if not os.path.isfile(os.path.join(root, "synthetic.json")):
        synthetic.generate(root, synthetic.default_scene_ids(20), seed=seed, workers=workers, force=True)
    return "synthetic"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="fsg_jax synthetic end-to-end demo")
    ap.add_argument("--out", default="demo_out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    root, data = os.path.join(args.out, "graspnet"), os.path.join(args.out, "dataset")
    t = _step("1. GraspNet-format data")
    kind = generate(root, args.seed, args.workers)
    print(f"{kind} dataset at {root} ({time.perf_counter() - t:.1f} s)")

    t = _step("2. convert: 6-DoF labels -> rects and owner/angle/width maps")
    from fsg_jax.data.convert import ConvertParams, convert

    path = convert(root, data, params=ConvertParams(), workers=args.workers)
    print(f"offline dataset at {path} ({time.perf_counter() - t:.1f} s)")

    _step("3. inspect")
    from fsg_jax.cli import main as cli

    rc = cli(["inspect", data, "--png", os.path.join(args.out, "inspect.png")])
    print(f"\ndemo done: see {os.path.join(args.out, 'inspect.png')}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
