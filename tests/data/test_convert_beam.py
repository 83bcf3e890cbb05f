"""`fsg-jax convert --beam`: the per-scene phase on Beam's DirectRunner (2 worker processes) gives the local
converter's shards byte for byte and the same decoded records; an input error in a worker surfaces as the
local converter's one-line error."""

import os
import shutil

import numpy as np
import pytest

pytest.importorskip("apache_beam")

from fsg_jax.data import convert as convert_mod  # noqa: E402
from fsg_jax.data.convert_beam import pipeline_args  # noqa: E402
from fsg_jax.data.dataset import OfflineDataset  # noqa: E402


def _records(out):
    ds = OfflineDataset(out)
    return ds, {split: [ds.example(split, i) for i in range(len(ds.raw(split)))] for split in ds.splits}


def test_beam_direct_runner_equals_the_local_conversion(fixture_root, tmp_path):
    root, _ = fixture_root
    local, beam = str(tmp_path / "local"), str(tmp_path / "beam")
    convert_mod.convert(root, local, progress=False)
    args = pipeline_args([], workers=2)
    assert set(args) == {"--direct_num_workers=2", "--direct_running_mode=multi_processing",
                         "--default_sdk_harness_log_level=WARNING"}
    convert_mod.convert(root, beam, progress=False, beam=args)

    for name in sorted(os.listdir(os.path.join(local, "_scenes"))):  # shards with their source records
        with open(os.path.join(local, "_scenes", name), "rb") as a, open(os.path.join(beam, "_scenes", name), "rb") as b:
            assert a.read() == b.read(), name
    assert sorted(os.listdir(os.path.join(beam, "_scenes"))) == ["params.json", "scene_0000.npz", "scene_0130.npz"]
    ds_local, want = _records(local)
    ds_beam, got = _records(beam)
    assert ds_beam.metadata == ds_local.metadata and list(got) == ["train", "test_similar"]
    for split in want:
        assert len(got[split]) == len(want[split]) == 2
        for a, b in zip(want[split], got[split]):
            assert sorted(a) == sorted(b)
            for key in a:
                assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), (split, key)


def test_an_input_error_in_a_beam_worker_is_the_local_one_line_error(fixture_root, tmp_path):
    root, _ = fixture_root
    bad = tmp_path / "root"
    shutil.copytree(root, bad)
    (bad / "scenes" / "scene_0130" / "kinect" / "label" / "0001.png").write_bytes(b"not a png")
    with pytest.raises(ValueError) as local:
        convert_mod.convert(str(bad), str(tmp_path / "local"), progress=False)
    with pytest.raises(ValueError) as beam:  # the in-process DirectRunner: one worker, no process start-up
        convert_mod.convert(str(bad), str(tmp_path / "beam"), progress=False, beam=pipeline_args([], workers=1))
    assert type(beam.value) is type(local.value) and str(beam.value) == str(local.value)
    assert "0001.png" in str(beam.value)
    assert os.listdir(tmp_path / "beam" / "_scenes") == os.listdir(tmp_path / "local" / "_scenes")  # no report left


def test_beam_options():
    assert pipeline_args(["runner=DirectRunner", "direct_num_workers=3"], workers=2) == [
        "--runner=DirectRunner", "--direct_num_workers=3", "--default_sdk_harness_log_level=WARNING",
        "--direct_running_mode=multi_processing"]
    assert pipeline_args(["runner=DataflowRunner", "project=p", "default_sdk_harness_log_level=INFO"], workers=8) == [
        "--runner=DataflowRunner", "--project=p", "--default_sdk_harness_log_level=INFO"]
    with pytest.raises(ValueError, match="KEY=VALUE"):
        pipeline_args(["direct_num_workers"], workers=1)
    with pytest.raises(ValueError, match="Beam rejects"):
        pipeline_args(["direct_num_workers=two"], workers=1)


@pytest.mark.parametrize("args, needle", [
    (["--beam-option", "runner=DirectRunner"], "--beam-option is only used with --beam"),
    (["--beam", "--beam-option", "direct_num_workers"], "expected KEY=VALUE"),
    (["--beam", "--beam-option", "direct_num_workers=two"], "Beam rejects"),
])
def test_bad_beam_arguments_are_one_cli_line_and_write_nothing(capsys, fixture_root, tmp_path, args, needle):
    from fsg_jax.cli import main

    out = tmp_path / "out"
    assert main(["convert", "--root", fixture_root[0], "--out", str(out), *args]) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("fsg-jax convert: error: ")]
    assert len(lines) == 1 and needle in lines[0] and not out.exists()
