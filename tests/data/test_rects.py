import numpy as np
import pytest

from fsg_jax.data.rect_spans import paint_winner
from fsg_jax.data.rects import polygon_pixels, rasterize_polygons, rect_angle, rect_corners, rect_opening_px


def test_axis_aligned_square_includes_its_edges():
    # corners on integer grid points: the inclusive rule takes the whole closed square, 3 x 4 pixels
    rr, cc = polygon_pixels([1, 1, 3, 3], [2, 5, 5, 2])
    assert sorted(zip(rr.tolist(), cc.tolist())) == [(r, c) for r in (1, 2, 3) for c in (2, 3, 4, 5)]


def test_diamond_hand_computed():
    # |x - 5| + |y - 5| <= 2 has 13 grid points
    rr, cc = polygon_pixels([3, 5, 7, 5], [5, 7, 5, 3])
    got = set(zip(rr.tolist(), cc.tolist()))
    want = {(r, c) for r in range(10) for c in range(10) if abs(r - 5) + abs(c - 5) <= 2}
    assert got == want


def test_clipping_and_negative_coordinates():
    rr, cc = polygon_pixels([-3, -3, 2, 2], [-3, 4, 4, -3], shape=(10, 3))
    assert set(zip(rr.tolist(), cc.tolist())) == {(r, c) for r in range(3) for c in range(3)}
    rr, cc = polygon_pixels([-3, -3, 2, 2], [-3, 4, 4, -3])  # unclipped: negatives still dropped
    assert set(zip(rr.tolist(), cc.tolist())) == {(r, c) for r in range(3) for c in range(5)}


def test_matches_skimage_on_random_rects():
    skd = pytest.importorskip("skimage.draw")
    rng = np.random.default_rng(1)
    for t in range(400):
        if t % 4 == 0:
            pts = rng.integers(-4, 30, size=(4, 2)).astype(float) / rng.choice([1, 2])
        else:
            c = rng.uniform(-5, 40, 2)
            L, h, th = rng.uniform(0, 25), rng.uniform(0, 15), rng.choice([0, np.pi / 2, np.pi / 4, rng.uniform(-3, 3)])
            pts = rect_corners(np.array([[c[0], c[1], c[0] + L * np.cos(th), c[1] - L * np.sin(th), h]]))[0]
        shape = (32, 35) if t % 2 else None
        want = set(zip(*[a.tolist() for a in skd.polygon(pts[:, 1], pts[:, 0], shape)]))
        got = set(zip(*[a.tolist() for a in polygon_pixels(pts[:, 1], pts[:, 0], shape)]))
        assert got == want, pts


def test_batched_equals_one_by_one_and_chunking():
    rng = np.random.default_rng(2)
    rects = np.column_stack([rng.uniform(0, 60, (50, 4)), rng.uniform(1, 12, 50)])
    corners = rect_corners(rects)
    p, r, c = rasterize_polygons(corners, (64, 64))
    p2, r2, c2 = rasterize_polygons(corners, (64, 64), max_points=300)  # forces many chunks
    assert np.array_equal(p, p2) and np.array_equal(r, r2) and np.array_equal(c, c2)
    for i in range(50):
        rr, cc = polygon_pixels(corners[i, :, 1], corners[i, :, 0], (64, 64))
        assert np.array_equal(r[p == i], rr) and np.array_equal(c[p == i], cc)


def test_paint_winner_later_overwrites():
    corners = np.array([[[0, 0], [4, 0], [4, 4], [0, 4]], [[2, 2], [6, 2], [6, 6], [2, 6]]], float)
    win = paint_winner(corners, (8, 8))
    assert win[0, 0] == 0 and win[3, 3] == 1 and win[6, 6] == 1 and win[7, 7] == -1 and win[1, 4] == 0


def test_angle_and_opening_convention():
    # open point to the right: 0; up in the image (smaller row): +45 deg is counter-clockwise as seen
    rects = np.array([[10, 10, 20, 10, 5], [10, 10, 15, 5, 5], [10, 10, 10, 0, 5], [10, 10, 0, 10, 5]], float)
    np.testing.assert_allclose(rect_angle(rects), [0, np.pi / 4, -np.pi / 2, 0])
    np.testing.assert_allclose(rect_opening_px(rects), [20, 2 * np.hypot(5, 5), 20, 20])
