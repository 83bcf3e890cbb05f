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


# ---- the overwrite rule (every command that writes a folder) ---------------------------------------------


def _victim(tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "mine.txt").write_text("mine")
    return victim


WRITERS = {  # command -> its arguments besides --out; each fails at the overwrite check, before any work
    "import-weights": ["--name", "ggcnn", "--pth", "none.pth", "--force"],
    "synth": [*SYNTH_TINY, "--force"],
    "convert": ["--root", "none"],
    "tables": ["--config", "none.py"],
    "sim-trials": ["--model", "random"],
}


@pytest.mark.parametrize("cmd", list(WRITERS))
def test_no_command_writes_into_a_folder_it_did_not_write(capsys, tmp_path, cmd):
    victim = _victim(tmp_path)
    line = cli_error(capsys, cmd, "--out", str(victim), *WRITERS[cmd])
    assert str(victim) in line and "did not write" in line, line
    assert tree(victim) == {"mine.txt": b"mine"} and sorted(os.listdir(tmp_path)) == ["victim"]


@pytest.mark.parametrize("cmd", ["import-weights", "synth"])
def test_force_never_turns_a_file_into_a_folder(capsys, tmp_path, cmd):
    q = tmp_path / "q.png"
    q.write_bytes(b"an image")
    line = cli_error(capsys, cmd, "--out", str(q), *WRITERS[cmd])
    assert str(q) in line and "is a file" in line, line
    assert q.read_bytes() == b"an image"


@pytest.mark.parametrize("where", [".", "..", "project"])
def test_out_is_never_the_current_or_project_folder_or_a_parent(capsys, tmp_path, monkeypatch, where):
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    out = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) if where == "project" else where
    line = cli_error(capsys, "import-weights", "--out", out, *WRITERS["import-weights"])
    assert "refusing to write there" in line and ("current folder" in line or "project folder" in line), line
    assert os.listdir(tmp_path) == ["cwd"] and os.listdir(tmp_path / "cwd") == []


def test_predict_checks_overlay_and_json_before_inference(capsys, tmp_path):
    args = ["predict", "--rgb", str(tmp_path / "q.png"), "--depth", str(tmp_path / "d.png"), "--support",
            str(tmp_path), "--checkpoint", str(tmp_path / "w")]  # none exists: the output check comes first
    (tmp_path / "dir.png").mkdir()
    assert "is a folder" in cli_error(capsys, *args, "--overlay", str(tmp_path / "dir.png"))
    assert "not an image file name" in cli_error(capsys, *args, "--overlay", str(tmp_path / "o.txt"))
    assert "--json" in cli_error(capsys, *args, "--json", str(tmp_path / "dir.png"))
    if not IS_ROOT:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        line = cli_error(capsys, *args, "--overlay", str(ro / "o.png"))
        assert str(ro) in line and "not writable" in line, line


# ---- import-weights: bad weights, named --------------------------------------------------------------------


def test_truncated_zip_and_unknown_opcode_name_the_file(capsys, tmp_path):
    cut, op = tmp_path / "cut.pth", tmp_path / "op.pth"
    cut.write_bytes(b"PK\x03\x04" + b"\x00" * 40)  # a zip's first bytes, then nothing usable
    op.write_bytes(b"\x80\x02\xff\x00")  # protocol 2, then opcode 0xff, which pickle does not know
    for pth, needle in ((cut, "truncated or damaged zip"), (op, "opcode")):
        line = cli_error(capsys, "import-weights", "--name", "ggcnn", "--pth", str(pth), "--out", str(tmp_path / "o"))
        assert str(pth) in line and needle in line, line
    assert sorted(os.listdir(tmp_path)) == ["cut.pth", "op.pth"]


@pytest.fixture()
def ggcnn_sd():
    torch = pytest.importorskip("torch")
    from fsg_jax.testing import torch_reference as tr

    return torch, tr, tr.randomize_(tr.TorchGGCNN(1), seed=1).state_dict()


def _import(capsys, tmp_path, name, sd_or_module, *extra):
    torch, tr = pytest.importorskip("torch"), pytest.importorskip("fsg_jax.testing.torch_reference")
    pth = tmp_path / "w.pt"
    if isinstance(sd_or_module, dict):
        torch.save(sd_or_module, pth)
    else:
        tr.save_as_upstream(sd_or_module, pth)
    rc = main(["import-weights", "--name", name, "--pth", str(pth), "--out", str(tmp_path / "o"), *extra])
    return rc, capsys.readouterr().err.splitlines(), pth


def test_non_finite_tensor_is_refused_naming_its_key(capsys, tmp_path, ggcnn_sd):
    _, _, sd = ggcnn_sd
    sd["conv2.weight"][0, 0, 0, 0] = float("nan")
    rc, err, pth = _import(capsys, tmp_path, "ggcnn", sd)
    assert rc == 2 and len(err) == 1 and str(pth) in err[0] and "conv2.weight" in err[0] and "non-finite" in err[0]
    assert not (tmp_path / "o").exists()


def test_a_dtype_cast_is_said_in_one_line(capsys, tmp_path, ggcnn_sd):
    from fsg_jax.models import import_cli

    _, _, sd = ggcnn_sd
    sd["conv1.weight"], sd["conv2.bias"] = sd["conv1.weight"].double(), sd["conv2.bias"].round().long()
    rc, err, _ = _import(capsys, tmp_path, "ggcnn", sd)
    warnings = [ln for ln in err if ln.startswith("warning:")]
    assert rc == 0 and len(warnings) == 1, err
    assert "float64 -> float32" in warnings[0] and "int64 -> float32" in warnings[0] and "conv2.bias" in warnings[0]
    got = import_cli.load_variables(str(tmp_path / "o"))["params"]["conv2"]["bias"]
    np.testing.assert_array_equal(got, sd["conv2.bias"].numpy().astype(np.float32))
    # the build overrides used are recorded next to the weights, and --force replaces our own output
    assert import_cli.read_meta(str(tmp_path / "o"))["model"] == {"name": "ggcnn", "in_channels": 1,
                                                                  "filters": (32, 16, 8, 8, 16, 32)}
    assert _import(capsys, tmp_path, "ggcnn", sd)[0] == 2
    assert _import(capsys, tmp_path, "ggcnn", sd, "--force")[0] == 0
    assert sorted(os.listdir(tmp_path)) == ["o", "w.pt"]  # no temporary left beside it


def test_wrong_name_says_what_the_file_holds(capsys, tmp_path, ggcnn_sd):
    _, tr, sd = ggcnn_sd
    rc, err, pth = _import(capsys, tmp_path, "ggcnn2", sd)
    assert rc == 2 and 1 < len(err) <= 6 and str(pth) in err[0] and "its keys fit --name ggcnn" in err[0], err
    rc, err, _ = _import(capsys, tmp_path, "ggcnn", tr.TorchGRConvNet(4, 8))  # a pickled GR-ConvNet
    assert rc == 2 and len(err) <= 6 and "pickled inference.models.grconvnet3.GenerativeResnet" in err[0], err
    assert "--name grconvnet" in err[0]


@pytest.mark.parametrize("damage", ["missing", "mis-shaped", "mis-shaped size key"])
def test_a_bad_key_is_named_first(capsys, tmp_path, ggcnn_sd, damage):
    torch, _, sd = ggcnn_sd
    if damage == "missing":
        del sd["conv3.weight"]
    elif damage == "mis-shaped":
        sd["conv3.bias"] = torch.zeros(5)
    else:  # a key the sizes are read from: the bad key is named, not the ones the wrong size then misfits
        sd["conv1.weight"] = torch.zeros(33, 1, 9, 9)
    rc, err, pth = _import(capsys, tmp_path, "ggcnn", sd)
    want = {"missing": "missing key: conv3.weight", "mis-shaped": "shape mismatch: conv3.bias: checkpoint (5,)",
            "mis-shaped size key": "shape mismatch: conv1.weight: checkpoint (9, 9, 1, 33) vs model (9, 9, 1, 32)"}[damage]
    assert rc == 2 and len(err) == 1 and str(pth) in err[0] and want in err[0], err
    assert not (tmp_path / "o").exists()


def test_every_command_has_a_case_here():
    from fsg_jax.cli import COMMANDS

    text = open(__file__).read()
    assert [c for c in COMMANDS if f'"{c}"' not in text] == []



# ==== issue 31, items 2 / 7 / 8: bounded start, damaged shards, implausible tables configs =================
# (kept as one block at the end of the file)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _process_flags(port: int, n: int, i: int) -> list[str]:
    return ["--coordinator", f"localhost:{port}", "--num-processes", str(n), "--process-id", str(i),
            "--init-timeout", "1"]


def test_train_without_a_coordinator_is_one_line_within_the_init_timeout(capsys, tmp_path):
    port = _free_port()
    argv = ["--config", f"{TINY_EXPERIMENT}:backbone", "--workdir", str(tmp_path / "w"), "--no-progress"]
    line = cli_error(capsys, "train", *argv, *_process_flags(port, 2, 1))
    assert line == (f"fsg-jax train: error: process 1 of 2: no coordinator at localhost:{port} within 1 s "
                    "(--init-timeout): process 0 did not start, or the address is wrong or unreachable")
    line = cli_error(capsys, "train", *argv, *_process_flags(port, 3, 0))
    assert line == (f"fsg-jax train: error: process 0 of 3: processes 1, 2 did not join the coordinator "
                    f"localhost:{port} within 1 s (--init-timeout); start every process with the same "
                    "--coordinator and --num-processes")
    assert "--init-timeout" in cli_error(capsys, "train", *argv, *_process_flags(port, 2, 0)[:-1], "0")
    assert os.listdir(tmp_path) == []


def test_a_missing_or_mismatched_peer_is_named_to_every_process():
    import threading

    from fsg_jax.train.distributed import rendezvous

    def run(port, n, i, out):
        try:
            rendezvous(f"localhost:{port}", n, i, 1.0)
            out[i] = "joined"
        except (OSError, ValueError) as err:
            out[i] = f"{type(err).__name__}: {err}"

    for ns, expect in (((3, 3), "TimeoutError: process {i} of 3: process 2 did not join the coordinator"),
                       ((2, 3), "ValueError: process {i} of {n}: coordinator localhost:{port}: process 1 was "
                                "started with --num-processes 3, process 0 with 2")):
        port, out = _free_port(), {}
        threads = [threading.Thread(target=run, args=(port, n, i, out)) for i, n in enumerate(ns)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
        for i, n in enumerate(ns):
            assert out[i].startswith(expect.format(i=i, n=n, port=port)), out
    port, out = _free_port(), {}
    threads = [threading.Thread(target=run, args=(port, 2, i, out)) for i in (1, 0)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert out == {0: "joined", 1: "joined"}


@pytest.fixture()
def damaged(converted, tmp_path):
    """A copy of the converted fixture whose test_similar shard is cut to 1000 bytes; (dataset, shard)."""
    _, out = converted
    dst = tmp_path / "damaged"
    shutil.copytree(out, dst)
    (shard,) = dst.rglob("*-test_similar.array_record-*")
    os.truncate(shard, 1000)
    return str(dst), str(shard)


def test_inspect_names_a_truncated_shard(capsys, damaged):
    ds, shard = damaged
    for extra in ([], ["--verify"]):
        line = cli_error(capsys, "inspect", ds, "--png", os.path.join(ds, "x.png"), *extra)
        assert line.startswith(f"fsg-jax inspect: error: {shard} (split 'test_similar'): corrupt or truncated "
                               "array_record shard (")
    assert not os.path.exists(os.path.join(ds, "x.png"))


def test_train_names_a_truncated_shard_before_building_anything(capsys, damaged, tmp_path):
    ds, shard = damaged
    line = cli_error(capsys, "train", "--config", f"{TINY_EXPERIMENT}:backbone", "--workdir", str(tmp_path / "w"),
                     "--no-progress", f"--config.data.path={ds}",
                     "--config.data.train_split=test_similar", "--config.data.val_split=train")
    assert line.startswith(f"fsg-jax train: error: {shard} (split 'test_similar'): corrupt or truncated")
    assert not (tmp_path / "w" / "ckpt").exists()


def test_inspect_verify_reads_every_record(capsys, converted, tmp_path):
    _, out = converted
    assert main(["inspect", out, "--verify", "--png", str(tmp_path / "x.png")]) == 0
    err = capsys.readouterr().err
    assert "verified [train]: 2 records in 1 shard(s)" in err and "verified [test_similar]: 2 records" in err


TABLES_CONFIG = '''
import ml_collections
def get_config(arg=None):
    c = ml_collections.ConfigDict()
    c.data_path = {data!r}
    c.splits = ["train", "test_similar"]
    c.eval = dict(episodes=2, fss_episodes=2, fss_shots=5, seed=1, batch_size=2, image_size=None,
                  crop_size=None, min_support_frames=None, unscorable="fail")
    c.rows = dict(fsgnet=dict(kind="fsgnet", workdirs=[{workdir!r}]))
    c.fss = dict(asgnet={{"0": {workdir!r}}})
    c.fss_split = "train"
    c.pictures = 0
    c.oracle = False
    return c
'''


def _tables_config(tmp_path, data: str) -> str:
    (tmp_path / "wd").mkdir(exist_ok=True)  # exists, so the row will run; it is never loaded
    path = tmp_path / "tables_cfg.py"
    path.write_text(TABLES_CONFIG.format(data=data, workdir=str(tmp_path / "wd")))
    return str(path)


def test_tables_checks_every_split_before_evaluating_any(capsys, damaged, tmp_path):
    ds, shard = damaged
    cfg = _tables_config(tmp_path, ds)
    line = cli_error(capsys, "tables", "--config", cfg, "--out", str(tmp_path / "t"))
    assert line.startswith(f"fsg-jax tables: error: {shard} (split 'test_similar'): corrupt or truncated")
    assert not (tmp_path / "t").exists()


@pytest.mark.parametrize("override, message", [
    ("--config.eval.episodes=0", "config.eval.episodes must be an integer >= 1, got 0"),
    ("--config.eval.fss_episodes=-1", "config.eval.fss_episodes must be an integer >= 1, got -1"),
    ("--config.eval.batch_size=0", "config.eval.batch_size must be an integer >= 1, got 0"),
    ("--config.eval.unscorable=drop", "config.eval.unscorable must be one of 'fail', 'exclude', got 'drop'"),
    ("--config.splits=['train','test_novel']", "split 'test_novel' is not in "),
])
def test_tables_config_ranges_are_one_line(capsys, converted, tmp_path, override, message):
    cfg = _tables_config(tmp_path, converted[1])
    line = cli_error(capsys, "tables", "--config", cfg, "--out", str(tmp_path / "t"), override)
    assert line.startswith(f"fsg-jax tables: error: {message}")
    assert not (tmp_path / "t").exists()


def test_tables_with_no_row_to_compute_fails(capsys, converted, tmp_path):
    cfg = _tables_config(tmp_path, converted[1])
    os.rmdir(tmp_path / "wd")
    line = cli_error(capsys, "tables", "--config", cfg, "--out", str(tmp_path / "t"))
    assert line == (f"fsg-jax tables: error: no row to compute: every work dir of config.rows and config.fss is "
                    f"missing ({tmp_path / 'wd'}); train them first or fix the work dirs")
    assert not (tmp_path / "t").exists()
