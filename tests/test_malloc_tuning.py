"""fsg_jax's glibc malloc settings: never applied by importing; programs opt in (`apply_if_enabled`, the
`fsg-jax` CLI), and FSG_JAX_MALLOC_TUNING=0 turns the opt-in off."""

import json
import subprocess
import sys

import pytest

from fsg_jax import malloc_tuning


@pytest.mark.parametrize("value, enabled", [(None, True), ("1", True), ("0", False), ("false", False),
                                            (" Off ", False), ("no", False), ("yes", True)])
def test_env_switch(monkeypatch, value, enabled):
    if value is None:
        monkeypatch.delenv(malloc_tuning.ENV_VAR, raising=False)
    else:
        monkeypatch.setenv(malloc_tuning.ENV_VAR, value)
    assert malloc_tuning.enabled_by_env() is enabled


# In a fresh process: whether importing applied the settings, whether a 64 MiB block is then mmap-ed
# (glibc's default, its mmap threshold being at most 32 MiB) or comes from the heap (the settings), and the
# same after the program's opt-in (`how`: the library call or the CLI's main).
_PROBE = """
import ctypes, json, sys
import fsg_jax, fsg_jax.malloc_tuning as m
libc = ctypes.CDLL("libc.so.6")
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]
libc.mallinfo2.restype = Info
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
def mmapped_block():
    before = libc.mallinfo2().hblks
    p = libc.malloc(64 << 20)
    mapped = libc.mallinfo2().hblks > before
    libc.free(p)
    return mapped
out = {"import": [m.applied, mmapped_block()]}
if sys.argv[1] == "library":
    m.apply_if_enabled()
else:
    from fsg_jax import cli
    try:
        cli.main(["--help"])
    except SystemExit:
        pass
out["opt-in"] = [m.applied, mmapped_block()]
print(json.dumps(out))
"""


def _fresh_process(how: str, env_value: str | None) -> dict:
    env = {"PATH": "/usr/bin:/bin"} if env_value is None else {"PATH": "/usr/bin:/bin", malloc_tuning.ENV_VAR: env_value}
    out = subprocess.run([sys.executable, "-c", _PROBE, how], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_import_leaves_malloc_alone_and_programs_opt_in():
    untouched = [False, True]  # not applied, the large block mmap-ed as with glibc's defaults
    assert _fresh_process("library", None) == {"import": untouched, "opt-in": [True, False]}
    assert _fresh_process("library", "0") == {"import": untouched, "opt-in": untouched}
    assert _fresh_process("cli", None) == {"import": untouched, "opt-in": [True, False]}
    assert _fresh_process("cli", "off") == {"import": untouched, "opt-in": untouched}
