"""Keep freed memory in the process: glibc's malloc settings that make XLA:CPU's large buffers cheap.

XLA:CPU allocates every program's temporaries and outputs afresh on each call. With glibc's defaults, a
block above the (dynamic, at most 32 MB) mmap threshold, or any large block requested from a thread whose
arena is not the main one, is a fresh `mmap`; its pages are zeroed by the kernel and faulted in one by
one on first write, and `munmap`-ed again when freed, which can cost as much as the writes themselves
(docs/performance-history.md, "XLA options"). The settings below keep every block in the main arena's
heap and never give it back, so later calls reuse pages that are already mapped.

`apply()` sets, with `mallopt`:

* ``M_ARENA_MAX = 1``: every thread allocates from the main (brk) arena, whose heap can grow beyond the
  64 MB of a thread arena (threads created before the call keep their arenas: call it before JAX runs its
  first computation, which starts its thread pools);
* ``M_MMAP_THRESHOLD = 2**31 - 1``: blocks up to 2 GiB come from the heap, not from mmap;
* ``M_TRIM_THRESHOLD = 2**31 - 1``: freed memory at the top of the heap is not returned to the kernel.

The cost: the process's resident memory stays at its peak instead of shrinking after a large call. These
settings are the whole process's, so they are opt-in: importing fsg_jax (or any submodule) never applies
them. Programs opt in by calling `apply_if_enabled()` first thing: the ``fsg-jax`` command line
(`fsg_jax.cli.main`) and the benchmarks in benchmarks/ do, and their PyTorch columns run under the same
allocator. ``FSG_JAX_MALLOC_TUNING=0`` (or false / no / off) makes that call keep glibc's defaults. Other C
libraries (musl, macOS) are left alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8
_INT_MAX = 2**31 - 1  # mallopt takes an int

SETTINGS = ((M_ARENA_MAX, 1), (M_MMAP_THRESHOLD, _INT_MAX), (M_TRIM_THRESHOLD, _INT_MAX))
ENV_VAR = "FSG_JAX_MALLOC_TUNING"

applied: bool = False  # whether `apply()` changed the settings in this process


def enabled_by_env() -> bool:
    """False when FSG_JAX_MALLOC_TUNING is '0', 'false', 'no' or 'off'."""
    return os.environ.get(ENV_VAR, "1").strip().lower() not in ("0", "false", "no", "off")


def apply_if_enabled() -> bool:
    """The programs' opt-in: `apply()` unless FSG_JAX_MALLOC_TUNING turns it off; True when in effect."""
    return apply() if enabled_by_env() else applied


def apply() -> bool:
    """Set the glibc malloc options above (once per process); True when they are in effect."""
    global applied
    if applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # not glibc: its mallopt parameters may mean other things
        return False
    mallopt = libc.mallopt
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    applied = all(mallopt(param, value) == 1 for param, value in SETTINGS)
    return applied
