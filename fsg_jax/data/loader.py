"""The trainer's batch loader over an `EpisodeSampler`: upcoming batches made ahead on threads or processes.

`BatchLoader` makes upcoming batches on `workers` threads (the items of a batch spread over a thread
pool; PNG decoding, OpenCV and scipy release the GIL) or `workers` spawned processes (`BatchProcesses`, each
making whole batches, handed back through shared memory), with `prefetch` batches in flight. Either way the
result is independent of the kind and number of workers (tested). We do not use grain: with batches that are
pure functions of (seed, epoch, step) the loader needs no sampler state, checkpointing or sharding machinery,
and the standard library's process pool is enough (docs/scale-out.md, "Feeding the train step").
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import ctypes
import glob
import math
import mmap
import multiprocessing
import os
import signal
import tempfile
import threading
import time
import weakref

import cv2
import numpy as np

from fsg_jax import malloc_tuning
from fsg_jax.data.episodes import stack_items, stack_layout

WORKER_KINDS = ("thread", "process")


class BatchLoader:
    """Batches for global steps start, start+1, ... made by `workers` workers, `prefetch` batches in flight.

    kind 'thread': one thread makes the batches in order, its items spread over a pool of `workers` threads
    (PNG decoding, OpenCV and scipy release the GIL, but the Python between them does not: this stops scaling
    after a few threads). kind 'process': `workers` processes (`BatchProcesses`) each make whole batches, at
    most max(prefetch, workers) in flight. Either way batch k is `sampler.batch(*sampler.position(k))`, so the
    batches are the same for any kind and number of workers; workers = 0 makes them in the calling thread.
    """

    def __init__(self, sampler, start_step: int = 0, workers: int = 2, prefetch: int = 2, kind: str = "thread"):
        if kind not in WORKER_KINDS:
            raise ValueError(f"worker kind must be one of {WORKER_KINDS} (data.worker_kind), got {kind!r}")
        self.sampler, self.next_step = sampler, int(start_step)
        self.prefetch = max(1, prefetch)
        self.pool = self.outer = self.processes = None
        if workers > 0 and kind == "process":
            self.processes = BatchProcesses(sampler, workers)
            self.prefetch = max(self.prefetch, workers)
        elif workers > 0:
            self.pool = concurrent.futures.ThreadPoolExecutor(workers)
            self.outer = concurrent.futures.ThreadPoolExecutor(1)
        self.pending: collections.deque = collections.deque()

    def _submit(self):
        e, s = self.sampler.position(self.next_step)
        self.next_step += 1
        if self.processes is not None:
            self.pending.append(self.processes.submit(e, s))
        elif self.outer is None:
            self.pending.append(self.sampler.batch(e, s))
        else:
            self.pending.append(self.outer.submit(self.sampler.batch, e, s, self.pool))

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        while len(self.pending) < self.prefetch:
            self._submit()
        head = self.pending[0]  # left in `pending` until its batch is taken, so that `close` can clean up after
        if not isinstance(head, dict):  # an interrupt here
            head = self.processes.result(head) if self.processes is not None else head.result()
        self.pending.popleft()
        return head

    def close(self):
        for ex in (self.outer, self.pool):
            if ex is not None:
                ex.shutdown(wait=False, cancel_futures=True)
        if self.processes is not None:
            self.processes.close()
        self.pending.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---- worker processes ------------------------------------------------------------------------------------
# Each worker holds its own copy of the sampler (an `OfflineDataset` pickles as its path and reopens its
# shards there) and makes whole batches. A batch travels back in a slot: a file in /dev/shm (RAM) that the
# worker and the parent both keep mapped, so that a batch costs one copy (the stacking) and no page faults
# once every slot has been used. The parent's arrays of a batch are views of its slot; the slot is handed out
# again only when the last of them is gone. Workers are started with 'spawn': forking a process whose JAX /
# XLA threads are running can deadlock the child, and 'forkserver' would need its preload list, which is
# process-wide state, set. Workers ignore SIGINT (the parent's KeyboardInterrupt closes the pool), use one
# OpenCV thread each, follow the parent's malloc settings (`fsg_jax.malloc_tuning`), and exit when the
# parent is gone; slots left by a parent that was killed are removed by the next loader.

SHM_PREFIX = "fsg_jax_batch_"
_POPULATE = getattr(mmap, "MAP_POPULATE", 0)  # Linux: map every page in one call, not one fault per page
_ALIGN = 64
_WORKER: dict = {}  # this worker process's sampler, parent pid and slot mappings


def _shm_dir() -> str:
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_batch_files(folder: str | None = None) -> list[str]:
    """Remove batch slots left by loaders whose process is gone (a parent killed before it closed them)."""
    folder = folder or _shm_dir()
    removed = []
    for path in glob.glob(os.path.join(folder, SHM_PREFIX + "*")):
        owner = os.path.basename(path)[len(SHM_PREFIX):].split("_")[0]
        if owner.isdigit() and not _pid_alive(int(owner)):
            with contextlib.suppress(OSError):
                os.remove(path)
                removed.append(path)
    return removed


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)  # the parent is gone (killed): nothing will read our batches


def _worker_init(sampler, parent: int, malloc_tuned: bool) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)  # this process is one worker: parallelism comes from the workers
    if malloc_tuned:
        malloc_tuning.apply()
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    _WORKER.update(sampler=sampler, maps={})


def _map_slot(maps: dict, path: str, size: int, grow: bool) -> mmap.mmap:
    """The shared mapping of slot `path` of at least `size` bytes (cached in `maps`; `grow`: enlarge the file)."""
    mm = maps.get(path)
    if mm is None or len(mm) < size:
        fd = os.open(path, os.O_RDWR)
        try:
            if grow and os.fstat(fd).st_size < size:
                try:
                    os.posix_fallocate(fd, 0, size)  # ENOSPC here, not SIGBUS on a page of a full tmpfs
                except OSError as err:
                    raise OSError(f"{path}: cannot hold a batch of {size / 2**20:.0f} MB ({err.strerror}); give "
                                  f"{os.path.dirname(path)} more room or use data.worker_kind='thread'") from None
            mm = maps[path] = mmap.mmap(fd, size, flags=mmap.MAP_SHARED | _POPULATE)
        finally:
            os.close(fd)
    return mm


def _worker_batch(epoch: int, step: int, slot: str) -> tuple[str, list, int]:
    """Make batch (epoch, step), stacking its items straight into slot file `slot`: (slot, [(key, dtype, shape,
    offset)], bytes)."""
    items = _WORKER["sampler"].batch_items(epoch, step)
    layout, size = [], 0
    for k, dtype, shape in stack_layout(items):
        layout.append((k, dtype.str, shape, size))
        size += -(-dtype.itemsize * math.prod(shape) // _ALIGN) * _ALIGN
    mm = _map_slot(_WORKER["maps"], slot, max(size, 1), grow=True)
    out = {k: np.frombuffer(mm, np.dtype(dt), math.prod(shape), off).reshape(shape) for k, dt, shape, off in layout}
    stack_items(items, out)
    return slot, layout, max(size, 1)


class BatchProcesses:
    """`workers` spawned processes that each make whole batches of (a copy of) `sampler`, handed back in slots."""

    def __init__(self, sampler, workers: int):
        self.folder = _shm_dir()
        remove_stale_batch_files(self.folder)
        self.pool = concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
            initargs=(sampler, os.getpid(), malloc_tuning.applied))
        self.slots: list[str] = []  # every slot file of this loader
        self.free: collections.deque = collections.deque()  # slots no batch uses (appended by finalizers)
        self.maps: dict = {}

    def submit(self, epoch: int, step: int) -> concurrent.futures.Future:
        if self.free:
            slot = self.free.popleft()
        else:
            fd, slot = tempfile.mkstemp(prefix=f"{SHM_PREFIX}{os.getpid()}_", dir=self.folder)
            os.close(fd)
            self.slots.append(slot)
        future = self.pool.submit(_worker_batch, epoch, step, slot)
        future.slot = slot
        return future

    def result(self, future: concurrent.futures.Future) -> dict:
        """The batch of `future`: arrays that view its slot, which is free again once they are all gone."""
        try:
            slot, layout, size = future.result()
        except BaseException as err:
            if not isinstance(err, KeyboardInterrupt):  # an interrupted wait leaves the future to `close`
                self.free.append(future.slot)
            raise
        owner = (ctypes.c_char * size).from_buffer(_map_slot(self.maps, slot, size, grow=False))
        weakref.finalize(owner, self.free.append, slot)  # every array below keeps `owner` alive
        return {k: np.frombuffer(owner, np.dtype(dt), math.prod(shape), off).reshape(shape)
                for k, dt, shape, off in layout}

    def close(self) -> None:
        """Stop the workers (waiting for the batches they are making) and remove the slot files; arrays still
        in use keep their memory until they are gone."""
        self.pool.shutdown(wait=True, cancel_futures=True)
        for slot in self.slots:
            with contextlib.suppress(OSError):
                os.remove(slot)
        self.slots, self.maps = [], {}
