"""One writer per folder (`output_files.hold_lock`): a second holder is refused naming the first, a killed
holder's lock is taken over, a run that wrote nothing leaves no folder."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from fsg_jax.data.output_files import LOCK_NAME, WorkdirBusy, hold_lock


def test_second_holder_is_refused_naming_the_first(tmp_path):
    wd = str(tmp_path / "w")
    with hold_lock(wd, "train"):
        with pytest.raises(WorkdirBusy, match=rf"{wd} is in use by pid {os.getpid()} on .*\(train, since"):
            with hold_lock(wd, "tables"):
                pass
    with hold_lock(wd, "tables"):  # released at exit
        pass


def test_lock_of_a_killed_process_is_taken_over(tmp_path):
    wd = str(tmp_path / "w")
    code = ("import sys, time; from fsg_jax.data.output_files import hold_lock\n"
            f"with hold_lock({wd!r}, 'train'):\n    print('held', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    with pytest.raises(WorkdirBusy, match=f"pid {p.pid} "):
        with hold_lock(wd, "train"):
            pass
    p.kill()
    p.wait()
    with hold_lock(wd, "train"):  # the dead holder's lock: taken over
        assert f"pid {os.getpid()} " in open(os.path.join(wd, LOCK_NAME)).read()


def test_a_lock_alone_leaves_no_folder(tmp_path):
    wd = tmp_path / "new" / "w"
    with hold_lock(str(wd), "tables"):
        assert (wd / LOCK_NAME).is_file()
    assert not (tmp_path / "new").exists()
    with hold_lock(str(wd), "tables"):
        (wd / "results.json").write_text("{}")
    assert sorted(os.listdir(wd)) == [LOCK_NAME, "results.json"]  # a folder with output stays
