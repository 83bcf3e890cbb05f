"""fsg_jax's glibc malloc settings: applied on import unless FSG_JAX_MALLOC_TUNING turns them off."""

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


def _applied_in_fresh_process(env_value: str) -> str:
    code = "import fsg_jax, fsg_jax.malloc_tuning as m; print(m.applied)"
    env = {"PATH": "/usr/bin:/bin", malloc_tuning.ENV_VAR: env_value}
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_import_applies_the_settings_unless_turned_off():
    assert _applied_in_fresh_process("1") == "True"
    assert _applied_in_fresh_process("0") == "False"
    # in this process (imported with the switch on unless the caller turned it off) applying again is a no-op
    assert malloc_tuning.applied is malloc_tuning.enabled_by_env()
    if malloc_tuning.applied:
        assert malloc_tuning.apply() is True
