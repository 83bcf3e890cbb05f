"""Native CPU kernels: direct 3x3 "same" convolutions and their gradients, as XLA FFI custom calls.

Why: XLA:CPU's convolutions (Eigen) are slow when a layer has few channels (FSG-Net's UNets), and its
kernel gradient is slow at every width. `conv3x3.cc` is a plain direct convolution with its accumulators
in AVX2 registers. Measurements against XLA's and PyTorch's: `benchmarks/native_conv.py`,
`benchmarks/results/native_conv.json`. `fsg_jax.models.cpu.native_conv` decides which convolutions run here.

Building is explicit: ``python -m fsg_jax.native`` (run by `make venv`) compiles the library (g++ or $CXX,
`FLAGS`) into a cache directory ($FSG_JAX_CACHE, else $XDG_CACHE_HOME/fsg_jax, else ~/.cache/fsg_jax),
under a name keyed by a hash of the source, the flags, the compiler (its resolved path, size and
modification time, so an upgraded compiler makes the library stale) and JAX's version. The file is written
under a temporary name and renamed, so concurrent builds never expose half a library. At run time
`available()` only loads a library that matches that key: nothing is compiled at import or while
tracing. Where the library is missing or stale, there is no compiler, the CPU lacks AVX2 / FMA, the
platform is not x86-64 Linux, or ``FSG_JAX_NATIVE=0``, `available()` is False and every convolution stays
XLA's (one warning says why, unless it was switched off).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path

SOURCE = Path(__file__).with_name("conv3x3.cc")
FLAGS = ("-std=c++17", "-O3", "-mavx2", "-mfma", "-fPIC", "-shared", "-w")
TARGETS = {"fsg_conv3x3_fwd": "FsgConv3x3Fwd", "fsg_conv3x3_dw": "FsgConv3x3Dw"}
ENV_SWITCH = "FSG_JAX_NATIVE"

_lock = threading.Lock()
_state: dict = {}  # 'ok': bool, 'reason': the library's path or why it is not used


def enabled_by_env() -> bool:
    """False when ``FSG_JAX_NATIVE`` is 0 / false / no / off."""
    return os.environ.get(ENV_SWITCH, "1").strip().lower() not in ("0", "false", "no", "off")


def cache_dir() -> Path:
    root = os.environ.get("FSG_JAX_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "fsg_jax")
    return Path(root)


def _cpu_supported() -> str | None:
    """None if this CPU can run the library, else why not."""
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return f"native kernels need x86-64 Linux (this is {platform.system()} {platform.machine()})"
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError as e:
        return f"cannot read /proc/cpuinfo ({e})"
    missing = [f for f in ("avx2", "fma") if f not in flags]
    return f"this CPU lacks {', '.join(missing)}" if missing else None


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CXX", "g++"))


def _compiler_identity(compiler: str) -> bytes:
    """The compiler's resolved path, size and modification time (read without running it)."""
    real = os.path.realpath(compiler)
    st = os.stat(real)
    return f"{real}:{st.st_size}:{st.st_mtime_ns}".encode()


def library_path(compiler: str) -> Path:
    """Where the library for this source, these flags, this compiler and this JAX lives in the cache."""
    import jax

    key = hashlib.sha256(b"\0".join([SOURCE.read_bytes(), " ".join(FLAGS).encode(), _compiler_identity(compiler),
                                     jax.__version__.encode()])).hexdigest()[:16]
    return cache_dir() / f"conv3x3-{key}.so"


def build(compiler: str, out: Path) -> None:
    """Compile `SOURCE` to `out` (written to a temporary file in the same directory, then renamed)."""
    import jax

    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.stem + ".", suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        cmd = [compiler, *FLAGS, f"-I{jax.ffi.include_dir()}", str(SOURCE), "-o", tmp]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling {SOURCE} failed ({' '.join(cmd)}):\n{proc.stderr[-2000:]}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> tuple[bool, str]:
    if not enabled_by_env():
        return False, f"{ENV_SWITCH}=0"
    why = _cpu_supported()
    if why:
        return False, why
    compiler = _compiler()
    if compiler is None:
        return False, f"no C++ compiler ({os.environ.get('CXX', 'g++')}) on PATH"
    import jax

    path = library_path(compiler)
    if not path.exists():
        return False, f"{path} is not built for this source, compiler and JAX (run `python -m fsg_jax.native`)"
    lib = ctypes.cdll.LoadLibrary(str(path))
    for name, symbol in TARGETS.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return True, str(path)


def available() -> bool:
    """Whether the native convolutions are built, loaded and registered (loads them on first call; never
    compiles)."""
    with _lock:
        if "ok" not in _state:
            try:
                ok, reason = _load()
            except (OSError, AttributeError) as e:
                ok, reason = False, str(e)
            _state["ok"], _state["reason"] = ok, reason
            if not ok and enabled_by_env():
                warnings.warn(f"fsg_jax: native 3x3 convolutions unavailable, using XLA's ({reason})", stacklevel=2)
        return _state["ok"]


def status() -> str:
    """The library's path, or why it is not used."""
    available()
    return _state["reason"]


def build_library() -> Path:
    """Compile the library for this source, compiler and JAX unless it is already in the cache; its path.
    Raises RuntimeError where it cannot be built here."""
    why = _cpu_supported()
    if why:
        raise RuntimeError(why)
    compiler = _compiler()
    if compiler is None:
        raise RuntimeError(f"no C++ compiler ({os.environ.get('CXX', 'g++')}) on PATH")
    path = library_path(compiler)
    if not path.exists():
        print(f"fsg_jax: compiling the native 3x3 convolutions -> {path}", file=sys.stderr, flush=True)
        build(compiler, path)
    return path
