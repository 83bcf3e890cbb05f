"""One writer per work dir: an advisory `fcntl.flock` on ``<dir>/.lock``, held for the run.

The kernel drops the lock when its holder dies (kill -9 included), so a lock left by a dead process is simply
taken over; the pid written into the file only names the holder in the error of a second process.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time

LOCK_NAME = ".lock"


class WorkdirBusy(OSError):
    """Another live process holds the work dir."""


def _holder(path: str) -> str:
    try:
        with open(path) as f:
            return f.read().strip() or "an unknown process"
    except OSError:
        return "an unknown process"


@contextlib.contextmanager
def hold(workdir: str, what: str):
    """Hold ``workdir``'s lock for the body; `WorkdirBusy` names the holder when another process has it."""
    created = []  # the folders made for the lock, removed again if the run leaves nothing else in them
    probe = os.path.abspath(workdir)
    while not os.path.isdir(probe):
        created.append(probe)
        probe = os.path.dirname(probe)
    os.makedirs(workdir, exist_ok=True)
    path = os.path.join(workdir, LOCK_NAME)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise WorkdirBusy(f"{workdir} is in use by {_holder(path)}; wait for it to finish or use another "
                              "work dir") from None
        os.ftruncate(fd, 0)
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} ({what}, since {stamp})\n".encode())
        yield
    finally:
        if created and os.listdir(workdir) == [LOCK_NAME]:  # a run that wrote nothing leaves no folder behind
            os.remove(path)
            for d in created:
                with contextlib.suppress(OSError):
                    os.rmdir(d)
        os.close(fd)  # closing the descriptor releases the lock; the file stays (its next holder rewrites it)

