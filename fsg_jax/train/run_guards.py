"""What keeps a training run trustworthy: a resumed run is the same run, a signal ends it at a checkpoint,
and its scalars can be watched in TensorBoard.
"""

from __future__ import annotations

import json
import os
import signal
import time

from flax.traverse_util import flatten_dict

# exit statuses of a run stopped by a signal (the shell's 128 + signal number)
EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}

# ----------------------------------------------------------------------------------------------------
# a resumed run is the same run


def config_changes(recorded: dict, current: dict, ignore: tuple[str, ...] = ()) -> list[tuple[str, object, object]]:
    """[(key, recorded value, current value)] of every key whose value differs (a missing key reads
    '<absent>'), keys under an `ignore` prefix left out; JSON round-trips `current` so tuples equal lists."""
    a, b = (flatten_dict(t, sep=".") for t in (recorded, json.loads(json.dumps(current))))
    absent = "<absent>"
    keys = sorted(k for k in set(a) | set(b) if not k.startswith(ignore))
    return [(k, a.get(k, absent), b.get(k, absent)) for k in keys if a.get(k, absent) != b.get(k, absent)]


def describe_changes(changes) -> str:
    return "; ".join(f"{k}: {old!r} -> {new!r}" for k, old, new in changes)


def append_history(workdir: str, step: int, changes) -> str:
    """Record accepted changes in ``W/config_history.jsonl`` (config.json keeps the original)."""
    path = os.path.join(workdir, "config_history.jsonl")
    row = {"resumed_at_step": int(step), "time": time.strftime("%Y-%m-%d %H:%M:%S"),
           "changes": {k: {"was": old, "now": new} for k, old, new in changes}}
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
    return path


# ----------------------------------------------------------------------------------------------------
# a signal ends the run at a checkpoint


class Stopped(Exception):
    """A run ended by a signal after saving its checkpoint; `exit_status` is the shell's (130 / 143)."""

    def __init__(self, signum: int, step: int, saved: str):
        self.exit_status = EXIT_STATUS.get(signum, 128 + int(signum))
        super().__init__(f"stopped by {signal.Signals(signum).name} after step {step}: saved {saved}; run the "
                         "same command to resume")


class StopOnSignal:
    """While active, SIGINT / SIGTERM only set `signum`: the training loop finishes its step, saves and
    exits. A second signal restores the default handlers and is delivered again (an immediate stop)."""

    def __init__(self, signals=(signal.SIGINT, signal.SIGTERM)):
        self.signals, self.signum, self._old = tuple(signals), None, {}

    def _handle(self, signum, frame):
        if self.signum is not None:
            self.restore()
            signal.raise_signal(signum)
            return
        self.signum = signum

    def __enter__(self):
        try:
            self._old = {s: signal.signal(s, self._handle) for s in self.signals}
        except ValueError:  # not the main thread: signals stay as they are
            self._old = {}
        return self

    def restore(self):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def __exit__(self, *exc):
        self.restore()
        return False

    @property
    def exit_status(self) -> int | None:
        return EXIT_STATUS.get(self.signum) if self.signum is not None else None


# ----------------------------------------------------------------------------------------------------
# TensorBoard


class TensorBoardScalars:
    """The scalars of metrics.jsonl also as TensorBoard event files in ``W/tensorboard`` (tensorboardX: no
    TensorFlow), one tag per `split/name`; `tensorboard --logdir runs` then shows every work dir."""

    def __init__(self, workdir: str, purge_step: int | None = None):
        from tensorboardX import SummaryWriter  # here, not at import: importing it sets CRC32C_SW_MODE

        # purge_step: a resumed run hides the events past its restored step, as metrics.jsonl drops them
        self.writer = SummaryWriter(os.path.join(workdir, "tensorboard"), purge_step=purge_step,
                                    flush_secs=30)

    def write(self, step: int, split: str, scalars: dict) -> None:
        for k, v in scalars.items():
            self.writer.add_scalar(f"{split}/{k}", float(v), int(step))

    def close(self) -> None:
        self.writer.close()
