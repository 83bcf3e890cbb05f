import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from fsg_jax.data import convert as convert_mod
from fsg_jax.data.dataset import OfflineDataset
from fsg_jax.data.graspnet import GraspNetFormatError, GraspNetRoot
from fsg_jax.data.grasps import load_frame_rects
from fsg_jax.data.heatmaps import grasp_maps


@pytest.fixture(scope="module")
def converted(fixture_root, tmp_path_factory):
    root, _ = fixture_root
    out = str(tmp_path_factory.mktemp("offline"))
    convert_mod.convert(root, out, progress=False)
    return root, out


def test_round_trip(converted):
    root, out = converted
    ds = OfflineDataset(out)
    gn = GraspNetRoot(root)
    assert ds.splits == ["train", "test_similar"] and len(ds) == 4
    assert ds.frames("train") == [(0, 0), (0, 1)]
    for split in ds.splits:
        for i, (scene, ann) in enumerate(ds.frames(split)):
            ex = ds.example(split, i)
            assert (ex["scene_id"], ex["ann_id"]) == (scene, ann)
            assert np.array_equal(ex["rgb"], gn.rgb(scene, ann)) and np.array_equal(ex["depth"], gn.depth(scene, ann))
            assert ex["depth"].dtype == np.uint16 and np.array_equal(ex["label"], gn.label(scene, ann))
            fr = load_frame_rects(gn, scene, ann)
            assert np.array_equal(ex["rects"], fr.rects) and np.array_equal(ex["rect_widths_m"], fr.widths_m)
            maps = grasp_maps(fr.rects, fr.widths_m, ex["rgb"].shape[:2])
            for name in ("owner", "angle", "width"):
                assert np.array_equal(ex[name], maps[name])
            np.testing.assert_allclose(ex["camK"], gn.camK(scene))
            lab = gn.label(scene, ann)
            assert ex["object_pixels"].tolist() == [int((lab == o + 1).sum()) for o in ex["object_ids"]]
    # every class of the fixture covers ~4,600 px >= 2,048 in each frame
    assert ds.class_frames("test_similar") == {7: [0, 1], 12: [0, 1]}
    assert ds.metadata["params"]["max_approach_angle"] == 0.1


def test_resume_skips_finished_scenes_and_rebuilds_splits(converted, tmp_path):
    root, out = converted
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    shard = out2 / "_scenes" / "scene_0000.npz"
    stamp = shard.stat().st_mtime_ns
    os.remove(out2 / "_scenes" / "scene_0130.npz")  # as if killed after scene 0
    (out2 / "_scenes" / ".scene_0130.x.npz.tmp").write_bytes(b"partial")  # a stray temp file is ignored
    convert_mod.convert(root, str(out2), progress=False)
    assert shard.stat().st_mtime_ns == stamp
    ds = OfflineDataset(str(out2))
    assert len(ds) == 4 and np.array_equal(ds.example("test_similar", 1)["owner"], OfflineDataset(out).example("test_similar", 1)["owner"])


def test_resume_with_other_params_is_refused(converted, tmp_path):
    root, out = converted
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    with pytest.raises(ValueError, match="other parameters"):
        convert_mod.convert(root, str(out2), params=convert_mod.ConvertParams(max_approach_angle=0.2), progress=False)


def test_label_id_not_in_scene(fixture_root, tmp_path):
    import cv2

    root, _ = fixture_root
    dst = tmp_path / "root"
    shutil.copytree(root, dst)
    lab = cv2.imread(str(dst / "scenes/scene_0000/kinect/label/0001.png"), cv2.IMREAD_UNCHANGED)
    lab[:5, :5] = 42
    cv2.imwrite(str(dst / "scenes/scene_0000/kinect/label/0001.png"), lab)
    out = tmp_path / "out"
    with pytest.raises(GraspNetFormatError, match=r"label/0001\.png .* object ids \[41\]"):
        convert_mod.convert(str(dst), str(out), scenes=[0], progress=False)
    assert not (out / "_scenes" / "scene_0000.npz").exists()
    assert not list((out / "_scenes").glob("*.tmp"))


def test_cli_convert_parallel_inspect_and_no_tensorflow(fixture_root, tmp_path):
    root, _ = fixture_root
    out = tmp_path / "cli"
    code = (
        "import sys; from fsg_jax.cli import main;"
        f"rc = main(['convert', '--root', {root!r}, '--out', {str(out)!r}, '--workers', '2']);"
        f"rc |= main(['inspect', {str(out)!r}, '--split', 'test_similar', '--index', '1']);"
        "assert 'tensorflow' not in sys.modules, 'tensorflow was imported';"
        "sys.exit(rc)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "[test_similar] 2 frames from 1 scenes" in res.stdout
    png = out / "inspect.png"
    assert png.stat().st_size > 20_000
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.std() > 10  # a real picture, not a blank canvas
    assert len(OfflineDataset(str(out))) == 4


def test_cli_reports_bad_root(tmp_path, capsys):
    from fsg_jax.cli import main

    rc = main(["convert", "--root", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "GraspNet root" in capsys.readouterr().err


def test_builder_leaves_no_temp_dir_and_asks_no_bucket(tmp_path, monkeypatch):
    # tfds's DatasetInfo.initialize_from_bucket (run for every builder without dataset_info.json) queries
    # GCS and leaves an empty /tmp/tmp*tfds folder each time; our builder's info skips it
    import tempfile

    from fsg_jax.data.dataset import make_builder

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    builder = make_builder(str(tmp_path / "out"), {"train": []}, {"note": "test"})
    assert builder.info.metadata["note"] == "test"
    assert os.listdir(scratch) == []


def test_identical_conversions_give_identical_bytes(converted, tmp_path):
    """The same root converted again, in another process (protobuf's map order changes between processes):
    every shard and array_record file has the same bytes."""
    root, out = converted
    out2 = tmp_path / "again"
    code = f"from fsg_jax.data.convert import convert; convert({root!r}, {str(out2)!r}, progress=False)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    names = sorted(p.relative_to(out2).as_posix() for p in out2.rglob("*") if p.is_file())
    assert any(n.endswith("array_record-00000-of-00001") for n in names) and any(n.endswith(".npz") for n in names)
    assert names == sorted(p.relative_to(out).as_posix() for p in pathlib.Path(out).rglob("*") if p.is_file())
    assert [n for n in names if (out2 / n).read_bytes() != (pathlib.Path(out) / n).read_bytes()] == []


# ---- damaged shards: named by file and split --------------------------------------------------------------


def _damaged_copy(out, tmp_path, split, damage):
    """A copy of the converted dataset whose `split` shard is truncated to `damage` bytes, or has 400 bytes
    overwritten at offset 200 when `damage` is 'flip'."""
    dst = tmp_path / "damaged"
    shutil.copytree(out, dst)
    (shard,) = [p for p in dst.rglob(f"*-{split}.array_record-*")]
    if damage == "flip":
        data = bytearray(shard.read_bytes())
        data[200:600] = bytes(400)
        shard.write_bytes(bytes(data))
    else:
        os.truncate(shard, damage)
    return str(dst), str(shard)


@pytest.mark.parametrize("damage", [0, 1000, 100_000, "flip"])
def test_a_damaged_shard_is_named_with_its_split(converted, tmp_path, damage):
    _, out = converted
    dst, shard = _damaged_copy(out, tmp_path, "test_similar", damage)
    ds = OfflineDataset(dst)
    assert ds.check("train") == 2 and ds.example("train", 1)["ann_id"] == 1  # the other split reads
    with pytest.raises(ValueError) as err:
        ds.example("test_similar", 0)
    line = str(err.value)
    assert line.startswith(f"{shard} (split 'test_similar'): corrupt or truncated array_record shard (")
    assert "\n" not in line and line.endswith("convert the dataset again")


def test_check_every_record_and_a_count_mismatch(converted, tmp_path, monkeypatch):
    from fsg_jax.data import dataset

    _, out = converted
    ds = OfflineDataset(out)
    assert [ds.check(s, every_record=True) for s in ds.splits] == [2, 2]
    (path, n), = ds.shards("train")
    with pytest.raises(ValueError, match=r"holds 2 records, dataset_info.json says 3"):
        dataset.check_shard(path, 3, "train")
    # a record the reader returns but that does not decode: named with its record index
    monkeypatch.setattr(dataset, "decode_png", lambda data, what, **kw: (_ for _ in ()).throw(ValueError(
        f"corrupt PNG bytes ({what})")))
    with pytest.raises(ValueError) as err:
        OfflineDataset(out).check("test_similar", every_record=True)
    assert str(err.value).startswith(f"{ds.shards('test_similar')[0][0]} (split 'test_similar', record 0): "
                                     "corrupt PNG bytes (rgb_png)")


def test_read_errors_name_the_shard_and_record():
    from fsg_jax.data.dataset import _NamedReads

    class Broken:
        def __len__(self):
            return 5

        def __getitem__(self, i):
            if i >= 5:
                raise IndexError(i)
            raise RuntimeError("Corrupted Riegeli/records file: chunk data hash mismatch\nmore detail")

    src = _NamedReads(Broken(), "train", [("a.array_record-00000-of-00002", 2), ("a.array_record-00001-of-00002", 3)])
    with pytest.raises(ValueError) as err:
        src[3]
    assert str(err.value) == ("a.array_record-00001-of-00002 (split 'train', record 3): corrupt record (Corrupted "
                              "Riegeli/records file: chunk data hash mismatch); convert the dataset again")
    with pytest.raises(IndexError):
        src[5]
