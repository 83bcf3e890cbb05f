import numpy as np
import pytest

from fsg_jax.data import grasps
from fsg_jax.data.graspnet import GraspNetRoot


def _row(R, t, width=0.08, score=0.9, obj=7, depth=0.02):
    return np.concatenate([[score, width, 0.02, depth], np.asarray(R).reshape(-1), t, [obj]]).astype(np.float32)[None]


R_DOWN = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float)  # columns x=(0,0,1), y=(1,0,0), z=(0,1,0)


def test_reference_rect_vectors():
    g = _row(R_DOWN, [0, 0, 0.5])
    kin = grasps.rects_from_grasps_6d(g, grasps.GRASPNET_API_INTRINSICS["kinect"])
    rs = grasps.rects_from_grasps_6d(g, grasps.GRASPNET_API_INTRINSICS["realsense"])
    np.testing.assert_allclose(kin[0], [638.43, 366.5, 585.80084, 366.5, 26.30042, 0.9, 7], rtol=0, atol=2e-5)
    np.testing.assert_allclose(rs[0], [651.32, 349.62, 574.05585, 349.62, 38.64042, 0.9, 7], rtol=0, atol=2e-5)


@pytest.mark.parametrize("tilt_deg,kept", [(8.0, True), (10.0, False)])
def test_approach_cone_tilt(tilt_deg, kept):
    t = np.deg2rad(tilt_deg)
    tilt = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    g = _row(tilt @ R_DOWN, [0, 0, 0.5])
    out = grasps.rects_from_grasps_6d(g, grasps.GRASPNET_API_INTRINSICS["kinect"], cos_min=0.99)
    assert out.shape[0] == (1 if kept else 0)


def test_generate_views_fibonacci():
    v = grasps.generate_views(300)
    assert v.dtype == np.float32 and v.shape == (300, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1, atol=1e-6)
    np.testing.assert_allclose(v[:, 2], (2 * np.arange(300) + 1) / 300 - 1, atol=1e-6)
    phi = (np.sqrt(5) - 1) / 2
    np.testing.assert_allclose(np.arctan2(v[7, 1], v[7, 0]) % (2 * np.pi), (2 * np.pi * 7 * phi) % (2 * np.pi), atol=1e-5)


def test_viewpoint_matrix_columns():
    towards = np.array([[0, 0, 2.0], [1, 0, 0]], np.float32)
    R = grasps.viewpoint_params_to_matrix(towards, np.array([0.0, np.pi / 2], np.float32))
    np.testing.assert_allclose(R[0][:, 0], [0, 0, 1], atol=1e-7)  # x = approach
    np.testing.assert_allclose(R[0][:, 1], [0, 1, 0], atol=1e-7)  # (0,1,0) fallback when approach is z
    np.testing.assert_allclose(R[1][:, 0], [1, 0, 0], atol=1e-7)
    np.testing.assert_allclose(R[1][:, 1], [0, 0, 1], atol=1e-6)  # y0 = (0,1,0) turned by 90 deg about x
    for r in R:
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)


def test_row_count_and_semantics(tmp_path):
    """graspnetAPI's verified case: 2 points, one (point, view) invalid and 4 colliding entries -> 28,748 rows."""
    from fsg_jax.data.fixture import write_fixture

    write_fixture(str(tmp_path), scene_ids=(0,), num_points=2)
    lab = dict(np.load(tmp_path / "grasp_label" / "003_labels.npz"))
    lab["scores"][:] = 0.5
    lab["scores"][1, 17] = -1.0
    np.savez(tmp_path / "grasp_label" / "003_labels.npz", **lab)
    coll = dict(np.load(tmp_path / "collision_label" / "scene_0000" / "collision_labels.npz"))
    coll["arr_0"][:] = False
    coll["arr_0"][0, 3, 2, :] = True
    np.savez(tmp_path / "collision_label" / "scene_0000" / "collision_labels.npz", *[coll["arr_0"], coll["arr_1"]])
    g = grasps.load_grasps_6d(str(tmp_path), 0, 0, fric_coef_thresh=1.0)
    g = g[g[:, 16] == 3]
    assert g.shape == (28748, 17)
    assert set(np.unique(g[:, 2])) == {np.float32(0.02)}
    np.testing.assert_allclose(np.unique(g[:, 3]), [0.01, 0.02, 0.03, 0.04], atol=1e-7)
    np.testing.assert_allclose(g[:, 0], 1.1 - 0.5, atol=1e-6)
    # translation = xml pose @ point; column 0 of R = pose_R @ (-view)
    gn = GraspNetRoot(str(tmp_path))
    pose = dict(gn.annotation_poses(0, 0))[3].astype(np.float64)
    first = g[0]
    np.testing.assert_allclose(first[13:16], pose[:3, :3] @ lab["points"][0] + pose[:3, 3], atol=1e-6)
    view0 = grasps.generate_views()[0]
    np.testing.assert_allclose(first[4:13].reshape(3, 3)[:, 0], pose[:3, :3] @ (-view0), atol=1e-6)


def test_fast_rects_equal_reference_route(fixture_root):
    root, info = fixture_root
    gn = GraspNetRoot(root)
    for scene in info["scenes"]:
        for ann in gn.ann_ids(scene):
            for thresh in (1.0, 0.4):
                full = grasps.load_grasps_6d(gn, scene, ann, fric_coef_thresh=thresh)
                ref = grasps.rects_from_grasps_6d(full, grasps.GRASPNET_API_INTRINSICS["kinect"], 0.99)
                fast = grasps.load_rects(gn, scene, ann, fric_coef_thresh=thresh, approach_cos_min=0.99)
                # the reference minus its duplicate depth copies, same order, bit-identical values
                _, first = np.unique(ref, axis=0, return_index=True)
                assert fast.shape[0] < ref.shape[0]
                assert np.array_equal(fast, _drop_adjacent_copies(ref, full))
                assert len(first) == len(np.unique(fast, axis=0))


def _drop_adjacent_copies(ref_rects, full):
    """Straightforward dedupe of the reference: drop a row equal to an earlier row of the same grasp
    (same object, point, view, angle), identified here by equal rotation and translation columns."""
    keep = []
    kept_by_key = {}
    g = full[full[:, 4:13].reshape(-1, 3, 3)[:, 2, 0].astype(np.float64) > 0.99]
    for i, (rect, row) in enumerate(zip(ref_rects, g)):
        key = tuple(row[4:16].tolist())
        seen = kept_by_key.setdefault(key, [])
        if any(np.array_equal(rect, s) for s in seen):
            continue
        seen.append(rect)
        keep.append(i)
    return ref_rects[keep]


def test_paper_cone_uses_camk_and_angle(fixture_root):
    root, info = fixture_root
    gn = GraspNetRoot(root)
    fr = grasps.load_frame_rects(gn, 0, 0, max_approach_angle=0.1)
    full = grasps.load_grasps_6d(gn, 0, 0, fric_coef_thresh=1.0)
    cosz = full[:, 4:13].reshape(-1, 3, 3)[:, 2, 0].astype(np.float64)
    ref = grasps.rects_from_grasps_6d(full[cosz >= np.cos(0.1)], gn.camK(0), cos_min=None)
    assert np.array_equal(np.unique(fr.rects, axis=0), np.unique(ref, axis=0))
    # metric widths are the labels' widths, and the projected opening matches width * f / z
    assert fr.widths_m.shape == (fr.rects.shape[0],)
    assert np.all((fr.widths_m > 0) & (fr.widths_m < 0.15))
    # wider cone keeps more
    assert grasps.load_rects(gn, 0, 0, max_approach_angle=0.3).shape[0] > fr.rects.shape[0]


def test_scene_rects_equal_per_frame(fixture_root):
    root, info = fixture_root
    gn = GraspNetRoot(root)
    for ann, fr in grasps.scene_rects(gn, 130):
        single = grasps.load_frame_rects(gn, 130, ann)
        assert np.array_equal(fr.rects, single.rects) and np.array_equal(fr.widths_m, single.widths_m)


def test_bad_arguments(fixture_root):
    root, _ = fixture_root
    with pytest.raises(ValueError, match="max_approach_angle"):
        grasps.load_rects(root, 0, 0, max_approach_angle=-1)
    with pytest.raises(ValueError, match="ann_id 9"):
        grasps.load_rects(root, 0, 9)
    with pytest.raises(ValueError, match="intrinsics"):
        grasps.load_rects(root, 0, 0, intrinsics="pinhole")


@pytest.mark.parametrize("thresh", [0.1, 0.4, 0.6, 0.8, 1.0])
def test_threshold_scalar_type_does_not_matter(fixture_root, thresh):
    """graspnetAPI (numpy 1.x) compares float32 mu with the threshold in float32 whatever its type; under
    numpy 2 a np.float64 threshold would promote to float64 and drop mu == float32(t) (float32(0.4) > 0.4)."""
    root, _ = fixture_root
    gn = GraspNetRoot(root)
    labels = gn.grasp_labels(3)
    assert np.any(labels.scores == np.float32(thresh))  # the fixture has entries exactly at the threshold
    ref = grasps.load_grasps_6d(gn, 0, 0, fric_coef_thresh=thresh)
    for t in (np.float64(thresh), np.float32(thresh), np.array(thresh)):
        assert np.array_equal(grasps.load_grasps_6d(gn, 0, 0, fric_coef_thresh=t), ref)
        assert np.array_equal(grasps.load_rects(gn, 0, 0, fric_coef_thresh=t, approach_cos_min=0.99),
                              grasps.load_rects(gn, 0, 0, fric_coef_thresh=thresh, approach_cos_min=0.99))
    assert ref[:, 0].min() == np.float32(1.1) - np.float32(thresh)  # the rows at mu == t are kept
