"""A benchmark side in its own process on glibc's default malloc, as upstream's scripts run."""

from __future__ import annotations

import multiprocessing as mp
import os

from fsg_jax import malloc_tuning


def _serve(conn, setup, args):
    """Child: `meta, handle = setup(*args)` (None without torch), send meta, then answer each request with
    `handle(request)` until a None request."""
    side = setup(*args)
    conn.send(None if side is None else side[0])
    while side is not None:
        request = conn.recv()
        if request is None:
            break
        conn.send(side[1](request))
    conn.close()


class OwnProcess:
    """`setup(*args) -> (meta, handle) | None` run in a spawned process whose `import fsg_jax` leaves malloc
    alone (FSG_JAX_MALLOC_TUNING=0 while it starts; `setup` must be a module-level function). `meta` is
    None when setup returned None; `call(request)` is one round trip; `close()` ends the process."""

    def __init__(self, setup, *args):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        old = os.environ.get(malloc_tuning.ENV_VAR)
        os.environ[malloc_tuning.ENV_VAR] = "0"  # read when the child imports fsg_jax
        try:
            self._proc = ctx.Process(target=_serve, args=(child, setup, args), daemon=True)
            self._proc.start()
        finally:
            if old is None:
                del os.environ[malloc_tuning.ENV_VAR]
            else:
                os.environ[malloc_tuning.ENV_VAR] = old
        self.meta = self._conn.recv()
        if self.meta is None:
            self._proc.join()

    def call(self, request):
        self._conn.send(request)
        return self._conn.recv()

    def close(self):
        if self.meta is not None:
            self._conn.send(None)
        self._proc.join(timeout=30)
