"""Pins fsg_jax/eval/metrics.py: GG-CNN's rectangle IoU, the paper's A_* outcomes, Wilson CIs, few-shot IoU."""

import math

import numpy as np
import pytest

from fsg_jax.data.rects import rect_angle, rect_opening_px, wrap_angle
from fsg_jax.data.decode import jaw_px_at_depth
from fsg_jax.eval import metrics as M

# --------------------------------------------------------------------------------------------------------
# An independent GG-CNN-equivalent IoU, written from the reference notes (§6), scalar and loop-based:
# points are (row, col); Grasp(center, angle, length, width).as_gr gives the corners; GraspRectangle.iou
# returns 0 past 30 deg, else fills both rectangles with skimage.draw.polygon (no shape), on a canvas of
# (max row + 1, max col + 1), and returns count(== 2) / count(> 0).
# --------------------------------------------------------------------------------------------------------


def _gg_as_gr(center_rc, angle, length, width):
    xo, yo = np.cos(angle), np.sin(angle)
    y1 = center_rc[0] + length / 2 * yo
    x1 = center_rc[1] - length / 2 * xo
    y2 = center_rc[0] - length / 2 * yo
    x2 = center_rc[1] + length / 2 * xo
    return np.array(
        [
            [y1 - width / 2 * xo, x1 - width / 2 * yo],
            [y2 - width / 2 * xo, x2 - width / 2 * yo],
            [y2 + width / 2 * xo, x2 + width / 2 * yo],
            [y1 + width / 2 * xo, x1 + width / 2 * yo],
        ],
        dtype=float,
    )


def _gg_angle(points):
    dx = points[1, 1] - points[0, 1]
    dy = points[1, 0] - points[0, 0]
    return (np.arctan2(-dy, dx) + np.pi / 2) % np.pi - np.pi / 2


def _gg_iou(pred_points, gt_points, angle_threshold=np.pi / 6):
    polygon = pytest.importorskip("skimage.draw").polygon
    if abs((_gg_angle(pred_points) - _gg_angle(gt_points) + np.pi / 2) % np.pi - np.pi / 2) > angle_threshold:
        return 0
    rr1, cc1 = polygon(pred_points[:, 0], pred_points[:, 1])
    rr2, cc2 = polygon(gt_points[:, 0], gt_points[:, 1])
    try:
        r_max = max(rr1.max(), rr2.max()) + 1
        c_max = max(cc1.max(), cc2.max()) + 1
    except ValueError:
        return 0
    canvas = np.zeros((r_max, c_max))
    canvas[rr1, cc1] += 1
    canvas[rr2, cc2] += 1
    union = np.sum(canvas > 0)
    if union == 0:
        return 0
    return np.sum(canvas == 2) / union


def _gg_rect_from_row(row):
    """§6 "Mapping a GraspNet rect row to a GG-CNN rectangle"."""
    cx, cy, ox, oy, h = (float(v) for v in row[:5])
    theta = (np.arctan2(-(oy - cy), ox - cx) + np.pi / 2) % np.pi - np.pi / 2
    length = 2 * np.sqrt((ox - cx) ** 2 + (oy - cy) ** 2)
    return _gg_as_gr((cy, cx), theta, length, h)


# --------------------------------------------------------------------------------------------------------
# Test vectors (reference notes §6): GT centre (100, 120), theta = pi/6, L = 60, W = 20
# --------------------------------------------------------------------------------------------------------

GT_VEC = (100.0, 120.0, np.pi / 6, 60.0, 20.0)  # (row, col, theta, length, width)
VECTORS = [
    ("identical", (100, 120, np.pi / 6, 60, 20), 1.0),
    ("shifted 10 columns", (100, 130, np.pi / 6, 60, 20), 0.472069),
    ("+29 deg", (100, 120, np.pi / 6 + np.deg2rad(29), 60, 20), 0.484230),
    ("+31 deg", (100, 120, np.pi / 6 + np.deg2rad(31), 60, 20), 0.0),
    ("+180 deg", (100, 120, np.pi / 6 + np.pi, 60, 20), 0.998335),
    ("L=30, W=15", (100, 120, np.pi / 6, 30, 15), 0.376147),
    ("L=120, W=60", (100, 120, np.pi / 6, 120, 60), 0.166505),
]


def _gt_row():
    r, c, t, length, width = GT_VEC
    return M.pred_rect(c, r, t, length, width, score=1.0, object_id=3.0)


@pytest.mark.parametrize("name,pred,expected", VECTORS, ids=[v[0] for v in VECTORS])
def test_iou_reference_vectors(name, pred, expected):
    r, c, t, length, width = pred
    # Corner level: the library's as_gr corners against the GT's.
    iou = M.corners_iou(M.grasp_corners([pred])[0], M.grasp_corners([GT_VEC]))[0]
    assert round(float(iou), 6) == expected
    # The predicted grasp (x, y, theta, opening, jaw) against the GT as a GraspNet rect row.
    assert round(float(M.predicted_grasp_iou((c, r, t, length, width), _gt_row()[None])[0]), 6) == expected


def test_iou_reference_vectors_match_independent_ggcnn():
    gt = _gg_as_gr(GT_VEC[:2], *GT_VEC[2:])
    for _, (r, c, t, length, width), expected in VECTORS:
        assert round(float(_gg_iou(_gg_as_gr((r, c), t, length, width), gt)), 6) == expected


def test_iou_rect_rows_reference_vectors_up_to_boundary_pixels():
    # Through rect rows the corners move by a few ulps (the (ox, oy) round trip), which can flip a grid point
    # lying exactly on an edge: the value stays within one pixel of the reference, and equals the
    # independent GG-CNN on the same rows exactly (see the random test below).
    gt = _gt_row()
    rect_path = {"L=120, W=60": 0.166528}  # 1199 / 7200 instead of 1199 / 7201: one on-edge pixel
    ious = []
    for name, (r, c, t, length, width), expected in VECTORS:
        ious.append(float(M.grasp_iou(M.pred_rect(c, r, t, length, width), gt[None])[0]))
        assert round(ious[-1], 6) == rect_path.get(name, expected)
    for iou, (_, (r, c, t, length, width), _) in zip(ious, VECTORS):
        assert iou == _gg_iou(_gg_rect_from_row(M.pred_rect(c, r, t, length, width)), _gg_rect_from_row(gt))


def test_full_rectangle_pixel_count():
    # Reference notes §6: the L = 60, W = 20 rectangle has 1199 pixels (full rectangle, not the centre third).
    _, rr, _ = M.rasterize_polygons(M.grasp_corners([GT_VEC])[..., ::-1], None)
    assert rr.size == 1199


# --------------------------------------------------------------------------------------------------------
# Agreement with the independent GG-CNN on random rectangles
# --------------------------------------------------------------------------------------------------------


def _random_rows(rng, n):
    cx, cy = rng.uniform(-30, 320, n), rng.uniform(-30, 260, n)
    theta = rng.uniform(-np.pi, np.pi, n)
    half = rng.uniform(2, 80, n)
    h = rng.uniform(2, 50, n)
    # A third on integer centres with angles in 15 deg steps: grid points exactly on edges, where the float
    # order of the corner formulas decides single pixels.
    k = n // 3
    cx[:k], cy[:k] = np.round(cx[:k]), np.round(cy[:k])
    theta[:k] = np.deg2rad(15 * rng.integers(-12, 12, k))
    half[:k], h[:k] = np.round(half[:k]), np.round(h[:k])
    rows = np.stack([cx, cy, cx + half * np.cos(theta), cy - half * np.sin(theta), h, np.full(n, 0.5), np.zeros(n)], 1)
    return rows


def _perturb(rng, rows):
    n = len(rows)
    theta = rect_angle(rows) + np.deg2rad(rng.uniform(-45, 45, n))
    half = rect_opening_px(rows) / 2 * rng.uniform(0.5, 1.5, n)
    cx = rows[:, 0] + rng.normal(0, 8, n)
    cy = rows[:, 1] + rng.normal(0, 8, n)
    k = n // 3
    cx[:k], cy[:k] = np.round(cx[:k]), np.round(cy[:k])
    return np.stack([cx, cy, cx + half * np.cos(theta), cy - half * np.sin(theta), rows[:, 4] * rng.uniform(0.5, 1.5, n)], 1)


def test_iou_agrees_with_ggcnn_on_random_pairs():
    rng = np.random.default_rng(0)
    gts = _random_rows(rng, 360)
    preds = _perturb(rng, gts)
    ours = np.array([M.grasp_iou(p, g[None])[0] for p, g in zip(preds, gts)])
    ref = np.array([_gg_iou(_gg_rect_from_row(p), _gg_rect_from_row(g)) for p, g in zip(preds, gts)])
    np.testing.assert_array_equal(ours, ref)
    # The pairs must exercise every branch: angle rejections, zero overlap, partial and full overlap.
    assert (ref == 0).sum() > 30 and (ref > 0.25).sum() > 100 and ((ref > 0) & (ref <= 0.25)).sum() > 20


def test_iou_vectorised_over_gts_agrees_with_ggcnn():
    rng = np.random.default_rng(1)
    gts = _random_rows(rng, 150)
    gts[:, :4] = gts[:, :4] * 0.3 + 40  # crowd them so that many overlap the prediction
    pred = np.array([85.0, 82.0, 115.0, 70.0, 18.0])
    ours = M.grasp_iou(pred, gts)
    ref = np.array([_gg_iou(_gg_rect_from_row(pred), _gg_rect_from_row(g)) for g in gts])
    np.testing.assert_array_equal(ours, ref)
    assert (ref > 0).sum() > 10


def test_iou_edge_cases():
    gt = _gt_row()
    assert M.grasp_iou(gt, np.zeros((0, 7))).shape == (0,)
    # Entirely at negative coordinates: no pixels (skimage drops them), IoU 0 both ways.
    off = gt.copy()
    off[:4] -= 500
    assert M.grasp_iou(off, gt[None])[0] == 0.0 and M.grasp_iou(gt, off[None])[0] == 0.0
    # Symmetric, extra columns ignored.
    other = M.pred_rect(125, 103, 0.6, 50, 25)
    assert M.grasp_iou(gt, other[None])[0] == M.grasp_iou(other[:5], gt[None, :5])[0]
    # The angle test is "difference > threshold -> 0": a difference equal to the threshold still passes.
    pred_rc = M.grasp_corners([(100, 120, np.pi / 6 + np.deg2rad(10), 60, 20)])[0]
    gt_rc = M.grasp_corners([GT_VEC])
    d = float(M.angle_difference(M.corners_angle(pred_rc[None]), M.corners_angle(gt_rc))[0])
    assert M.corners_iou(pred_rc, gt_rc, angle_threshold=d)[0] > 0.5
    assert M.corners_iou(pred_rc, gt_rc, angle_threshold=np.nextafter(d, 0))[0] == 0.0
    # Degenerate GT rectangles (zero jaw, zero opening) go through the pixel rasteriser: same as GG-CNN
    # (skimage's rule keeps only their vertex pixels).
    for row in ([120, 100, 150, 100, 0.0], [120, 100, 120, 100, 9.0], [120, 100, 150, 100, 1e-9]):
        row = np.array(row)
        pred = M.pred_rect(120, 100, 0.0, 40, 10)
        assert M.grasp_iou(pred, row[None])[0] == _gg_iou(_gg_rect_from_row(pred), _gg_rect_from_row(row))


# --------------------------------------------------------------------------------------------------------
# pred_rect, jaw size
# --------------------------------------------------------------------------------------------------------


def test_pred_rect_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(50):
        x, y, t, w = rng.uniform(0, 600), rng.uniform(0, 400), rng.uniform(-3, 3), rng.uniform(1, 150)
        row = M.pred_rect(x, y, t, w, 12.5)
        assert row.shape == (7,) and row[4] == 12.5 and row[6] == -1
        assert rect_angle(row[None])[0] == pytest.approx(float(wrap_angle(t)), abs=1e-9)
        assert rect_opening_px(row[None])[0] == pytest.approx(w, rel=1e-12)
        g = M.rect_to_grasp(row[None])[0]
        np.testing.assert_allclose(g[[1, 0, 3, 4]], [x, y, w, 12.5], rtol=1e-12)
    # Convention: theta = 0 opens towards +x, theta = +pi/2 towards -y (up in the image).
    np.testing.assert_allclose(M.pred_rect(10, 20, 0.0, 8, 3)[:4], [10, 20, 14, 20])
    np.testing.assert_allclose(M.pred_rect(10, 20, np.pi / 2, 8, 3)[:4], [10, 20, 10, 16], atol=1e-12)


def test_jaw_px_at_depth():
    # Kinect fx ~ 631.5 px: a 2 cm finger at 0.5 m is 25.26 px (graspnetAPI's test vector gives 26.30 at
    # 0.48 m, the key points' depth 2 cm in front of t = 0.5 m).
    assert jaw_px_at_depth(0.5, 631.5) == pytest.approx(25.26)
    assert jaw_px_at_depth(0.48, 631.2) == pytest.approx(26.30, abs=1e-2)
    np.testing.assert_allclose(jaw_px_at_depth(np.array([0.25, 1.0]), 600.0), [48.0, 12.0])
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="depth"):
            jaw_px_at_depth(bad, 600.0)


# --------------------------------------------------------------------------------------------------------
# Episode outcomes on hand-built frames
# --------------------------------------------------------------------------------------------------------


def _frame():
    """Two objects: target id 5 at (100, 100) horizontal, distractor id 9 at (300, 100) vertical."""
    rows = [
        M.pred_rect(100, 100, 0.0, 60, 20, score=1.0, object_id=5),
        M.pred_rect(104, 100, 0.05, 56, 20, score=1.0, object_id=5),
        M.pred_rect(300, 100, np.pi / 2, 60, 20, score=1.0, object_id=9),
    ]
    return np.stack(rows)


def test_outcomes_perfect_prediction():
    out = M.grasp_outcomes(M.pred_rect(100, 100, 0.0, 60, 20), _frame(), target_id=5)
    assert out["sem"] and out["sem_gr"] and out["agn_gr"]
    assert out["max_iou_target"] == 1.0 and out["max_iou_any"] == 1.0


def test_outcomes_wrong_object():
    out = M.grasp_outcomes(M.pred_rect(300, 100, np.pi / 2, 60, 20), _frame(), target_id=5)
    assert not out["sem"] and not out["sem_gr"] and out["agn_gr"]
    assert out["max_iou_target"] == 0.0 and out["max_iou_any"] == 1.0


def test_outcomes_forty_degree_error():
    out = M.grasp_outcomes(M.pred_rect(100, 100, np.deg2rad(40), 60, 20), _frame(), target_id=5)
    # The second target rect is at 2.9 deg, so 40 deg is > 30 deg from both: IoU 0 everywhere.
    assert not out["sem"] and not out["sem_gr"] and not out["agn_gr"]


def test_a_loc_drops_the_angle_test_a_sem_keeps_it():
    """Right place, wrong angle: the prediction is the first target rect turned by 60 deg about its centre.

    Hand count: both rects are 60 x 20 about (100, 100); turned by 60 deg they still share the centre pixel,
    so IoU without the angle test is > 0 (A_Loc hit), while 60 deg > 30 deg from both target rects (at 0 and
    2.9 deg) makes every IoU with the test 0 (A_Sem miss, A_SemGR miss). The distractor at (300, 100) is far.
    """
    pred = M.pred_rect(100, 100, np.deg2rad(60), 60, 20)
    out = M.grasp_outcomes(pred, _frame(), target_id=5)
    assert out["loc"] and not out["sem"] and not out["sem_gr"] and not out["agn_gr"] and out["scorable"]
    assert M.grasp_iou(pred, _frame()[:1], M.NO_ANGLE_TEST)[0] > 0 and out["max_iou_target"] == 0.0
    same = M.grasp_outcomes(None, _frame(), 5, pred_grasp=(100, 100, np.deg2rad(60), 60, 20))
    assert same["loc"] and not same["sem"]
    # right angle, right place: both readings hit; right angle on the distractor: neither (wrong object)
    assert M.grasp_outcomes(M.pred_rect(100, 100, 0.0, 60, 20), _frame(), 5)["loc"]
    assert not M.grasp_outcomes(M.pred_rect(300, 100, np.pi / 2, 60, 20), _frame(), 5)["loc"]


def test_an_episode_without_a_target_rect_is_unscorable():
    """Target 7 has no rect in the frame: scorable False, and it fails every semantic metric whatever the
    prediction (here a perfect grasp of object 5, which still scores A_AgnGR)."""
    out = M.grasp_outcomes(M.pred_rect(100, 100, 0.0, 60, 20), _frame(), target_id=7)
    assert not out["scorable"] and not (out["sem"] or out["loc"] or out["sem_gr"]) and out["agn_gr"]
    assert M.grasp_outcomes(None, _frame(), 5)["scorable"] and not M.grasp_outcomes(None, np.zeros((0, 7)), 5)["scorable"]


def test_unscorable_fail_or_exclude_denominators():
    """5 episodes: 2 hits, 1 scorable miss, 2 unscorable (one of them an A_AgnGR hit).

    'fail': A_Sem = A_Loc = A_SemGR = 2 / 5, A_AgnGR = 3 / 5. 'exclude': the semantic metrics 2 / 3, A_AgnGR
    still 3 / 5. Both count 2 unscorable of 5 episodes."""
    hit = {"sem": True, "loc": True, "sem_gr": True, "agn_gr": True, "scorable": True}
    miss = {"sem": False, "loc": False, "sem_gr": False, "agn_gr": False, "scorable": True}
    gone = {"sem": False, "loc": False, "sem_gr": False, "agn_gr": False, "scorable": False}
    outcomes = [hit, miss, {**gone, "agn_gr": True}, hit, gone]
    for rule, sem_n in (("fail", 5), ("exclude", 3)):
        table = M.AccuracyTable(unscorable=rule)
        table.add_many("fsgnet", "test_novel", outcomes)
        cell = table.results()["fsgnet"]["test_novel"]
        for metric in ("A_Sem", "A_Loc", "A_SemGR"):
            assert (cell[metric]["correct"], cell[metric]["n"]) == (2, sem_n)
        assert (cell["A_AgnGR"]["correct"], cell["A_AgnGR"]["n"]) == (3, 5)
        assert (cell["episodes"], cell["unscorable"], cell["unscorable_rule"]) == (5, 2, rule)
    with pytest.raises(ValueError, match="unscorable must be one of"):
        M.AccuracyTable(unscorable="drop")


def test_outcomes_located_but_poor_grasp():
    # On the target, right angle, but a tiny rectangle: 0 < IoU <= 0.25 -> A_Sem only.
    out = M.grasp_outcomes(M.pred_rect(100, 100, 0.0, 12, 6), _frame(), target_id=5)
    assert 0 < out["max_iou_target"] <= 0.25
    assert out["sem"] and not out["sem_gr"] and not out["agn_gr"]


def test_outcomes_threshold_is_strict_and_no_prediction_fails():
    frame = _frame()
    pred = M.pred_rect(100, 100, 0.0, 30, 20)
    iou = M.grasp_outcomes(pred, frame, 5)["max_iou_target"]
    assert M.grasp_outcomes(pred, frame, 5, iou_threshold=iou)["sem_gr"] is False
    none = M.grasp_outcomes(None, frame, 5)
    assert not (none["sem"] or none["sem_gr"] or none["agn_gr"])
    empty = M.grasp_outcomes(pred, np.zeros((0, 7)), 5)
    assert not (empty["sem"] or empty["agn_gr"])
    with pytest.raises(ValueError, match="7"):
        M.grasp_outcomes(pred, frame[:, :5], 5)


def test_outcomes_pred_grasp_path():
    out = M.grasp_outcomes(None, _frame(), 9, pred_grasp=(300, 100, np.pi / 2, 60, 20))
    assert out["sem_gr"] and out["max_iou_target"] == 1.0


# --------------------------------------------------------------------------------------------------------
# Accuracies and Wilson intervals
# --------------------------------------------------------------------------------------------------------


def test_wilson_interval_values():
    lo, hi = M.wilson_interval(50, 100)
    assert (round(lo, 4), round(hi, 4)) == (0.4038, 0.5962)
    assert M.wilson_interval(0, 10)[0] == 0.0 and M.wilson_interval(10, 10)[1] == 1.0
    stats = pytest.importorskip("scipy.stats")
    for k, n in [(0, 10), (3, 7), (41, 97), (999, 1000)]:
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert M.wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert all(math.isnan(v) for v in M.wilson_interval(0, 0))


def test_accuracy_table_counts():
    table = M.AccuracyTable()
    outcomes = [
        {"sem": True, "loc": True, "sem_gr": True, "agn_gr": True, "scorable": True},
        {"sem": True, "loc": True, "sem_gr": False, "agn_gr": True, "scorable": True},
        {"sem": False, "loc": True, "sem_gr": False, "agn_gr": True, "scorable": True},
        {"sem": False, "loc": False, "sem_gr": False, "agn_gr": False, "scorable": True},
    ]
    table.add_many("fsgnet", "test_novel", outcomes)
    table.add("fsgnet", "test_similar", outcomes[0])
    res = table.results()
    cell = res["fsgnet"]["test_novel"]
    assert (cell["A_Sem"]["correct"], cell["A_SemGR"]["correct"], cell["A_AgnGR"]["correct"]) == (2, 1, 3)
    assert cell["A_Loc"]["correct"] == 3 and cell["unscorable"] == 0
    assert cell["A_Sem"]["n"] == 4 and cell["A_AgnGR"]["accuracy"] == 0.75
    assert cell["A_SemGR"]["ci_low"] == pytest.approx(M.wilson_interval(1, 4)[0])
    assert res["fsgnet"]["test_similar"]["A_Sem"]["n"] == 1
    assert math.isnan(table.cell("ggcnn_fss", "test_novel", "A_Sem")["accuracy"])


# --------------------------------------------------------------------------------------------------------
# Few-shot segmentation IoU
# --------------------------------------------------------------------------------------------------------


def test_segmentation_iou_accumulates_over_episodes():
    seg = M.SegmentationIoU()
    # Class 3, episode 1: GT fg 4 px, pred fg 2 px inside it -> inter 2, union 4.
    gt1 = np.zeros((4, 4), np.uint8)
    gt1[0, :4] = 1
    pred1 = np.zeros((4, 4), np.uint8)
    pred1[0, :2] = 1
    seg.add(pred1, gt1, 3)
    # Class 3, episode 2: GT fg 1 px, pred fg 3 px including it -> inter 1, union 3; one ignored pixel
    # (predicted fg there) counts for nothing.
    gt2 = np.zeros((4, 4), np.uint8)
    gt2[2, 2] = 1
    gt2[3, 3] = 255
    pred2 = np.zeros((4, 4), np.uint8)
    pred2[2, 1:4] = 1
    pred2[3, 3] = 1
    seg.add(pred2, gt2, 3)
    # Class 7: perfect.
    gt3 = np.zeros((4, 4), np.uint8)
    gt3[1:3, 1:3] = 1
    seg.add(gt3.copy(), gt3, 7)
    iou = seg.class_iou()
    assert iou[3] == pytest.approx(3 / 7)  # (2 + 1) / (4 + 3), not mean(2/4, 1/3)
    assert iou[7] == 1.0
    assert seg.mean_iou() == pytest.approx((3 / 7 + 1) / 2)
    assert seg.mean_iou([7]) == 1.0
    # Background: ep1 inter 12 union 14; ep2 (15 valid px: GT bg 14, pred bg 12) inter 12 union 14;
    # ep3 inter 12 union 12.
    bg = (12 + 12 + 12) / (14 + 14 + 12)
    assert seg.fb_iou() == pytest.approx((bg + (2 + 1 + 4) / (4 + 3 + 4)) / 2)
    assert seg.n_episodes == 3
    with pytest.raises(ValueError, match="class"):
        seg.mean_iou([3, 11])
    with pytest.raises(ValueError, match="shape"):
        seg.add(np.zeros((2, 2)), np.zeros((3, 3)), 3)
    with pytest.raises(ValueError, match="GT values"):
        seg.add(np.zeros((2, 2)), np.full((2, 2), 4), 3)


def test_iou_chunking_and_bad_values():
    rng = np.random.default_rng(7)
    gts = _random_rows(rng, 120)
    gts[:, :4] = gts[:, :4] * 0.4 + 60
    gts[5] = M.pred_rect(100, 90, 0.2, 900, 40)  # one huge rect among small ones
    pred = np.array([100.0, 90.0, 130.0, 80.0, 20.0])
    full = M.grasp_iou(pred, gts)
    small = M.corners_iou(M.grasp_corners(M.rect_to_grasp(pred[None]))[0], M.grasp_corners(M.rect_to_grasp(gts)),
                          max_cells=500)
    np.testing.assert_array_equal(full, small)
    assert full[5] == _gg_iou(_gg_rect_from_row(pred), _gg_rect_from_row(gts[5])) > 0
    # Non-finite rows score 0 instead of raising.
    bad = gts[:3].copy()
    bad[0, 0] = np.nan
    bad[1, 4] = np.inf
    assert M.grasp_iou(pred, bad)[0] == 0.0
    assert np.all(M.grasp_iou(np.array([np.nan, 0, 1, 1, 1.0]), gts) == 0.0)
