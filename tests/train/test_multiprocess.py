"""Training and evaluation over 2 processes (1 CPU device each, JAX's distributed runtime over gloo).

* 2 processes x 1 device == 1 process x 2 devices on the same global batch: losses in metrics.jsonl and
  final parameters to float32 rounding (SGD: the update is linear in the gradient).
* Killing one process ends the other with a non-zero status and an error line (bounded wait); rerunning
  both resumes and finishes exactly like the uninterrupted 2-process run.
* `run_tables` over 2 processes writes the same tables and episode records as 1 process.

Every process is a subprocess (XLA_FLAGS and jax.distributed must be set before JAX starts); the work dirs
are shared by the module's tests.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
TINY = os.path.join(HERE, "tiny_experiment.py") + ":fss"
STEPS, CKPT_EVERY = 200, 50
OVERRIDES = [f"--config.train.num_steps={STEPS}", f"--config.train.ckpt_every={CKPT_EVERY}",
             "--config.train.frozen=[]", "--config.train.max_to_keep=2"]  # every fss leaf trains
WAIT_S = 240  # wall-clock bound on every subprocess wait

# fsg-jax train (argv), then optionally run_tables over the work dir `tables[0]` into `tables[1]` in the same
# process (the in-memory toy dataset: `fsg-jax tables` reads a converted one)
WORKER = r"""
import importlib.util, json, sys
from fsg_jax.cli import main
argv, tables, tiny = json.loads(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3]
spec = importlib.util.spec_from_file_location("tiny_experiment", tiny)
module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
module.serve_tiny_datasets()  # `fsg-jax train` of the tiny config trains on its toy dataset
rc = main(argv)
if rc or not tables:
    sys.exit(rc)
import ml_collections, numpy as np
from fsg_jax.data.episodes import toy_dataset
from fsg_jax.eval.run_tables import run_tables
ds = toy_dataset(seed=1, frames={"test_seen": 6}, min_class_pixels=64)
for ex in ds._splits["test_seen"]:
    ex["camK"] = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
c = ml_collections.ConfigDict(type_safe=False)
c.data_path, c.splits, c.rows, c.fss_split, c.pictures, c.oracle = "unused", ["test_seen"], {}, "test_seen", 0, False
c.eval = dict(episodes=2, fss_episodes=7, fss_shots=None, seed=3, batch_size=2, image_size=None, crop_size=None,
              min_support_frames=1, unscorable="fail")
c.fss = {"asgnet": {"0": tables[0]}}
run_tables(c, tables[1], progress=False, log=lambda m: None, ds=ds)
"""


def _env(devices: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", FSG_JAX_MALLOC_TUNING="0")
    env.pop("XLA_FLAGS", None)
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(os.path.dirname(HERE)), env.get("PYTHONPATH", "")])
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _train_argv(workdir, flags=()):
    return ["train", "--config", TINY, "--workdir", str(workdir), "--no-progress", *flags, *OVERRIDES]


def _flags(port, i):
    return ["--coordinator", f"localhost:{port}", "--num-processes", "2", "--process-id", str(i),
            "--heartbeat-timeout", "10"]


def _start(argv, tables, devices=1, log=None):
    cmd = [sys.executable, "-c", WORKER, json.dumps(argv), json.dumps(tables), TINY.rpartition(":")[0]]
    return subprocess.Popen(cmd, env=_env(devices), stdout=subprocess.PIPE, stderr=open(log, "w") if log else
                            subprocess.PIPE, text=True)


def _finish(proc, log=None):
    try:
        out, err = proc.communicate(timeout=WAIT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise AssertionError(f"process {proc.args[3][:60]} still running after {WAIT_S} s")
    return proc.returncode, out, err if log is None else open(log).read()


def _pair(tmp, argvs, tables=None):
    """Run 2 processes; returns [(rc, stdout, stderr)] (both waited for, within WAIT_S)."""
    logs = [os.path.join(tmp, f"p{i}_{time.monotonic_ns()}.log") for i in range(2)]
    procs = [_start(a, tables, log=lg) for a, lg in zip(argvs, logs)]
    return [_finish(p, lg) for p, lg in zip(procs, logs)]


def _params(workdir, step=STEPS):
    from flax import traverse_util

    from fsg_jax.train import checkpoint as ckpt

    r = ckpt.restore(os.path.join(workdir, "ckpt"), step=step, with_opt=False)
    return {"/".join(p): np.asarray(v) for p, v in traverse_util.flatten_dict(r["params"]).items()}


def _losses(workdir):
    rows = [json.loads(x) for x in open(os.path.join(workdir, "metrics.jsonl"))]
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))
    return np.array([r["loss"] for r in rows])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """R: 1 process x 2 devices (+ tables over R, 1 process); A: 2 processes (+ tables over R, 2 processes)."""
    tmp = tmp_path_factory.mktemp("multiprocess")
    single = _start(_train_argv(tmp / "R"), [str(tmp / "R"), str(tmp / "tables1")], devices=2)
    rc, out, err = _finish(single)
    assert rc == 0, err[-3000:]
    port = _free_port()
    res = _pair(tmp, [_train_argv(tmp / "A", _flags(port, i)) for i in range(2)],
                [str(tmp / "R"), str(tmp / "tables2")])
    for i, (rc, out, err) in enumerate(res):
        assert rc == 0, f"process {i}: {err[-3000:]}"
    return tmp


def test_two_processes_equal_two_devices(runs):
    a, r = _losses(runs / "A"), _losses(runs / "R")
    assert np.max(np.abs(a - r)) <= 1e-4, np.max(np.abs(a - r))
    pa, pr = _params(runs / "A"), _params(runs / "R")
    assert pa.keys() == pr.keys()
    scale = max(float(np.max(np.abs(v))) for v in pr.values())
    diff = max(float(np.max(np.abs(pa[k] - pr[k]))) for k in pr)
    assert diff <= 1e-4 * max(1.0, scale), (diff, scale)
    earlier = _params(runs / "R", STEPS - CKPT_EVERY)
    assert max(float(np.max(np.abs(pr[k] - earlier[k]))) for k in pr) > 10 * diff  # still training
    # only process 0 wrote the metrics (one line per step, checked by _losses) and a single checkpoint series
    assert sorted(os.listdir(runs / "A" / "ckpt")) == sorted(os.listdir(runs / "R" / "ckpt"))


def test_multiprocess_tables_equal_single_process(runs):
    one, two = runs / "tables1", runs / "tables2"
    for name in ("tables.md", "tables.json", "results.json"):
        assert (one / name).read_text() == (two / name).read_text(), name
    # the process parts were merged into one file per evaluation
    assert sorted(os.listdir(one / "episodes")) == sorted(os.listdir(two / "episodes")) == [
        "fss_asgnet_fold0__test_seen.jsonl"]
    recs = (two / "episodes" / "fss_asgnet_fold0__test_seen.jsonl").read_text()
    assert recs == (one / "episodes" / "fss_asgnet_fold0__test_seen.jsonl").read_text()
    assert [json.loads(x)["episode"] for x in recs.splitlines()] == list(range(7))


def test_killed_process_ends_the_other_and_a_rerun_resumes(runs):
    b = runs / "B"
    port = _free_port()
    logs = [str(runs / f"kill{i}.log") for i in range(2)]
    procs = [_start(_train_argv(b, _flags(port, i)), None, log=lg) for i, lg in enumerate(logs)]
    deadline = time.monotonic() + WAIT_S
    while not (b / "ckpt" / str(CKPT_EVERY)).is_dir():
        assert time.monotonic() < deadline and procs[1].poll() is None, open(logs[1]).read()[-3000:]
        time.sleep(0.05)
    procs[1].send_signal(signal.SIGKILL)
    rc, _, err = _finish(procs[0], logs[0])
    procs[1].wait(timeout=WAIT_S)
    assert rc != 0, err[-3000:]
    # our line (a failed collective) or jax's own (a heartbeat timeout while no collective ran)
    assert ("fsg-jax train: error: process 0 of 2: lost contact with another process" in err
            or "another task died" in err), err[-3000:]
    port = _free_port()
    res = _pair(runs, [_train_argv(b, _flags(port, i)) for i in range(2)])
    for i, (rc, out, err) in enumerate(res):
        assert rc == 0, f"process {i}: {err[-3000:]}"
    assert "resumed fss from" in res[0][2]
    assert np.array_equal(_losses(b), _losses(runs / "A"))
    pb, pa = _params(b), _params(runs / "A")
    assert all(np.array_equal(pb[k], pa[k]) for k in pa)


@pytest.mark.parametrize("flags, message", [
    (["--coordinator", "localhost:1"], "--num-processes, --process-id missing"),
    (["--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "2"], "--process-id 2 must be in 0..1"),
    (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"],
     "--coordinator 'nohost' is not HOST:PORT"),
])
def test_bad_process_flags_are_one_error_line(tmp_path, capsys, flags, message):
    from fsg_jax.cli import main

    assert main(_train_argv(tmp_path / "w", flags)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"fsg-jax train: error: {message}"), err
    assert not (tmp_path / "w").exists()  # nothing written
