"""`fsg-jax train --config experiments/X.py[:arg] --workdir W [--config.key=value ...]`.

Runs one stage (the config's `stage`). Running the same command again resumes from W/ckpt; a stage's
earlier-stage weights come from `config.init.<module>` (work dirs of those stages). Overrides keep each
field's type and the whole config is validated before anything is built (`fsg_jax.train.config`): a bad
key, type or range is one error line naming the key (exit status 2).

Several processes (docs/scale-out.md): every process runs the same command with ``--coordinator HOST:PORT
--num-processes N --process-id I`` (or none of them where `jax.distributed` detects the cluster) and the
same shared --workdir; the global batch is split over the processes, process 0 writes metrics.jsonl and
the progress bar, orbax writes each checkpoint once. A process that dies ends the others with an error
line; rerunning all of them resumes.
"""

from __future__ import annotations

import argparse
import sys

from fsg_jax.train import distributed

ACCEPTS_CONFIG_OVERRIDES = True  # fsg_jax.cli passes the --config.key=value items as args.overrides


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment config file, optionally with :arg (e.g. :quick)")
    parser.add_argument("--workdir", required=True, help="work dir: checkpoints, metrics.jsonl, config.json")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--allow-config-changes", action="store_true",
                        help="resume W/ckpt with changed config values (each recorded in W/config_history.jsonl; "
                             "config.json keeps the original)")
    distributed.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from fsg_jax.train.config import load_config

    config = load_config(args.config, getattr(args, "overrides", []))
    distributed.initialize_from_args(args)  # before any JAX computation
    with distributed.exit_on_failure("train"):
        from fsg_jax.train.run_guards import Stopped
        from fsg_jax.train.trainer import train

        try:
            out = train(config, args.workdir, progress=not args.no_progress, allow_changes=args.allow_config_changes)
        except Stopped as stop:
            print(f"fsg-jax train: {stop}", file=sys.stderr)
            return stop.exit_status
        except KeyboardInterrupt:  # before the loop: nothing trained since the last checkpoint
            print(f"fsg-jax train: interrupted before the first step; {args.workdir} keeps its last checkpoint",
                  file=sys.stderr)
            return 130
    if not distributed.is_primary():
        return 0
    last = ", ".join(f"{k} {v:.4g}" for k, v in out["last_metrics"].items())
    val = ", ".join(f"{k} {v:.4g}" for k, v in out["val"].items())
    print(f"{config.stage}: step {out['step']}: train {last}" + (f"; val {val}" if val else ""))
    return 0
