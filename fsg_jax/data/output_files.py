"""Writing outputs safely: output paths are checked before any work starts, results are written to a
temporary sibling and renamed into place (a failure or a kill leaves nothing half-written under the final
name), and npz files are byte-reproducible."""

from __future__ import annotations

import contextlib
import fcntl
import glob
import io
import json
import os
import secrets
import shutil
import socket
import time
import zipfile
from typing import Iterator

import numpy as np


def _nearest_existing(path: str) -> str:
    probe = os.path.abspath(path)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    return probe


def check_output_dir(path: str, what: str) -> None:
    """Raise a one-line ValueError naming `what` (e.g. '--out') when `path` cannot be (or become) a writable
    folder: a file is in the way, or the nearest existing folder above it is read-only."""
    probe = _nearest_existing(path)
    if not os.path.isdir(probe):
        where = "is a file" if probe == os.path.abspath(path) else f"lies under {probe}, which is a file"
        raise ValueError(f"{what} {path} {where}, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path}: {probe} is not writable")


LOCK_NAME = ".lock"  # `hold_lock`'s file in the folder it guards


def _is_temporary(name: str) -> bool:
    return name.startswith(".") and ".partial-" in name  # `temporary_sibling` names


def _protected(path: str) -> str | None:
    """Why `path` may never be written over: the current folder, the project folder or one above them."""
    real = os.path.realpath(path)
    project = os.path.dirname(os.path.dirname(os.path.dirname(os.path.realpath(__file__))))
    for place, what in ((os.getcwd(), "the current folder"), (project, "the project folder")):
        place = os.path.realpath(place)
        if real == place:
            return f"is {what}"
        if place.startswith(real.rstrip(os.sep) + os.sep):
            return f"is a parent of {what}"
    return None


def check_replaceable(path: str, what: str, markers: tuple[str, ...], force: bool = False,
                      resumable: bool = False) -> None:
    """The one overwrite rule of every command that writes a folder: `path` may be new, empty, or a folder
    of our own output (it holds one of `markers`, e.g. the metadata file the command writes), the latter
    only with `force` (or for a `resumable` command, which reuses its own output). Anything else (a folder
    of other files, a file in the way, the current or the project folder or a parent of them) is refused
    with a one-line ValueError naming `what` and `path`: we never delete or write into what we did not
    write, and never turn a file into a folder."""
    why = _protected(path)
    if why:
        raise ValueError(f"{what} {path} {why}; refusing to write there (name a new folder)")
    if os.path.lexists(path) and not os.path.isdir(path):
        raise ValueError(f"{what} {path} is a file, not a folder; refusing to replace it")
    check_output_dir(path, what)
    if not os.path.isdir(path) or all(_is_temporary(n) or n == LOCK_NAME for n in os.listdir(path)):
        return
    if not any(os.path.lexists(os.path.join(path, m)) for m in markers):
        raise ValueError(f"{what} {path} holds files fsg-jax did not write (no {markers[0]}); refusing to write "
                         f"into it{'' if resumable else ', even with --force'} (name a new or empty folder)")
    if not (force or resumable):
        raise ValueError(f"{what} {path} exists (an earlier output); pass --force to replace it")


def read_json_object(path: str, what: str) -> dict | None:
    """The JSON object in `path` (None when there is no such file); a one-line ValueError naming the file and
    `what` it is when it cannot be read or holds something else."""
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            obj = json.load(f)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path} ({what}) cannot be read: {err}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path} ({what}) holds a {type(obj).__name__}, not a JSON object")
    return obj


def check_output_file(path: str, what: str) -> None:
    """Raise a one-line error naming `what` when the file `path` cannot be written: its folder is missing
    (FileNotFoundError), not a folder or read-only, or `path` itself is a folder (ValueError)."""
    if os.path.isdir(path):
        raise ValueError(f"{what} {path} is a folder, not a file")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.exists(parent):
        raise FileNotFoundError(f"{what} {path}: its folder {parent} does not exist")
    if not os.path.isdir(parent):
        raise ValueError(f"{what} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path}: its folder {parent} is not writable")


def make_dirs(path: str) -> list[str]:
    """`os.makedirs(path, exist_ok=True)`; returns the folders it created, deepest last (for `remove_created`)."""
    created = []
    probe = os.path.abspath(path)
    while not os.path.exists(probe):
        created.append(probe)
        probe = os.path.dirname(probe)
    os.makedirs(path, exist_ok=True)
    return created[::-1]


def remove_created(created: list[str]) -> None:
    """Remove the folders `make_dirs` created, where they are still empty."""
    for d in reversed(created):
        with contextlib.suppress(OSError):
            os.rmdir(d)


def temporary_sibling(final: str, is_dir: bool) -> str:
    """A fresh hidden path in `final`'s folder (same file system, so renaming it onto `final` is atomic),
    created empty with the permissions the umask gives (tempfile's would be private to the user)."""
    parent, name = os.path.split(os.path.abspath(final))
    while True:
        tmp = os.path.join(parent, f".{name}.partial-{secrets.token_hex(4)}")
        try:
            if is_dir:
                os.mkdir(tmp)
            else:
                open(tmp, "xb").close()
            return tmp
        except FileExistsError:
            continue


def remove_stale_siblings(final: str) -> None:
    """Remove the temporaries that a killed writer of `final` left (`temporary_sibling` names); one writer
    per output at a time is assumed."""
    parent, name = os.path.split(os.path.abspath(final))
    for stale in glob.glob(os.path.join(glob.escape(parent), f".{glob.escape(name)}.partial-*")):
        remove_path(stale)


def remove_path(path: str) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    elif os.path.lexists(path):
        os.remove(path)


def replace_path(tmp: str, final: str) -> None:
    """Move `tmp` (file or folder) onto `final`, replacing what is there. A folder being replaced is first
    renamed aside, so `final` is at every moment either the old or the new content."""
    if os.path.isdir(final) and not os.path.islink(final):
        old = temporary_sibling(final, is_dir=True)
        os.rmdir(old)
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


@contextlib.contextmanager
def atomic_path(final: str, is_dir: bool = False) -> Iterator[str]:
    """``with atomic_path(p) as tmp: write tmp`` -> `p` appears complete on success; on any failure the
    temporary is removed and `p` is untouched."""
    tmp = temporary_sibling(final, is_dir)
    try:
        yield tmp
        replace_path(tmp, final)
    except BaseException:
        remove_path(tmp)
        raise


def save_figure(fig, path: str, dpi: int) -> str:
    """Write a matplotlib `Figure` as a PNG at `path`, atomically (see `atomic_path`)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return path


def savez_deterministic(path: str, arrays: dict[str, np.ndarray], compress: bool = True) -> None:
    """np.savez(_compressed) layout with fixed zip timestamps, so equal arrays give equal bytes; written
    atomically."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", method) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=6 if compress else None)


# ------------------------------------------------------------------------------ one writer per folder


class WorkdirBusy(OSError):
    """Another live process holds the folder's lock."""


@contextlib.contextmanager
def hold_lock(folder: str, what: str):
    """Hold an advisory `fcntl.flock` on ``<folder>/.lock`` for the body (one writer per work dir); a second
    holder gets `WorkdirBusy` naming the first (pid, host, `what`, since when). The kernel drops the lock
    when its holder dies (kill -9 included), so a dead process's lock is simply taken over. Folders made for
    the lock are removed again when the body leaves nothing else in them."""
    created = make_dirs(folder)
    path = os.path.join(folder, LOCK_NAME)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = "an unknown process"
            with contextlib.suppress(OSError), open(path) as f:
                holder = f.read().strip() or holder
            raise WorkdirBusy(f"{folder} is in use by {holder}; wait for it to finish or use another work dir") from None
        os.ftruncate(fd, 0)
        since = time.strftime("%Y-%m-%d %H:%M:%S")
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} ({what}, since {since})\n".encode())
        yield
    finally:
        if created and os.listdir(folder) == [LOCK_NAME]:  # a run that wrote nothing leaves no folder behind
            os.remove(path)
            remove_created(created)
        os.close(fd)  # closing the descriptor releases the lock
