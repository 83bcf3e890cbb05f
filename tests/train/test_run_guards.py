"""The run guards: a resumed run's config changes, stop on a signal, TensorBoard."""

from __future__ import annotations

import glob
import os
import signal
import struct
import types

import numpy as np
import pytest
from tensorboardX.proto import event_pb2

from fsg_jax.train import run_guards, trainer


def test_config_changes_name_each_key_and_both_values(tmp_path):
    recorded = {"seed": 0, "train": {"batch_size": 4, "num_steps": 100, "frozen": ["^backbone/"]},
                "data": {"path": "a"}}
    current = {"seed": 0, "train": {"batch_size": 8, "num_steps": 100, "frozen": ("^backbone/",)},
               "data": {"path": "a", "workers": 2}}
    changes = run_guards.config_changes(recorded, current)
    assert changes == [("data.workers", "<absent>", 2), ("train.batch_size", 4, 8)]  # the tuple equals the list
    assert run_guards.config_changes(recorded, current, ignore=("data.", "train.batch")) == []
    assert run_guards.describe_changes(changes) == "data.workers: '<absent>' -> 2; train.batch_size: 4 -> 8"
    path = run_guards.append_history(str(tmp_path), 7, changes)
    run_guards.append_history(str(tmp_path), 9, changes[1:])
    rows = [__import__("json").loads(x) for x in open(path)]
    assert [r["resumed_at_step"] for r in rows] == [7, 9]
    assert rows[0]["changes"]["train.batch_size"] == {"was": 4, "now": 8}


def test_signal_sets_a_flag_and_a_second_one_stops():
    before = signal.getsignal(signal.SIGTERM)
    with run_guards.StopOnSignal() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signum == signal.SIGTERM and stop.exit_status == 143
    assert signal.getsignal(signal.SIGTERM) == before  # the handlers are restored
    old = signal.signal(signal.SIGINT, signal.default_int_handler)  # Python's own (a test runner may set another)
    try:
        with run_guards.StopOnSignal() as stop:
            os.kill(os.getpid(), signal.SIGINT)
            assert stop.exit_status == 130
            with pytest.raises(KeyboardInterrupt):  # the second one goes through (Python's default SIGINT)
                os.kill(os.getpid(), signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, old)


def _events(folder: str) -> list:
    """(tag, step, value) of every scalar in the TFRecord-framed event files of `folder`."""
    out = []
    for path in sorted(glob.glob(os.path.join(folder, "events.out.tfevents.*"))):
        data, i = open(path, "rb").read(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            out += [(v.tag, ev.step, v.simple_value) for v in ev.summary.value]
    return out


def test_tensorboard_scalars_are_readable_event_files(tmp_path):
    tb = run_guards.TensorBoardScalars(str(tmp_path))
    tb.write(1, "train", {"loss": 2.5, "lr": 0.001})
    tb.write(2, "val", {"loss": 1.25})
    tb.close()
    events = sorted(_events(str(tmp_path / "tensorboard")))
    assert [(t, s) for t, s, _ in events] == [("train/loss", 1), ("train/lr", 1), ("val/loss", 2)]
    assert [v for _, _, v in events] == pytest.approx([2.5, 0.001, 1.25], rel=1e-7)  # float32 in the event


def test_validation_goes_on_into_later_epochs_past_one_pass():
    """ASGNet repeats its validation loader until its 2,000 episodes: val_steps beyond one pass of the
    validation sampler take its epochs 1, 2, ... in turn; None is exactly one pass."""
    class Sampler:
        steps_per_epoch = 2
        calls = []

        def batch(self, epoch, step):
            self.calls.append((epoch, step))
            return {"query_rgb": np.full((1,), 10 * epoch + step, np.float32)}

    sampler = Sampler()
    out = trainer._validate(lambda v, f, b: {"loss": b["query_rgb"][0]}, None, None, sampler, 5, None)
    assert sampler.calls == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert out["loss"] == np.mean([0, 1, 10, 11, 20])
    tc = types.SimpleNamespace(val_every_epochs=1, val_every=0, val_steps=None, batch_size=4)
    train = types.SimpleNamespace(steps_per_epoch=7)
    assert trainer.validation_plan(tc, train, sampler) == {"every_steps": 7, "batches": 2, "episodes": 8}
    tc.val_steps = 5
    assert trainer.validation_plan(tc, train, sampler)["episodes"] == 20
