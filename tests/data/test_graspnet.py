import os
import shutil

import numpy as np
import pytest

from fsg_jax.data import graspnet
from fsg_jax.data.graspnet import KINECT_K, KINECT_SIZE, GraspNetFormatError, GraspNetRoot, kinect_camk


def test_splits():
    assert graspnet.split_scene_ids("train") == list(range(100))
    assert graspnet.split_scene_ids("test_similar")[0] == 130 and graspnet.split_scene_ids("test_novel")[-1] == 189
    assert graspnet.split_scene_ids([5, 7]) == [5, 7]
    assert [graspnet.scene_split(s) for s in (0, 99, 100, 129, 130, 160, 189)] == [
        "train", "train", "test_seen", "test_seen", "test_similar", "test_novel", "test_novel"]
    with pytest.raises(ValueError, match="unknown split"):
        graspnet.split_scene_ids("val")


def test_reader_loads_everything(fixture_root):
    root, info = fixture_root
    gn = GraspNetRoot(root)
    assert gn.scene_ids("all") == [0, 130] and gn.scene_ids("test_similar") == [130]
    assert gn.ann_ids(0) == [0, 1]
    assert gn.object_ids(130) == [7, 12]
    np.testing.assert_allclose(gn.camK(0), info["camK"])
    np.testing.assert_allclose(gn.camera_poses(0), info["scenes"][0]["camera_poses"])
    assert gn.cam0_wrt_table(0).shape == (4, 4)
    rgb, depth, label = gn.rgb(0, 1), gn.depth(0, 1), gn.label(0, 1)
    assert rgb.dtype == np.uint8 and rgb.shape == (720, 1280, 3)
    assert depth.dtype == np.uint16 and label.dtype == np.uint8
    assert set(np.unique(label)) == {0, 4, 8}
    assert depth[label == 4].min() >= 400 and depth[label == 0].max() == 520
    meta = gn.meta(0, 1)
    assert meta.object_ids.tolist() == [3, 7] and meta.factor_depth == 1000.0
    xml = gn.annotation_poses(0, 1)
    assert [o for o, _ in xml] == [3, 7]
    for (oid, pose), want, meta_pose in zip(xml, info["scenes"][0]["frames"][1], meta.poses):
        np.testing.assert_allclose(pose, want[1], atol=2e-4)  # the XML keeps 4 decimals
        np.testing.assert_allclose(meta_pose, want[1], atol=1e-6)
    labels = gn.grasp_labels(3)
    assert labels.offsets.shape == (6, 300, 12, 4, 3) and labels.scores.dtype == np.float32
    assert gn.grasp_labels(3) is labels  # cached
    coll = gn.collision_labels(0)
    assert len(coll) == 2 and coll[0].dtype == bool and coll[0].shape == (6, 300, 12, 4)


def test_xml_pose_chain_matches_rotation():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = np.round(q, 4)
        m = graspnet.pose_from_xml_entry([0.1, 0.2, 0.3], q)
        np.testing.assert_allclose(m[:3, :3], graspnet.quat_to_matrix(q), atol=1e-6)
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-6)


@pytest.fixture()
def broken_root(fixture_root, tmp_path):
    root, _ = fixture_root
    dst = tmp_path / "root"
    shutil.copytree(root, dst)
    return dst


def test_missing_meta_names_the_file(broken_root):
    os.remove(broken_root / "scenes/scene_0000/kinect/meta/0001.mat")
    with pytest.raises(FileNotFoundError, match=r"scene_0000/kinect/meta/0001\.mat \(GraspNet meta file\) is missing"):
        GraspNetRoot(broken_root).meta(0, 1)


def test_corrupt_meta(broken_root):
    (broken_root / "scenes/scene_0000/kinect/meta/0000.mat").write_bytes(b"not a mat file at all")
    with pytest.raises(GraspNetFormatError, match=r"meta/0000\.mat \(GraspNet meta file\)"):
        GraspNetRoot(broken_root).meta(0, 0)


def test_truncated_npz(broken_root):
    path = broken_root / "grasp_label/003_labels.npz"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(GraspNetFormatError, match=r"003_labels\.npz \(grasp labels of object 3\) is truncated"):
        GraspNetRoot(broken_root).grasp_labels(3)


def test_wrong_image_size(broken_root):
    import cv2

    cv2.imwrite(str(broken_root / "scenes/scene_0000/kinect/depth/0000.png"), np.zeros((10, 12), np.uint16))
    with pytest.raises(GraspNetFormatError, match=r"depth/0000\.png \(depth image\) is 12x10, expected 1280x720"):
        GraspNetRoot(broken_root).depth(0, 0, shape=(720, 1280))


def test_corrupt_png_and_xml(broken_root):
    (broken_root / "scenes/scene_0000/kinect/rgb/0000.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(GraspNetFormatError, match=r"rgb/0000\.png \(RGB image\) is not a readable PNG"):
        GraspNetRoot(broken_root).rgb(0, 0)
    (broken_root / "scenes/scene_0000/kinect/annotations/0000.xml").write_text("<scene><obj><obj_id>3</obj_id></obj></scene>")
    with pytest.raises(GraspNetFormatError, match=r"annotations/0000\.xml .* has 1 children, expected 5"):
        GraspNetRoot(broken_root).annotation_poses(0, 0)


def test_bad_root_and_camera(tmp_path):
    with pytest.raises(FileNotFoundError, match="GraspNet root"):
        GraspNetRoot(tmp_path / "nope")
    with pytest.raises(ValueError, match="camera must be"):
        GraspNetRoot(tmp_path, camera="zed")


def test_kinect_camk_scales_the_full_frame_intrinsics():
    assert KINECT_SIZE == (1280, 720)
    np.testing.assert_array_equal(kinect_camk(KINECT_SIZE), KINECT_K)
    half = kinect_camk((640, 360))  # both axes halved: focal lengths and principal point halve, the last row stays
    np.testing.assert_allclose(half, [[315.77432251, 0.0, 319.217586645], [0.0, 315.603759765, 183.24952033],
                                      [0.0, 0.0, 1.0]], rtol=1e-12)
    wide = kinect_camk((320, 720))  # only the width quartered: fy and cy unchanged
    np.testing.assert_allclose(wide[1], KINECT_K[1], rtol=1e-12)
    np.testing.assert_allclose(wide[0], KINECT_K[0] / 4, rtol=1e-12)
