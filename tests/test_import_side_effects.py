"""Importing fsg_jax and every submodule changes nothing process-wide: no `mallopt`, no environment change,
no subprocess (the native kernels' g++), no XLA compilation. One fresh interpreter imports them all."""

import json
import subprocess
import sys
import textwrap

_PROBE = textwrap.dedent("""
    import ctypes, json, os, pkgutil, subprocess, sys

    env_before = dict(os.environ)
    calls = {"libc": [], "subprocess": [], "jax": []}

    _getattr, _getitem = ctypes.CDLL.__getattr__, ctypes.CDLL.__getitem__
    def _watch_getattr(self, name):
        calls["libc"].append(name)
        return _getattr(self, name)
    def _watch_getitem(self, name):
        calls["libc"].append(name)
        return _getitem(self, name)
    ctypes.CDLL.__getattr__, ctypes.CDLL.__getitem__ = _watch_getattr, _watch_getitem

    _popen_init = subprocess.Popen.__init__
    def _watch_popen(self, args, *a, **k):
        calls["subprocess"].append(str(args))
        return _popen_init(self, args, *a, **k)
    subprocess.Popen.__init__ = _watch_popen
    for name in ("system", "posix_spawn", "posix_spawnp", "execv", "execve", "fork"):
        if hasattr(os, name):
            def _watch(*a, _name=name, _fn=getattr(os, name), **k):
                calls["subprocess"].append(_name)
                return _fn(*a, **k)
            setattr(os, name, _watch)

    import fsg_jax
    jax_after_package = "jax" in sys.modules
    package_env_changed = sorted(k for k in set(env_before) | set(os.environ) if env_before.get(k) != os.environ.get(k))
    import jax.monitoring
    def _on_event(event, *a, **k):
        if "compile" in event or "trace" in event or "lower" in event:
            calls["jax"].append(event)
    jax.monitoring.register_event_listener(_on_event)
    jax.monitoring.register_event_duration_secs_listener(_on_event)

    # Third-party imports may set variables themselves (jax: TF_CPP_MIN_LOG_LEVEL, cv2: LD_LIBRARY_PATH);
    # they are imported first, so that what follows is fsg_jax's own doing.
    for dep in ("jax.numpy", "flax.linen", "optax", "orbax.checkpoint", "cv2", "tensorflow_datasets",
                "array_record.python.array_record_module", "ml_collections", "scipy.ndimage", "pybullet",
                "tqdm", "torch"):
        try:
            __import__(dep)
        except ImportError:
            pass
    env_before = dict(os.environ)
    names = ["fsg_jax"]
    for info in pkgutil.walk_packages(fsg_jax.__path__, "fsg_jax."):
        __import__(info.name)
        names.append(info.name)
    from fsg_jax import malloc_tuning
    changed = sorted(k for k in set(env_before) | set(os.environ) if env_before.get(k) != os.environ.get(k))
    seen, applied = {k: list(v) for k, v in calls.items()}, malloc_tuning.applied
    # controls: each watch does see the thing it watches for
    import jax.numpy as jnp
    jnp.arange(3.0).block_until_ready()
    malloc_tuning.apply()
    subprocess.run(["true"], check=True)
    controls = {"mallopt": "mallopt" in calls["libc"], "subprocess": bool(calls["subprocess"]),
                "jax": len(calls["jax"]) > len(seen["jax"])}
    calls = seen
    print(json.dumps({"controls": controls, "jax_after_package": jax_after_package, "modules": names, "package_env_changed": package_env_changed, "env_changed": changed, "mallopt": "mallopt" in calls["libc"],
                      "applied": applied, "subprocess": calls["subprocess"], "jax": calls["jax"]}))
""")


def test_importing_every_module_changes_nothing():
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True, timeout=300)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    # the walk really imported the package's layers (the native kernels' runner and the CLI included)
    assert {"fsg_jax.inference", "fsg_jax.models.fsgnet", "fsg_jax.native", "fsg_jax.native.__main__",
            "fsg_jax.cli", "fsg_jax.train.cli", "fsg_jax.malloc_tuning"} <= set(report["modules"])
    assert report["controls"] == {"mallopt": True, "subprocess": True, "jax": True}
    assert report["jax_after_package"] is False  # `import fsg_jax` alone imports nothing heavy
    assert report["package_env_changed"] == [] and report["env_changed"] == []
    assert report["mallopt"] is False and report["applied"] is False
    assert report["subprocess"] == []
    assert report["jax"] == []
