"""Rect subsampling at conversion (`--max-rects-per-object`, upstream's loader keeps 300 per object)."""

import os
import shutil

import numpy as np
import pytest

from fsg_jax.data import convert as convert_mod
from fsg_jax.data.dataset import OfflineDataset
from fsg_jax.data.graspnet import GraspNetRoot
from fsg_jax.data.grasps import load_frame_rects
from fsg_jax.data.heatmaps import grasp_maps, subsample_per_object
from fsg_jax.data.shards import read_shard_source


def test_subsample_hand_case():
    ids = np.array([1] * 10 + [2] * 3 + [1] * 2)
    k = subsample_per_object(ids, 4, seed=5, scene_id=3, ann_id=7)
    rows1 = np.r_[0:10, 13:15]
    want1 = rows1[np.random.default_rng([5, 3, 7, 1]).choice(12, 4, replace=False)]
    assert k.tolist() == sorted(want1.tolist() + [10, 11, 12])  # object 2 has only 3: all kept
    assert np.array_equal(k, subsample_per_object(ids, 4, 5, 3, 7))  # deterministic
    assert not np.array_equal(k, subsample_per_object(ids, 4, 6, 3, 7))  # another seed, another draw
    assert np.array_equal(subsample_per_object(ids, None, 5, 3, 7), np.arange(15))
    assert np.array_equal(subsample_per_object(ids, 0, 5, 3, 7), np.arange(15))


@pytest.fixture(scope="module")
def full_and_sub(fixture_root, tmp_path_factory):
    root, _ = fixture_root
    out = str(tmp_path_factory.mktemp("sub"))
    convert_mod.convert(root, out, progress=False, params=convert_mod.ConvertParams(max_rects_per_object=3,
                                                                                   subsample_seed=1))
    return root, out


def test_converted_subsample_is_recorded_and_drawn(full_and_sub):
    root, out = full_and_sub
    ds, gn = OfflineDataset(out), GraspNetRoot(root)
    fewer = 0
    for split in ds.splits:
        for i, (scene, ann) in enumerate(ds.frames(split)):
            ex = ds.example(split, i)
            fr = load_frame_rects(gn, scene, ann)
            k = subsample_per_object(fr.rects[:, 6], 3, 1, scene, ann)
            assert np.array_equal(ex["rects"], fr.rects[k]) and np.array_equal(ex["rect_widths_m"], fr.widths_m[k])
            _, n = np.unique(ex["rects"][:, 6], return_counts=True)
            assert n.max() <= 3
            fewer += len(k) < len(fr.rects)
            maps = grasp_maps(fr.rects[k], fr.widths_m[k], ex["rgb"].shape[:2])
            assert np.array_equal(ex["owner"], maps["owner"]) and np.array_equal(ex["angle"], maps["angle"])
    assert fewer > 0  # the fixture has objects with more than 3 rects
    src = read_shard_source(os.path.join(out, "_scenes", "scene_0000.npz"))
    assert src["max_rects_per_object"] == 3 and src["subsample_seed"] == 1
    assert ds.metadata["params"]["max_rects_per_object"] == 3


def test_changed_subsample_reconverts(full_and_sub, tmp_path):
    root, out = full_and_sub
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    shard = out2 / "_scenes" / "scene_0000.npz"
    stamp = shard.stat().st_mtime_ns
    same = convert_mod.ConvertParams(max_rects_per_object=3, subsample_seed=1)
    convert_mod.convert(root, str(out2), params=same, progress=False)
    assert shard.stat().st_mtime_ns == stamp  # the same setting resumes
    convert_mod.convert(root, str(out2), params=convert_mod.ConvertParams(), progress=False)  # every rect
    assert shard.stat().st_mtime_ns != stamp and "max_rects_per_object" not in read_shard_source(str(shard))
    ex = OfflineDataset(str(out2)).example("train", 0)
    assert np.array_equal(ex["rects"], load_frame_rects(GraspNetRoot(root), 0, 0).rects)


def test_cli_rejects_a_negative_limit(fixture_root, tmp_path, capsys):
    from fsg_jax import cli

    root, _ = fixture_root
    assert cli.main(["convert", "--root", root, "--out", str(tmp_path / "o"), "--max-rects-per-object", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["fsg-jax convert: error: --max-rects-per-object must be >= 0 (0 keeps every rect), got -1"]
    assert not (tmp_path / "o").exists()
