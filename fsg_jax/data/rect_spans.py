"""Pixel sets of convex quadrilaterals as one column interval per row — fast and pixel-exact.

Rasterising every GT rectangle of a GraspNet frame pixel by pixel (``rasterize_polygons``) costs one
point-in-polygon test per pixel of each rectangle's box: seconds per episode when a prediction lands among
a few thousand rects. For a convex polygon the covered pixels of a row form one interval, whose ends follow
from the edges' intercepts in O(1) per row. Only grid points lying (within ``_TOL``) on an edge or at a
vertex's height are ambiguous under float arithmetic; for exactly those points we run the very test that
``rasterize_polygons`` runs (``fsg_jax.data.rects._inside``), so the pixel sets are identical to
``skimage.draw.polygon``'s (tested against ``rasterize_polygons`` on boundary-heavy random rectangles).

Degenerate quads (an edge shorter than 1e-6 px) are not handled here; callers route them to
``rasterize_polygons``.
"""

from __future__ import annotations

import numpy as np

from fsg_jax.data.rects import _inside, rasterize_polygons

_TOL = 1e-7  # far above the float error of the crossing test (~1e-12 px at image scales), far below 1 px


def row_spans(corners_xy: np.ndarray):
    """Column interval of every pixel row of convex quads (N, 4, 2) given as (x, y).

    Returns ``(row0, lo, hi, (extra_poly, extra_row, extra_col))``: ``row0`` (N,) the first candidate row of
    each polygon (>= 0); ``lo, hi`` (N, R) int64 the inclusive column range of row ``row0 + j`` (empty when
    ``hi < lo``); and, for rows at a vertex's height, whose spans are left empty, the covered pixels one by
    one. Pixels with a negative row or column are dropped, as ``skimage.draw.polygon`` without a shape does.
    """
    corners_xy = np.asarray(corners_xy, np.float64)
    xp, yp = corners_xy[..., 0], corners_xy[..., 1]
    n = xp.shape[0]
    row0 = np.maximum(0.0, yp.min(axis=1)).astype(np.int64)
    row1 = np.ceil(yp.max(axis=1)).astype(np.int64)
    col_min = np.maximum(0.0, xp.min(axis=1)).astype(np.int64)
    col_max = np.ceil(xp.max(axis=1)).astype(np.int64)
    n_rows = int(max(1, (row1 - row0 + 1).max(initial=1)))
    r = (row0[:, None] + np.arange(n_rows)[None, :]).astype(np.float64)  # (N, R)
    valid_row = r <= row1[:, None]

    # Intercepts of the row with the four edges (inclusive of the edge's end heights, with tolerance).
    xl = np.full(r.shape, np.inf)
    xr = np.full(r.shape, -np.inf)
    near_vertex = np.zeros(r.shape, bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        for k in range(4):
            x0, y0 = xp[:, k - 1, None], yp[:, k - 1, None]
            x1, y1 = xp[:, k, None], yp[:, k, None]
            lo_y, hi_y = np.minimum(y0, y1), np.maximum(y0, y1)
            crosses = (r >= lo_y - _TOL) & (r <= hi_y + _TOL)
            t = np.clip((r - y0) / (y1 - y0), 0.0, 1.0)
            x = np.where(y1 != y0, x0 + t * (x1 - x0), np.minimum(x0, x1))
            x_hi = np.where(y1 != y0, x, np.maximum(x0, x1))
            xl = np.where(crosses, np.minimum(xl, x), xl)
            xr = np.where(crosses, np.maximum(xr, x_hi), xr)
            near_vertex |= np.abs(r - y0) < _TOL
    has = valid_row & np.isfinite(xl) & np.isfinite(xr)
    xl = np.where(has, xl, 0.0)
    xr = np.where(has, xr, -1.0)

    lo = np.ceil(xl).astype(np.int64)
    hi = np.floor(xr).astype(np.int64)
    poly = np.broadcast_to(np.arange(n)[:, None], r.shape)

    # Ambiguous interval ends: the nearest integer is within _TOL of the intercept -> ask the exact test.
    ambiguous_rows = has & near_vertex
    for end, sign in ((xl, -1), (xr, +1)):
        k_int = np.rint(end)
        amb = has & ~ambiguous_rows & (np.abs(end - k_int) < _TOL)
        if amb.any():
            ins = _inside(xp[poly[amb]], yp[poly[amb]], k_int[amb], r[amb])
            if sign < 0:
                lo[amb] = np.where(ins, k_int[amb], k_int[amb] + 1).astype(np.int64)
            else:
                hi[amb] = np.where(ins, k_int[amb], k_int[amb] - 1).astype(np.int64)

    # Rows at a vertex's height (this includes every row along a horizontal edge, where float noise can make
    # the covered set of a row non-contiguous): test every column of a widened interval exactly and return
    # those pixels one by one instead of as a span.
    extra = (np.zeros(0, np.int64),) * 3
    if ambiguous_rows.any():
        pi, ri = np.nonzero(ambiguous_rows)
        c_lo = np.floor(xl[pi, ri]).astype(np.int64) - 1
        c_hi = np.ceil(xr[pi, ri]).astype(np.int64) + 1
        width = int((c_hi - c_lo + 1).max())
        cols = c_lo[:, None] + np.arange(width)[None, :]
        rows_f = np.broadcast_to(r[pi, ri][:, None], cols.shape)
        ins = _inside(xp[pi], yp[pi], cols.astype(np.float64), rows_f) & (cols <= c_hi[:, None])
        ins &= (cols >= col_min[pi, None]) & (cols <= col_max[pi, None])
        k, j = np.nonzero(ins)
        extra = (pi[k], rows_f[k, j].astype(np.int64), cols[k, j])
        lo[pi, ri] = 0
        hi[pi, ri] = -1

    lo = np.maximum(lo, col_min[:, None])  # skimage's candidate box: negative columns are never drawn
    hi = np.minimum(hi, col_max[:, None])
    empty = ~has | (hi < lo)
    lo = np.where(empty, 0, lo)
    hi = np.where(empty, -1, hi)
    return row0, lo, hi, extra


def pixel_counts(lo: np.ndarray, hi: np.ndarray, extra_poly: np.ndarray) -> np.ndarray:
    """Pixels per polygon from ``row_spans``' output."""
    return np.maximum(hi - lo + 1, 0).sum(axis=1) + np.bincount(extra_poly, minlength=lo.shape[0])


def mask_overlap(mask: np.ndarray, r0: int, c0: int, row0, lo, hi, extra) -> np.ndarray:
    """Pixels of each polygon (``row_spans`` output) inside a boolean ``mask`` whose [0, 0] is pixel (r0, c0)."""
    h, w = mask.shape
    n, n_rows = lo.shape
    csum = np.zeros((h, w + 1), np.int64)
    np.cumsum(mask, axis=1, out=csum[:, 1:])
    rows = row0[:, None] + np.arange(n_rows)[None, :] - r0
    a = np.maximum(lo - c0, 0)
    b = np.minimum(hi - c0, w - 1)
    ok = (rows >= 0) & (rows < h) & (b >= a)
    rows_c = np.clip(rows, 0, h - 1)
    a_c, b_c = np.clip(a, 0, w), np.clip(b + 1, 0, w)
    inter = np.where(ok, csum[rows_c, b_c] - csum[rows_c, a_c], 0).sum(axis=1)
    ep, er, ec = extra
    er, ec = er - r0, ec - c0
    hit = (er >= 0) & (er < h) & (ec >= 0) & (ec < w)
    hit[hit] = mask[er[hit], ec[hit]]
    return inter + np.bincount(ep, weights=hit, minlength=n).astype(np.int64)


def is_degenerate(corners_xy: np.ndarray, min_edge: float = 1e-6) -> np.ndarray:
    """Quads with an edge shorter than ``min_edge`` px (zero opening or jaw): use the pixel rasteriser."""
    c = np.asarray(corners_xy, np.float64)
    edges = np.linalg.norm(c - np.roll(c, 1, axis=1), axis=2)
    return ~(edges.min(axis=1) >= min_edge)  # nan counts as degenerate too


def _span_chunks(corners_xy: np.ndarray, max_cells: int):
    """Yield (sel, row0, lo, hi, extra) for height-sorted chunks of non-degenerate quads."""
    good = np.nonzero(~is_degenerate(corners_xy))[0]
    if good.size == 0:
        return
    heights = np.ceil(corners_xy[good, :, 1].max(1)) - np.maximum(0, corners_xy[good, :, 1].min(1)) + 1
    order = good[np.argsort(heights, kind="stable")]
    hs = np.sort(heights)
    start = 0
    while start < order.size:  # consecutive quads whose padded span arrays hold <= max_cells cells
        stop = start + max(1, int(np.searchsorted((np.arange(start, order.size) - start + 1) * hs[start:], max_cells, side="right")))
        sel = order[start:stop]
        start = stop
        yield (sel, *row_spans(corners_xy[sel]))


def iter_quad_flat(corners_xy: np.ndarray, shape: tuple[int, int], max_cells: int = 1 << 20):
    """Chunks ``(poly_index, flat_pixel_index)`` (int64, flat = row * W + col) of the pixels of convex quads
    (N, 4, 2) inside `shape`. Together they are exactly the pixels of
    ``fsg_jax.data.rects.rasterize_polygons(corners, shape)`` (hence ``skimage.draw.polygon``), unordered.

    Spans are clipped to the image before they are expanded, and each chunk's span arrays hold about
    `max_cells` cells, which bounds the temporary memory. Degenerate quads go to ``rasterize_polygons``.
    """
    corners_xy = np.asarray(corners_xy, np.float64)
    h, w = int(shape[0]), int(shape[1])
    degenerate = is_degenerate(corners_xy) if corners_xy.shape[0] else np.zeros(0, bool)
    if degenerate.any():
        idx = np.nonzero(degenerate)[0]
        p, r, c = rasterize_polygons(corners_xy[idx], shape)
        yield idx[p], r * w + c
    for sel, row0, lo, hi, (ep, er, ec) in _span_chunks(corners_xy, max_cells):
        rows = row0[:, None] + np.arange(lo.shape[1])[None, :]
        counts = np.where(rows < h, np.maximum(np.minimum(hi, w - 1) - lo + 1, 0), 0)
        k, j = np.nonzero(counts)
        reps = counts[k, j]
        first = rows[k, j] * w + lo[k, j]
        starts = np.cumsum(reps) - reps
        flat = np.arange(int(reps.sum()), dtype=np.int64) + np.repeat(first - starts, reps)
        yield np.repeat(sel[k], reps), flat
        if ep.size:
            keep = (er < h) & (ec < w)
            yield sel[ep[keep]], er[keep] * w + ec[keep]


def iter_quad_pixels(corners_xy: np.ndarray, shape: tuple[int, int] | None, max_cells: int = 1 << 20):
    """Like `iter_quad_flat` but ``(poly_index, rows, cols)``; `shape` None means no clipping (negative
    coordinates are still dropped, as ``skimage.draw.polygon`` does)."""
    corners_xy = np.asarray(corners_xy, np.float64)
    if shape is None:
        top = int(np.ceil(np.nanmax(corners_xy[..., 1], initial=0))) + 1
        right = int(np.ceil(np.nanmax(corners_xy[..., 0], initial=0))) + 1
        shape = (max(top, 1), max(right, 1))
    for p, flat in iter_quad_flat(corners_xy, shape, max_cells):
        yield p, flat // shape[1], flat % shape[1]


def quad_pixels(corners_xy: np.ndarray, shape: tuple[int, int] | None, max_cells: int = 1 << 20):
    """All of `iter_quad_pixels` at once, sorted by (polygon, row, column) like ``rasterize_polygons``."""
    parts = list(iter_quad_pixels(corners_xy, shape, max_cells))
    if not parts:
        return (np.zeros(0, np.int64),) * 3
    p, r, c = (np.concatenate([part[i] for part in parts]).astype(np.int64) for i in range(3))
    srt = np.lexsort((c, r, p))
    return p[srt], r[srt], c[srt]


def paint_winner(corners_xy: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) int64 map of the index of the *last* polygon covering each pixel, -1 where none does.

    "Later overwrites earlier" is made explicit with a max-reduction, so it does not rely on numpy's
    unspecified order for repeated fancy-index assignment.
    """
    corners_xy = np.asarray(corners_xy, np.float64)
    winner = np.full(shape[0] * shape[1], -1, np.int64)
    if corners_xy.shape[1] == 4:  # quads: the fast row-span rasteriser (same pixels), chunk by chunk
        for p, flat in iter_quad_flat(corners_xy, shape):
            np.maximum.at(winner, flat, p)
    else:
        p, r, c = rasterize_polygons(corners_xy, shape)
        np.maximum.at(winner, r * shape[1] + c, p)
    return winner.reshape(shape)
