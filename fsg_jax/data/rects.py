"""Planar grasp rectangles: geometry and an exact polygon rasteriser (numpy, host side).

A rect row is GraspNet's ``[cx, cy, ox, oy, height_px, score, object_id, ...]`` in pixels, x = column,
y = row: ``c = (cx, cy)`` is the grasp centre, ``o = (ox, oy)`` the projected open point of one jaw, so the
full opening is ``2 |o - c|`` and ``height_px`` is the jaw size across the closing axis.

Angle convention (used everywhere in fsg_jax, the same as GG-CNN's): ``theta = atan2(-(oy - cy), ox - cx)``
wrapped into [-pi/2, pi/2). Rows grow downwards, so a positive angle is counter-clockwise *as seen in the
image*. A grasp and the same grasp turned by pi are one grasp, hence the pi-periodic wrap.

The rasteriser reproduces ``skimage.draw.polygon`` pixel for pixel (tested against it) without importing
scikit-image: a pixel (r, c) belongs to a polygon iff the grid point lies inside, on an edge or on a vertex,
by O'Rourke's crossing test with the same float64 arithmetic; the candidate box is
``[trunc(max(0, min)), ceil(max)]``, clipped to the image when a shape is given.
"""

from __future__ import annotations

import numpy as np

_VERTEX_EPS = 1e-12


def rect_angle(rects: np.ndarray) -> np.ndarray:
    """Grasp angle of each rect row, radians in [-pi/2, pi/2) (see the module docstring)."""
    rects = np.asarray(rects, np.float64)
    theta = np.arctan2(-(rects[:, 3] - rects[:, 1]), rects[:, 2] - rects[:, 0])
    return wrap_angle(theta)


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap angles into [-pi/2, pi/2) (grasps are pi-periodic)."""
    return (np.asarray(theta, np.float64) + np.pi / 2) % np.pi - np.pi / 2


def rect_opening_px(rects: np.ndarray) -> np.ndarray:
    """Full gripper opening in pixels: 2 |o - c|."""
    rects = np.asarray(rects, np.float64)
    return 2.0 * np.hypot(rects[:, 2] - rects[:, 0], rects[:, 3] - rects[:, 1])


def rect_corners(rects: np.ndarray, length_scale: float = 1.0, height_scale: float = 1.0) -> np.ndarray:
    """Corners (N, 4, 2) as (x, y) of each rect, optionally shrunk about its centre.

    With ``a = o - c`` and ``n = perp(a) / |a| * h / 2`` (``perp(a) = (-a_y, a_x)``) the corners are
    ``c + n + a, c + n - a, c - n - a, c - n + a`` (graspnetAPI's drawing order). ``length_scale`` scales
    the closing-axis extent, ``height_scale`` the jaw extent: the heatmaps' compact patch (opening/6 x
    jaw/2) is ``length_scale=1/3, height_scale=1/2``.
    """
    rects = np.asarray(rects, np.float64)
    c = rects[:, 0:2]
    a = rects[:, 2:4] - c
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.stack([-a[:, 1], a[:, 0]], axis=1) / norm * (rects[:, 4:5] / 2.0)
    n = np.where(norm > 0, n, 0.0)
    a = a * length_scale
    n = n * height_scale
    return np.stack([c + n + a, c + n - a, c - n - a, c - n + a], axis=1)


def _inside(xp: np.ndarray, yp: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """O'Rourke's point-in-polygon, vectorised; True for inside, edge or vertex.

    xp, yp: (N, V) polygon vertices (x = column, y = row); x, y: (N, ...) grid points of polygon n.
    """
    shape = x.shape
    extra = (1,) * (len(shape) - 1)
    r_cross = np.zeros(shape, np.int32)
    l_cross = np.zeros(shape, np.int32)
    vertex = np.zeros(shape, bool)
    nv = xp.shape[1]
    x1 = xp[:, nv - 1].reshape((-1,) + extra) - x
    y1 = yp[:, nv - 1].reshape((-1,) + extra) - y
    with np.errstate(invalid="ignore", divide="ignore"):
        for i in range(nv):
            x0 = xp[:, i].reshape((-1,) + extra) - x
            y0 = yp[:, i].reshape((-1,) + extra) - y
            vertex |= (-_VERTEX_EPS < x0) & (x0 < _VERTEX_EPS) & (-_VERTEX_EPS < y0) & (y0 < _VERTEX_EPS)
            cross = (x0 * y1 - x1 * y0) / (y1 - y0)
            r_cross += ((y0 > 0) != (y1 > 0)) & (cross > 0)
            l_cross += ((y0 < 0) != (y1 < 0)) & (cross < 0)
            x1, y1 = x0, y0
    return vertex | (r_cross & 1).astype(bool) | (l_cross & 1).astype(bool)


def _boxes(xp: np.ndarray, yp: np.ndarray, shape: tuple[int, int] | None):
    """skimage's candidate box per polygon: [int(max(0, min)), ceil(max)] clipped to the image."""
    minr = np.maximum(0.0, yp.min(axis=1)).astype(np.int64)
    maxr = np.ceil(yp.max(axis=1)).astype(np.int64)
    minc = np.maximum(0.0, xp.min(axis=1)).astype(np.int64)
    maxc = np.ceil(xp.max(axis=1)).astype(np.int64)
    if shape is not None:
        maxr = np.minimum(maxr, shape[0] - 1)
        maxc = np.minimum(maxc, shape[1] - 1)
    return minr, maxr, minc, maxc


def rasterize_polygons(
    corners_xy: np.ndarray, shape: tuple[int, int] | None, max_points: int = 1 << 22
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of many polygons at once.

    corners_xy: (N, V, 2) vertices as (x, y). Returns ``(poly_index, rows, cols)``, one entry per covered
    pixel, polygons in input order. Equals ``skimage.draw.polygon(ys, xs, shape)`` for each polygon.
    Work is chunked so that at most ``max_points`` candidate pixels are tested at once.
    """
    corners_xy = np.asarray(corners_xy, np.float64)
    if corners_xy.ndim != 3 or corners_xy.shape[2] != 2:
        raise ValueError(f"corners_xy must be (N, V, 2), got {corners_xy.shape}")
    n = corners_xy.shape[0]
    empty = (np.zeros(0, np.int64),) * 3
    if n == 0:
        return empty
    xp, yp = corners_xy[..., 0], corners_xy[..., 1]
    finite = np.isfinite(corners_xy).all(axis=(1, 2))
    minr, maxr, minc, maxc = _boxes(np.where(finite[:, None], xp, 0), np.where(finite[:, None], yp, 0), shape)
    hb = np.where(finite, maxr - minr + 1, 0).clip(min=0)
    wb = np.where(finite, maxc - minc + 1, 0).clip(min=0)
    # Sort by box size so each chunk pads to a similar box; results are re-sorted by polygon at the end.
    order = np.argsort(hb * wb, kind="stable")
    out_p, out_r, out_c = [], [], []
    start = 0
    while start < n:
        idx_hi = start
        h_max = w_max = 0
        while idx_hi < n:
            j = order[idx_hi]
            h_new, w_new = max(h_max, int(hb[j])), max(w_max, int(wb[j]))
            if idx_hi > start and (idx_hi - start + 1) * h_new * w_new > max_points:
                break
            h_max, w_max = h_new, w_new
            idx_hi += 1
        sel = order[start:idx_hi]
        start = idx_hi
        if h_max == 0 or w_max == 0:
            continue
        rows = minr[sel, None, None] + np.arange(h_max)[None, :, None]
        cols = minc[sel, None, None] + np.arange(w_max)[None, None, :]
        rows_b = np.broadcast_to(rows, (len(sel), h_max, w_max))
        cols_b = np.broadcast_to(cols, (len(sel), h_max, w_max))
        valid = (rows_b <= maxr[sel, None, None]) & (cols_b <= maxc[sel, None, None])
        hit = valid & _inside(xp[sel], yp[sel], cols_b.astype(np.float64), rows_b.astype(np.float64))
        k, r, c = np.nonzero(hit)
        out_p.append(sel[k])
        out_r.append(rows_b[k, r, c])
        out_c.append(cols_b[k, r, c])
    if not out_p:
        return empty
    p, r, c = np.concatenate(out_p), np.concatenate(out_r), np.concatenate(out_c)
    srt = np.lexsort((c, r, p))
    return p[srt], r[srt], c[srt]


def polygon_pixels(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int] | None = None):
    """Drop-in for ``skimage.draw.polygon(rows, cols, shape)`` -> (rr, cc) in row-major order."""
    corners = np.stack([np.asarray(cols, np.float64), np.asarray(rows, np.float64)], axis=-1)[None]
    _, rr, cc = rasterize_polygons(corners, shape)
    return rr, cc
