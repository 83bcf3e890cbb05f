"""Start a benchmark side in its own process on glibc's default malloc, as upstream's scripts run."""

from __future__ import annotations

import multiprocessing as mp
import os

from fsg_jax import malloc_tuning


def spawn_default_malloc(target, *args):
    """Start `target(connection, *args)` in a spawned process whose `import fsg_jax` leaves malloc alone
    (FSG_JAX_MALLOC_TUNING=0 while it starts). Returns (process, this side's end of the pipe)."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    old = os.environ.get(malloc_tuning.ENV_VAR)
    os.environ[malloc_tuning.ENV_VAR] = "0"  # read when the child imports fsg_jax
    try:
        proc = ctx.Process(target=target, args=(child, *args), daemon=True)
        proc.start()
    finally:
        if old is None:
            del os.environ[malloc_tuning.ENV_VAR]
        else:
            os.environ[malloc_tuning.ENV_VAR] = old
    return proc, parent
