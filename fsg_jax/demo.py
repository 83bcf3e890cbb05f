"""`make demo`: the synthetic end-to-end demo.

Today it runs the data pipeline end to end: generate a small GraspNet-format dataset (the synthetic
generator when available, else the built-in fixture), convert it to the offline array_record dataset and
inspect it (summary + a picture). Training and evaluation stages join as they land.

    python -m fsg_jax.demo --out demo_out
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time


def _step(name: str):
    print(f"\n== {name} ==", flush=True)
    return time.perf_counter()


def generate(root: str, seed: int) -> str:
    if importlib.util.find_spec("fsg_jax.data.synthetic") is not None:
        from fsg_jax.data import synthetic

        if not os.path.isdir(os.path.join(root, "scenes")):
            synthetic.generate(root, seed=seed, **synthetic.DEMO_SIZES) if hasattr(synthetic, "DEMO_SIZES") else synthetic.generate(root, seed=seed)
        return "synthetic"
    from fsg_jax.data.fixture import write_fixture

    if not os.path.isdir(os.path.join(root, "scenes")):
        write_fixture(root, seed=seed)
    return "fixture"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="fsg_jax synthetic end-to-end demo")
    ap.add_argument("--out", default="demo_out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    root, data = os.path.join(args.out, "graspnet"), os.path.join(args.out, "dataset")
    t = _step("1. GraspNet-format data")
    kind = generate(root, args.seed)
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
