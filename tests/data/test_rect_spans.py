"""Pins fsg_jax/data/rect_spans.py: row spans give exactly the pixels of rasterize_polygons (= skimage)."""

import numpy as np

from fsg_jax.data.rects import rasterize_polygons
from fsg_jax.eval import metrics as M
from fsg_jax.data.rect_spans import is_degenerate, mask_overlap, pixel_counts, row_spans


def _boundary_heavy_rows(rng, n):
    """Random rect rows; most on integer / half-integer grids with 15 deg angles (edges through grid points)."""
    cx, cy = rng.uniform(-40, 300, n), rng.uniform(-40, 200, n)
    theta = np.where(rng.random(n) < 0.7, np.deg2rad(15 * rng.integers(-12, 12, n)), rng.uniform(-np.pi, np.pi, n))
    half, h = rng.uniform(1, 70, n), rng.uniform(1, 40, n)
    grid = rng.random(n) < 0.7
    step = np.where(rng.random(n) < 0.5, 1.0, 0.5)
    for a in (cx, cy, half, h):
        a[grid] = np.round(a[grid] / step[grid]) * step[grid]
    return np.stack([cx, cy, cx + half * np.cos(theta), cy - half * np.sin(theta), h], 1)


def _pixel_keys(rows, cols, polys):
    return np.sort(polys * 10**8 + rows * 10**4 + cols)


def test_row_spans_equal_rasteriser():
    rng = np.random.default_rng(3)
    corners = M.grasp_corners(M.rect_to_grasp(_boundary_heavy_rows(rng, 600)))[..., ::-1]
    assert not is_degenerate(corners).any()
    row0, lo, hi, (ep, er, ec) = row_spans(corners)
    # Expand the spans into pixels and compare the full sets.
    n, n_rows = lo.shape
    lengths = np.maximum(hi - lo + 1, 0).ravel()
    poly = np.repeat(np.repeat(np.arange(n), n_rows), lengths)
    rows = np.repeat((row0[:, None] + np.arange(n_rows)[None, :]).ravel(), lengths)
    starts = np.repeat(lo.ravel(), lengths)
    offs = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    cols = starts + offs
    p, r, c = rasterize_polygons(corners, None)
    ours = _pixel_keys(np.concatenate([rows, er]), np.concatenate([cols, ec]), np.concatenate([poly, ep]))
    np.testing.assert_array_equal(ours, _pixel_keys(r, c, p))
    np.testing.assert_array_equal(pixel_counts(lo, hi, ep), np.bincount(p, minlength=n))
    assert ep.size > 0  # the vertex-row path was exercised


def test_mask_overlap_counts():
    rng = np.random.default_rng(4)
    corners = M.grasp_corners(M.rect_to_grasp(_boundary_heavy_rows(rng, 300)))[..., ::-1]
    mask = rng.random((120, 150)) < 0.5
    r0, c0 = 30, 20
    p, r, c = rasterize_polygons(corners, None)
    inside = (r >= r0) & (r < r0 + 120) & (c >= c0) & (c < c0 + 150)
    hit = np.zeros(p.shape, bool)
    hit[inside] = mask[r[inside] - r0, c[inside] - c0]
    expected = np.bincount(p, weights=hit, minlength=len(corners))
    np.testing.assert_array_equal(mask_overlap(mask, r0, c0, *row_spans(corners)), expected)


def test_degenerate_detection():
    rows = np.array([[10, 10, 20, 10, 0.0], [10, 10, 10, 10, 5.0], [10, 10, 20, 12, 4.0]])
    corners = M.grasp_corners(M.rect_to_grasp(rows))[..., ::-1]
    np.testing.assert_array_equal(is_degenerate(corners), [True, True, False])


def test_quad_pixels_equals_rasterize_polygons_with_clipping():
    from fsg_jax.data.rect_spans import quad_pixels
    from fsg_jax.data.rects import rasterize_polygons, rect_corners

    rng = np.random.default_rng(7)
    rects = np.column_stack([rng.uniform(-10, 70, (300, 2)), rng.uniform(-10, 70, (300, 2)), rng.uniform(0, 15, 300)])
    rects[::7, 2:4] = np.round(rects[::7, 2:4])  # integer corners: on-edge grid points
    rects[::5, 3] = rects[::5, 1]  # axis-aligned
    corners = rect_corners(rects, 1 / 6, 1 / 2)
    corners[::11] = np.round(corners[::11])
    for shape in ((48, 64), None):
        want = rasterize_polygons(corners, shape)
        got = quad_pixels(corners, shape, max_cells=500)  # many chunks
        for a, b in zip(got, want):
            assert np.array_equal(a, b)
