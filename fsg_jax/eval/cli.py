"""`fsg-jax tables --config experiments/table2.py[:quick] --out DIR`: every Table II row and FSS-table entry
(`fsg_jax.eval.run_tables`); DIR is resumable and locked for the run (one writer)."""

from __future__ import annotations

import contextlib
import sys

from fsg_jax.data.output_files import check_replaceable, hold_lock
from fsg_jax.train import distributed

ACCEPTS_CONFIG_OVERRIDES = True


def add_arguments(parser) -> None:
    parser.add_argument("--config", required=True, help="experiments/table2.py[:quick]")
    parser.add_argument("--out", required=True, help="output folder (resumable: episodes already there are reused)")
    parser.add_argument("--no-progress", action="store_true")
    distributed.add_arguments(parser)


def run(args) -> int:
    from fsg_jax.eval.run_tables import TABLES_MARKERS, load_table_config, run_tables  # JAX: not for --help

    check_replaceable(args.out, "--out", TABLES_MARKERS, resumable=True)  # resumes only its own output
    config = load_table_config(args.config, getattr(args, "overrides", []))
    distributed.initialize_from_args(args)  # before any JAX computation
    # one writer per --out (process 0 writes it; the others only compute their episodes)
    lock = hold_lock(args.out, "fsg-jax tables") if distributed.is_primary() else contextlib.nullcontext()
    with distributed.exit_on_failure("tables"), lock:
        r = run_tables(config, args.out, progress=not args.no_progress,
                       log=lambda m: print(m, file=sys.stderr, flush=True))
    if distributed.is_primary():
        print(r["paths"]["markdown"].read_text())
    return 0
