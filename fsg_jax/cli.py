"""The `fsg-jax` command line. Each subcommand lives next to the code it drives.

A subcommand module exposes `add_arguments(parser)` and `run(args) -> int`; it is imported only when used,
so `fsg-jax convert` never pays for importing JAX.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from fsg_jax import malloc_tuning

# name -> (module, one-line help). Modules are imported lazily.
COMMANDS: dict[str, tuple[str, str]] = {
    "convert": ("fsg_jax.data.convert", "convert a GraspNet-format root into the offline array_record dataset"),
    "inspect": ("fsg_jax.data.inspect", "print an offline dataset's splits and classes and draw one frame"),
    "import-weights": ("fsg_jax.models.import_cli", "convert an upstream PyTorch checkpoint (a state dict or a whole pickled nn.Module, read without running it) into an orbax checkpoint"),
    "synth": ("fsg_jax.data.synthetic", "write a synthetic GraspNet-format dataset (pybullet clutter, rendered RGB-D, grasp labels)"),
    "train": ("fsg_jax.train.cli", "train one stage of FSG-Net from an experiments/*.py config"),
    "tables": ("fsg_jax.eval.cli", "evaluate every Table II row (or load its episodes) and write Table II + the few-shot table"),
    "predict": ("fsg_jax.predict_cli", "predict one semantic grasp per query image from 5 support image+mask pairs, or with --model grconvnet|ggcnn|ggcnn2 a released baseline's class-agnostic grasp (JSON; optional overlay)"),
    "plot": ("fsg_jax.train.plot", "draw a work dir's training curves (metrics.jsonl) to a PNG"),
    "sim-trials": ("fsg_jax.sim.trials", "simulated robot trials (paper §VI-C): grasp novel objects with a parallel-jaw gripper in pybullet"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fsg-jax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        # Arguments are declared by the module itself; importing it here is cheap (no JAX at import).
        importlib.import_module(module_name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    # The program opts in to glibc malloc settings that make XLA:CPU faster, before JAX starts its threads
    # (`fsg_jax.malloc_tuning`; FSG_JAX_MALLOC_TUNING=0 keeps glibc's defaults). Importing never does.
    malloc_tuning.apply_if_enabled()
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    module = importlib.import_module(args._module)
    # `fsg-jax train` takes ml_collections-style `--config.key=value` overrides; nothing else takes extras.
    if extra and not (getattr(module, "ACCEPTS_CONFIG_OVERRIDES", False)
                      and all(e.startswith("--config.") for e in extra)):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    args.overrides = extra
    try:
        return int(module.run(args) or 0)
    # our documented input errors, and the file system's (a read-only or full disk; they name the path): one line
    except (OSError, ValueError, FloatingPointError) as err:
        print(f"fsg-jax {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
