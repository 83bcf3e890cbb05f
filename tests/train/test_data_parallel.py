"""Data-parallel training over 2 host CPU devices equals single-device training on the same global batch.

Also checks the sharding really happened (2 devices). Runs in a subprocess: XLA_FLAGS must be set before JAX is imported.
"""

import json
import os
import subprocess
import sys

import pytest

SCRIPT = r"""
import json, os, sys
import jax, numpy as np
from flax import traverse_util
from fsg_jax.train.config import load_config
tiny, root = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.dirname(tiny))
from tiny_experiment import train  # the trainer on the tiny config's toy dataset
assert jax.local_device_count() == 2, jax.devices()
out = {}
for dp in (False, True):
    # SGD: the update is linear in the gradient, so reduction-order noise stays at float32 rounding
    # (Adam divides by sqrt(v) and amplifies it on leaves whose gradient is ~0)
    cfg = load_config(tiny + ":backbone", ["--config.train.num_steps=3", f"--config.train.data_parallel={dp}",
                                           "--config.optimizer.name=sgd", "--config.optimizer.momentum=0.9"])
    r = train(cfg, os.path.join(root, f"dp{int(dp)}"), progress=False)
    out[dp] = {"/".join(p): np.asarray(v) for p, v in traverse_util.flatten_dict(r["vars"]).items()}
    out[str(dp) + "_loss"] = r["last_metrics"]["loss"]
    assert r["devices"] == (2 if dp else 1), r["devices"]
diff = max(float(np.max(np.abs(out[False][k] - out[True][k]))) for k in out[False])
scale = max(float(np.max(np.abs(out[False][k]))) for k in out[False])
print(json.dumps({"max_abs_diff": diff, "scale": scale, "loss_single": out["False_loss"], "loss_dp": out["True_loss"]}))
"""


def test_two_device_data_parallel_matches_single_device(tmp_path):
    pytest.importorskip("jax")
    tiny = os.path.join(os.path.dirname(__file__), "tiny_experiment.py")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, "-c", SCRIPT, tiny, str(tmp_path)], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    # same global batch; only the order of the cross-device reductions (gradients, BatchNorm statistics)
    # differs, which after 3 steps leaves float32 rounding-level differences (measured ~1.5e-5)
    assert res["max_abs_diff"] <= 1e-4 * max(1.0, res["scale"]), res
    assert abs(res["loss_single"] - res["loss_dp"]) <= 1e-5, res
