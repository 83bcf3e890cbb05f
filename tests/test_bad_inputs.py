"""Bad input for every `fsg-jax` command: exit status 2, one error line naming the file or argument, and
nothing half-written or lost on disk. Everything runs in-process on the tiny GraspNet fixture; no case
compiles a model (each fails, or finishes, before that)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from fsg_jax.cli import main
from fsg_jax.data.dataset import OfflineDataset

IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
TINY_EXPERIMENT = os.path.join(os.path.dirname(__file__), "train", "tiny_experiment.py")


def cli_error(capsys, cmd: str, *args: str) -> str:
    """Run `fsg-jax cmd args` in-process; assert exit 2 with exactly one error line, return that line."""
    rc = main([cmd, *args])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.startswith(f"fsg-jax {cmd}: error: ")]
    assert rc == 2 and len(lines) == 1, (rc, err[-2000:])
    return lines[0]


def tree(path) -> dict[str, bytes]:
    """Every file under `path` with its bytes (hidden temporaries included)."""
    out = {}
    for dirpath, _, files in os.walk(path):
        for f in files:
            p = os.path.join(dirpath, f)
            out[os.path.relpath(p, path)] = open(p, "rb").read()
    return out


def partials(path) -> list[str]:
    return [p for p in tree(path) if ".partial-" in p] + [d for d, _, _ in os.walk(path) if ".partial-" in d]


@pytest.fixture(scope="module")
def converted(fixture_root, tmp_path_factory):
    root, _ = fixture_root
    out = str(tmp_path_factory.mktemp("bad_inputs") / "out")
    assert main(["convert", "--root", root, "--out", out]) == 0
    return root, out


@pytest.fixture()
def own_root(fixture_root, tmp_path):
    """A private copy of the fixture root, free to modify."""
    dst = tmp_path / "root"
    shutil.copytree(fixture_root[0], dst)
    return str(dst)


# ---- convert ---------------------------------------------------------------------------------------------


def test_convert_out_is_a_file(capsys, fixture_root, tmp_path):
    f = tmp_path / "file"
    f.write_text("mine")
    assert str(f) in cli_error(capsys, "convert", "--root", fixture_root[0], "--out", str(f))
    assert f.read_text() == "mine"
    line = cli_error(capsys, "convert", "--root", fixture_root[0], "--out", str(f / "sub"))
    assert str(f) in line and "--out" in line


@pytest.mark.skipif(IS_ROOT, reason="root writes into read-only folders")
def test_convert_out_read_only(capsys, fixture_root, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert "not writable" in cli_error(capsys, "convert", "--root", fixture_root[0], "--out", str(ro / "out"))
        assert os.listdir(ro) == []
    finally:
        ro.chmod(0o755)


@pytest.mark.parametrize("args, needle", [
    (["--splits", "bogus"], "--splits"),
    (["--workers", "0"], "--workers"),
    (["--scenes", "77"], "scenes [77]"),
])
def test_convert_bad_arguments_write_nothing(capsys, fixture_root, tmp_path, args, needle):
    out = tmp_path / "out"
    assert needle in cli_error(capsys, "convert", "--root", fixture_root[0], "--out", str(out), *args)
    assert not out.exists()


def test_convert_missing_root(capsys, tmp_path):
    line = cli_error(capsys, "convert", "--root", str(tmp_path / "missing"), "--out", str(tmp_path / "o"))
    assert str(tmp_path / "missing") in line
    assert not (tmp_path / "o").exists()


def test_convert_from_another_root_is_refused_and_keeps_the_old_data(capsys, converted, own_root, tmp_path):
    root, out = converted
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    before = tree(out2)
    line = cli_error(capsys, "convert", "--root", own_root, "--out", str(out2))
    assert os.path.realpath(root) in line and os.path.realpath(own_root) in line and "_scenes" in line
    assert tree(out2) == before


def test_convert_of_a_regenerated_root_reconverts_its_scenes(capsys, own_root, tmp_path):
    out = str(tmp_path / "out")
    assert main(["convert", "--root", own_root, "--out", out]) == 0
    png = os.path.join(own_root, "scenes", "scene_0000", "kinect", "rgb", "0000.png")
    new = 255 - cv2.imread(png)  # the same frame, regenerated with other pixels
    cv2.imwrite(png, new)
    assert main(["convert", "--root", own_root, "--out", out]) == 0
    ds = OfflineDataset(out)
    assert np.array_equal(ds.example("train", 0)["rgb"], new[..., ::-1])
    assert ds.metadata["root"] == os.path.realpath(own_root)


def test_fewer_splits_keep_the_other_splits(capsys, converted, tmp_path):
    root, out = converted
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    assert main(["convert", "--root", root, "--out", str(out2), "--splits", "train"]) == 0
    old, new = OfflineDataset(out), OfflineDataset(str(out2))
    assert new.splits == old.splits == ["train", "test_similar"]
    for split in old.splits:
        assert new.frames(split) == old.frames(split)
        assert np.array_equal(new.example(split, 1)["owner"], old.example(split, 1)["owner"])


def test_converting_some_scenes_keeps_the_others(capsys, converted, tmp_path):
    root, out = converted
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    assert main(["convert", "--root", root, "--out", str(out2), "--scenes", "130"]) == 0
    assert OfflineDataset(str(out2)).frames("train") == OfflineDataset(out).frames("train") == [(0, 0), (0, 1)]


def test_a_kept_split_whose_scenes_are_gone_is_refused(capsys, own_root, tmp_path):
    out = tmp_path / "out"
    assert main(["convert", "--root", own_root, "--out", str(out)]) == 0
    before = tree(out)
    shutil.rmtree(os.path.join(own_root, "scenes", "scene_0130"))
    line = cli_error(capsys, "convert", "--root", own_root, "--out", str(out), "--splits", "train")
    assert "[130]" in line and "test_similar" in line
    assert tree(out) == before


@pytest.mark.parametrize("victim", ["_scenes/params.json", "graspnet_planar/1.0.0/metadata.json"])
def test_convert_with_corrupt_bookkeeping_names_the_file(capsys, converted, tmp_path, victim):
    root, out = converted
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    (out2 / victim).write_text("{not json")
    assert str(out2 / victim) in cli_error(capsys, "convert", "--root", root, "--out", str(out2))


def test_convert_with_other_params_is_refused(capsys, converted, tmp_path):
    root, out = converted
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    before = tree(out2)
    assert "params.json" in cli_error(capsys, "convert", "--root", root, "--out", str(out2), "--max-approach-angle", "0.2")
    assert tree(out2) == before


def test_a_failing_scene_leaves_no_partial_file_and_the_old_build(capsys, converted, own_root, tmp_path):
    root, out = converted
    lab_path = os.path.join(own_root, "scenes", "scene_0130", "kinect", "label", "0001.png")
    lab = cv2.imread(lab_path, cv2.IMREAD_UNCHANGED)
    lab[:5, :5] = 42
    cv2.imwrite(lab_path, lab)
    out2 = tmp_path / "out"
    assert main(["convert", "--root", own_root, "--out", str(out2), "--splits", "train"]) == 0
    before = OfflineDataset(str(out2)).frames("train")
    assert "0001.png" in cli_error(capsys, "convert", "--root", own_root, "--out", str(out2))
    assert partials(out2) == [] and not (out2 / "_scenes" / "scene_0130.npz").exists()
    assert OfflineDataset(str(out2)).frames("train") == before


# ---- inspect ---------------------------------------------------------------------------------------------


def test_inspect_png_into_a_missing_folder_names_the_folder(capsys, converted, tmp_path):
    _, out = converted
    line = cli_error(capsys, "inspect", out, "--png", str(tmp_path / "nodir" / "x.png"))
    assert str(tmp_path / "nodir") in line and ".tmp" not in line and ".partial" not in line
    assert not (tmp_path / "nodir").exists()


@pytest.mark.parametrize("args, needle", [
    (["--index", "99"], "--index"),
    (["--split", "bogus"], "'bogus'"),
])
def test_inspect_bad_arguments(capsys, converted, args, needle):
    _, out = converted
    assert needle in cli_error(capsys, "inspect", out, *args, "--png", os.path.join(out, "x.png"))
    assert not os.path.exists(os.path.join(out, "x.png"))


def test_inspect_missing_dataset_and_png_that_is_a_folder(capsys, converted, tmp_path):
    _, out = converted
    assert str(tmp_path / "none") in cli_error(capsys, "inspect", str(tmp_path / "none"))
    assert str(tmp_path) in cli_error(capsys, "inspect", out, "--png", str(tmp_path))
    assert partials(tmp_path) == []


# ---- synth -----------------------------------------------------------------------------------------------

SYNTH_TINY = ["--scene-ids", "0", "--frames", "1", "--objects", "1", "--points", "1", "--classes", "3",
              "--resolution", "16x16", "--workers", "1", "--no-progress"]


def test_synth_out_is_a_file(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("mine")
    assert str(f) in cli_error(capsys, "synth", "--out", str(f), *SYNTH_TINY)
    assert f.read_text() == "mine"


def test_synth_failure_leaves_nothing_and_a_rerun_needs_no_force(capsys, tmp_path, monkeypatch):
    from fsg_jax.data import synthetic

    def broken(*args, **kwargs):
        raise ValueError("scene 0: simulated failure")

    out = tmp_path / "deep" / "s"
    with monkeypatch.context() as m:
        m.setattr(synthetic, "generate_scene", broken)
        assert "simulated failure" in cli_error(capsys, "synth", "--out", str(out), *SYNTH_TINY)
    assert os.listdir(tmp_path) == []  # no --out, no temporary sibling, not even the parent it created
    assert main(["synth", "--out", str(out), *SYNTH_TINY]) == 0
    assert sorted(os.listdir(out)) == ["collision_label", "grasp_label", "models", "scenes", "synthetic.json"]
    assert os.listdir(out.parent) == ["s"]


def test_synth_after_a_killed_run_needs_no_force(tmp_path):
    """A kill leaves only hidden temporaries (beside a new --out, inside an existing one); the rerun clears them."""
    new, existing = tmp_path / "new", tmp_path / "existing"
    existing.mkdir()
    (tmp_path / ".new.partial-dead").mkdir()
    (existing / ".synthetic.partial-dead").mkdir()
    for out in (new, existing):
        assert main(["synth", "--out", str(out), *SYNTH_TINY]) == 0
        assert sorted(os.listdir(out)) == ["collision_label", "grasp_label", "models", "scenes", "synthetic.json"]
    assert sorted(os.listdir(tmp_path)) == ["existing", "new"]


def test_synth_into_a_non_empty_out_without_force_changes_nothing(capsys, tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    assert "--force" in cli_error(capsys, "synth", "--out", str(tmp_path), *SYNTH_TINY)
    assert os.listdir(tmp_path) == ["keep.txt"]


# ---- train / checkpoints ---------------------------------------------------------------------------------


def test_train_workdir_is_a_file(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("mine")
    line = cli_error(capsys, "train", "--config", f"{TINY_EXPERIMENT}:backbone", "--workdir", str(f), "--no-progress")
    assert str(f) in line and "--workdir" in line
    assert f.read_text() == "mine"


def test_train_missing_config(capsys, tmp_path):
    line = cli_error(capsys, "train", "--config", str(tmp_path / "none.py"), "--workdir", str(tmp_path / "w"))
    assert str(tmp_path / "none.py") in line


def _two_checkpoints(directory) -> None:
    from fsg_jax.train import checkpoint as ckpt

    with ckpt.manager(str(directory), None) as m:
        for step in (3, 6):
            v = {"params": {"backbone": {"w": np.full((4,), step, np.float32)}}}
            ckpt.save(m, step, v, {"step": step, "stage": "backbone"}, opt_state={"mu": np.zeros(2)})


def _truncate_arrays(step_dir) -> None:
    for dirpath, _, files in os.walk(os.path.join(step_dir, "params")):
        for f in files:
            if os.sep + "d" in dirpath:
                os.truncate(os.path.join(dirpath, f), 10)


@pytest.mark.parametrize("damage", ["truncated params", "garbage meta"])
def test_unreadable_newest_checkpoint_falls_back_with_one_warning(capsys, tmp_path, damage):
    from fsg_jax.train import checkpoint as ckpt

    _two_checkpoints(tmp_path / "ckpt")
    if damage == "truncated params":
        _truncate_arrays(tmp_path / "ckpt" / "6")
    else:
        (tmp_path / "ckpt" / "6" / "meta" / "metadata").write_text("garbage")
    r = ckpt.restore(str(tmp_path / "ckpt"))
    assert r["step"] == 3 and r["params"]["params"]["backbone"]["w"].tolist() == [3.0] * 4
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and str(tmp_path / "ckpt" / "6") in warnings[0]
    # a resumed run sets the broken one aside, so that it can save that step again
    r = ckpt.restore(str(tmp_path / "ckpt"), set_aside_broken=True)
    assert r["step"] == 3 and sorted(os.listdir(tmp_path / "ckpt")) == ["3", "6.broken"]


def test_training_resumes_from_the_newest_readable_checkpoint(capsys, tmp_path, tiny_datasets):
    """`fsg-jax train` on a work dir whose last checkpoint is truncated: one warning, resume from the one
    before, the broken one set aside, the run finishes."""
    from fsg_jax.train import checkpoint as ckpt

    w = tmp_path / "w"
    argv = ["train", "--config", f"{TINY_EXPERIMENT}:backbone", "--workdir", str(w), "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()
    _truncate_arrays(w / "ckpt" / "6")
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert [ln for ln in err.splitlines() if ln.startswith("warning:")][0].startswith(f"warning: checkpoint {w / 'ckpt' / '6'} ")
    assert "resumed backbone" in err and "at step 3" in err and "Event loop" not in err
    assert sorted(os.listdir(w / "ckpt")) == ["3", "6", "6.broken"]
    assert ckpt.restore(str(w / "ckpt"))["step"] == 6


def test_no_readable_checkpoint_names_it_and_exits_cleanly(tmp_path):
    _two_checkpoints(tmp_path / "ckpt")
    for step in ("3", "6"):
        _truncate_arrays(tmp_path / "ckpt" / step)
    code = ("import sys; from fsg_jax.train import checkpoint as c\n"
            f"try:\n    c.restore({str(tmp_path / 'ckpt')!r})\nexcept ValueError as e:\n    print(e, file=sys.stderr); sys.exit(3)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 3, res.stderr[-2000:]
    assert str(tmp_path / "ckpt" / "6") in res.stderr
    assert "Traceback" not in res.stderr and "Event loop is closed" not in res.stderr


def test_a_broken_best_falls_back_to_the_newest_ckpt(capsys, tmp_path):
    """A later stage's init (`load_module_variables`) from a work dir whose best/ cannot be read: ckpt/'s
    newest readable step, with one warning naming both; nothing readable in either: the best/ error."""
    from fsg_jax.train import checkpoint as ckpt

    _two_checkpoints(tmp_path / "best")
    _two_checkpoints(tmp_path / "ckpt")
    for step in ("3", "6"):
        _truncate_arrays(tmp_path / "best" / step)
    variables, meta = ckpt.load_module_variables(str(tmp_path), "backbone")
    assert meta["step"] == 6 and variables["params"]["w"].tolist() == [6.0] * 4
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and str(tmp_path / "best") in warnings[0] and str(tmp_path / "ckpt") in warnings[0]
    for step in ("3", "6"):
        _truncate_arrays(tmp_path / "ckpt" / step)
    with pytest.raises(ValueError) as err:
        ckpt.load_module_variables(str(tmp_path), "backbone")
    assert str(tmp_path / "best" / "6") in str(err.value) and str(tmp_path / "ckpt" / "6") in str(err.value)


def test_empty_workdir_config_names_the_file(tmp_path):
    from fsg_jax.train import checkpoint as ckpt

    (tmp_path / "config.json").write_text("")
    with pytest.raises(ValueError, match="config.json"):
        ckpt.read_workdir_config(str(tmp_path))
    (tmp_path / "config.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a JSON object"):
        ckpt.read_workdir_config(str(tmp_path))


# ---- plot ------------------------------------------------------------------------------------------------


def test_plot_bad_inputs(capsys, tmp_path):
    w = tmp_path / "w"
    assert "metrics.jsonl" in cli_error(capsys, "plot", str(w))
    w.mkdir()
    (w / "metrics.jsonl").write_text('{"step": 1, "split": "train", "loss": 1.0}\n{"step": 2, "spl\n')
    assert f"{w / 'metrics.jsonl'} line 2" in cli_error(capsys, "plot", str(w))
    (w / "metrics.jsonl").write_text('{"step": 1, "split": "train", "loss": 1.0}\n')
    assert str(tmp_path / "nodir") in cli_error(capsys, "plot", str(w), "--out", str(tmp_path / "nodir" / "c.png"))
    assert sorted(os.listdir(tmp_path)) == ["w"] and os.listdir(w) == ["metrics.jsonl"]


# ---- the other commands: their first checks ---------------------------------------------------------------


def test_tables_missing_config(capsys, tmp_path):
    assert str(tmp_path / "none.py") in cli_error(capsys, "tables", "--config", str(tmp_path / "none.py"),
                                                  "--out", str(tmp_path / "t"))
    assert not (tmp_path / "t").exists()


def test_predict_missing_query(capsys, tmp_path):
    line = cli_error(capsys, "predict", "--rgb", str(tmp_path / "q.png"), "--depth", str(tmp_path / "d.png"),
                     "--support", str(tmp_path), "--checkpoint", str(tmp_path / "w"))
    assert str(tmp_path / "q.png") in line


def test_import_weights_missing_file(capsys, tmp_path):
    line = cli_error(capsys, "import-weights", "--name", "backbone", "--pth", str(tmp_path / "none.pth"),
                     "--out", str(tmp_path / "iw"))
    assert str(tmp_path / "none.pth") in line and not (tmp_path / "iw").exists()


def test_sim_trials_missing_synthetic_root(capsys, tmp_path):
    line = cli_error(capsys, "sim-trials", "--synthetic-root", str(tmp_path / "none"), "--out", str(tmp_path / "s"))
    assert str(tmp_path / "none") in line and not (tmp_path / "s").exists()


def test_sim_trials_garbage_synthetic_json(capsys, tmp_path):
    (tmp_path / "synthetic.json").write_text("")
    line = cli_error(capsys, "sim-trials", "--synthetic-root", str(tmp_path), "--out", str(tmp_path / "s"))
    assert str(tmp_path / "synthetic.json") in line and not (tmp_path / "s").exists()


def test_every_command_has_a_case_here():
    from fsg_jax.cli import COMMANDS

    text = open(__file__).read()
    assert [c for c in COMMANDS if f'"{c}"' not in text] == []

