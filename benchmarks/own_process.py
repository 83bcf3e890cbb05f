"""A benchmark side in its own process on glibc's default malloc, as upstream's scripts run."""

from __future__ import annotations

import multiprocessing as mp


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
    """`setup(*args) -> (meta, handle) | None` run in a spawned process (`setup` must be a module-level
    function). The child keeps glibc's default malloc: importing fsg_jax changes nothing, and only a
    benchmark's `main` opts in (`fsg_jax.malloc_tuning.apply_if_enabled`), which a spawned child does not
    run. `meta` is None when setup returned None; `call(request)` is one round trip; `close()` ends it."""

    def __init__(self, setup, *args):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, setup, args), daemon=True)
        self._proc.start()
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
