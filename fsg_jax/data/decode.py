"""The host side of the one path from a frame to a grasp: the model view and one host decoder (`decode_grasp`:
border, validity, fallbacks, camera geometry) that `fsg-jax predict`, `fsg-jax sim-trials`, the Table II
evaluation and the Python API share.

numpy only, no JAX at import (the simulator and `--help` load it); `fsg_jax.inference.Predictor` is the
public face that runs the programs and calls it.

Conventions
- Images are (H, W) with row v and column u; the model view is the square window (top, left, crop) of the
  frame (`ViewGeometry`; centred, or around a target mask in the evaluation), resized to the model's side.
  RGB is raw 0..255, depth raw millimetres (0 = missing).
- The grasp is the argmax of the kind's 'score' map over finite pixels with depth > 0 (and the caller's
  `valid_pixels`) at least `border_px` from every edge of the view (upstream's
  ``peak_local_max(min_distance=20)`` excludes 20 px of its 721 px view: `upstream_border_px`); with no
  such pixel, over the finite ones, then over all. Its frame pixel is x = left + (u + 0.5) s - 0.5
  (s = crop / size); its depth is the frame's there, else the view's, else the median of the frame's valid
  depth, else 1 m. Camera: z = depth / 1000, point = ((x - cx) z / fx, (y - cy) z / fy, z), jaw_px =
  0.02 m fx / z (GraspNet's finger, `jaw_px_at_depth`).
- Angle / width maps are the centres of the argmax bins (`fsg_jax.data.bins`). The width map is in its head's
  unit, named by its key (`width_map_key`): 'width_mm' (our heads, the baselines), or 'width_px' (upstream's
  released heads: model-view pixels); `bins.opening_px_mm` gives the grasp's opening in frame px and mm.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from fsg_jax.data.augment import augment_query, augment_support, view_window
from fsg_jax.data.bins import WIDTH_UNITS, opening_px_mm
from fsg_jax.data.grasps import GRASP_HEIGHT
from fsg_jax.data.heatmaps import UPSTREAM_SIZE_PX
from fsg_jax.data.seeds import SEED_AVG_SP_AREA, feature_grid_size, place_seed_points_batch

UPSTREAM_PEAK_MIN_DISTANCE = 20  # px of upstream's 721-px view: peak_local_max(min_distance=20) excludes that border
GRASPNET_JAW_M = GRASP_HEIGHT  # GraspNet's jaw size across the closing axis (graspnetAPI's K2 - K3)
UNKNOWN_DEPTH_MM = 1000.0  # a frame without any valid depth: the grasp is placed 1 m away


def upstream_border_px(size: int) -> int:
    """Upstream's excluded border (20 px of 721) scaled to a view of `size` px (1 px at least)."""
    return max(1, int(round(UPSTREAM_PEAK_MIN_DISTANCE * size / UPSTREAM_SIZE_PX)))


def jaw_px_at_depth(z_m, fx: float, jaw_m: float = GRASPNET_JAW_M):
    """Projected size in pixels of GraspNet's 0.02 m finger at depth ``z_m`` (metres): ``jaw_m * fx / z_m``.

    GraspNet's rect ``height_px`` is the projection of the two key points 1 cm either side of the jaw's
    centre line, so the predicted rectangle gets the same physical jaw.
    """
    z = np.asarray(z_m, np.float64)
    if not np.all(np.isfinite(z)) or np.any(z <= 0):
        raise ValueError(f"jaw_px_at_depth: depth must be finite and > 0 metres, got {z_m!r}")
    if not (np.isfinite(fx) and fx > 0):
        raise ValueError(f"jaw_px_at_depth: focal length fx must be > 0 pixels, got {fx!r}")
    return jaw_m * fx / z


@dataclasses.dataclass(frozen=True)
class ViewGeometry:
    """The deterministic view: the square crop (top, left, crop) of the (bottom/right padded) frame given by
    `augment.view_window` (centred, or around the target's mask), resized to `size`."""

    top: int
    left: int
    crop: int
    size: int

    @classmethod
    def of_frame(cls, shape: tuple[int, int], size: int, crop: int | None = None,
                 mask: np.ndarray | None = None) -> "ViewGeometry":
        top, left, c = view_window(shape, mask, int(crop or min(shape[:2])))
        return cls(top, left, c, int(size))

    @property
    def scale(self) -> float:
        return self.crop / self.size

    def to_frame(self, u: float, v: float) -> tuple[float, float]:
        """Model-view pixel (column u, row v) -> frame (x, y), pixel centres at integers."""
        s = self.scale
        return self.left + (u + 0.5) * s - 0.5, self.top + (v + 0.5) * s - 0.5

    def rects_to_view(self, rects: np.ndarray, resize: bool = True) -> np.ndarray:
        """Frame rect rows [cx, cy, ox, oy, h, score, obj] -> model-view pixels (the inverse of `to_frame`), or
        with ``resize=False`` the crop window's pixels at the frame's resolution (where episodes are scored);
        only the rects whose centre lies inside the view are kept."""
        r = np.array(rects, np.float64)
        r = r.reshape(-1, r.shape[-1] if r.ndim == 2 else 7)
        s = self.scale if resize else 1.0
        for cols, origin in (((0, 2), self.left), ((1, 3), self.top)):
            r[:, cols] = (r[:, cols] - origin + 0.5) / s - 0.5
        r[:, 4] /= s
        n = self.crop / s
        inside = (r[:, 0] >= -0.5) & (r[:, 0] < n - 0.5) & (r[:, 1] >= -0.5) & (r[:, 1] < n - 0.5)
        return r[inside]


def query_view(rgb: np.ndarray, depth_mm: np.ndarray, size: int, crop: int | None = None):
    """(view RGB (size, size, 3) uint8, view depth (size, size) float32 mm, `ViewGeometry`): the centred
    square of side `crop` (None: the frame's short side), resized as the evaluation's query view."""
    geom = ViewGeometry.of_frame(np.shape(depth_mm)[:2], size, crop)
    q = augment_query({"rgb": np.asarray(rgb), "depth": np.asarray(depth_mm, np.float32)}, None, geom.crop, size,
                      None)
    return q["rgb"].astype(np.uint8), q["depth"].astype(np.float32), geom


def support_views(supports: Sequence[np.ndarray], masks: Sequence[np.ndarray], size: int):
    """(K, size, size, 3) uint8 RGB and (K, size, size) uint8 masks: each support's deterministic view
    (`augment_support`, the window that holds its whole mask), as the evaluation's episodes."""
    views = [augment_support(np.asarray(r), np.asarray(m, np.uint8), size, None) for r, m in zip(supports, masks)]
    return np.stack([v[0] for v in views]), np.stack([v[1] for v in views])


def support_seeds(masks: np.ndarray, max_sp: int, uses_seeds: bool = True,
                  avg_sp_area: int = SEED_AVG_SP_AREA) -> np.ndarray:
    """ASGNet's superpixel seeds of (..., H, W) support masks: (..., max_sp, 2) int32 (`place_seed_points`
    on the stride-8 feature grid); zeros for a few-shot module without seeds (``uses_seeds=False``)."""
    masks = np.asarray(masks)
    if masks.ndim < 2:
        raise ValueError(f"support_masks must be (..., H, W), got shape {masks.shape}")
    if not uses_seeds:
        return np.zeros(masks.shape[:-2] + (int(max_sp), 2), np.int32)
    grid = (feature_grid_size(masks.shape[-2]), feature_grid_size(masks.shape[-1]))
    return place_seed_points_batch(masks, grid, int(max_sp), avg_sp_area).astype(np.int32)


def width_map_key(unit: str) -> str:
    """The maps' key of a width map in `unit`: 'width_mm' / 'width_px'."""
    return f"width_{unit}"


def width_unit_of(maps: Mapping[str, np.ndarray]) -> str:
    """The unit of the width map `maps` holds (exactly one of 'width_mm', 'width_px')."""
    held = [u for u in WIDTH_UNITS if width_map_key(u) in maps]
    if len(held) != 1:
        raise ValueError(f"maps must hold one width map of {[width_map_key(u) for u in WIDTH_UNITS]}, got {sorted(maps)}")
    return held[0]


class NonFiniteMaps(ValueError):
    """A model's maps hold NaN: its weights (or inputs) are not finite, so no grasp means anything."""


def check_finite_maps(maps: Mapping[str, np.ndarray], keys: Sequence[str]) -> None:
    """NonFiniteMaps naming each of `keys` whose map holds NaN (-inf is a masked-out pixel, not an error)."""
    bad = []
    for k in keys:
        m = np.asarray(maps[k])
        n = int(np.isnan(m).sum())
        if n:
            bad.append(f"'{k}' ({n} of {m.size} pixels)")
    if bad:
        raise NonFiniteMaps(f"the model's {', '.join(bad)} map holds NaN: its weights or inputs are not finite "
                            "(re-import the weights; `fsg-jax import-weights` refuses non-finite tensors)")


def argmax_pixel(score: np.ndarray, valid: np.ndarray | None = None) -> tuple[int, int]:
    """(u, v) of the max of `score` (H, W) over finite, valid pixels (falls back to finite, then all)."""
    s = np.asarray(score, np.float64)
    ok = np.isfinite(s)
    if valid is not None and (ok & valid).any():
        ok = ok & valid
    if not ok.any():
        ok = np.ones_like(ok)
        s = np.nan_to_num(s, nan=-np.inf)
    flat = int(np.argmax(np.where(ok, s, -np.inf)))
    v, u = divmod(flat, s.shape[1])
    return u, v


def decode_grasp(maps: Mapping[str, np.ndarray], geom: ViewGeometry, frame_depth_mm: np.ndarray,
                 camk: np.ndarray, view_depth_mm: np.ndarray | None = None, border_px: int = 0,
                 valid_pixels: np.ndarray | None = None) -> dict:
    """The grasp in frame coordinates from one image's model-view maps 'score', 'angle_rad' and 'width_mm' or
    'width_px' (see the module doc for the rules): {'u', 'v' (view pixel), 'x', 'y' (frame pixel), 'theta'
    (rad), 'width_mm', 'width_px' (frame px), 'jaw_px', 'depth_m', 'score' (None if not finite), 'point_m'
    [x, y, z]}."""
    unit = width_unit_of(maps)
    check_finite_maps(maps, ("score", "angle_rad", width_map_key(unit)))
    shape = np.shape(maps["score"])
    valid = np.ones(shape, bool) if view_depth_mm is None else np.asarray(view_depth_mm) > 0
    if valid_pixels is not None:
        valid = valid & np.asarray(valid_pixels, bool)
    if border_px > 0 and min(shape) > 2 * border_px:
        inner = np.zeros(shape, bool)
        inner[border_px:-border_px, border_px:-border_px] = True
        valid = valid & inner
    u, v = argmax_pixel(maps["score"], valid)
    x, y = geom.to_frame(u, v)
    h, w = frame_depth_mm.shape
    r, c = int(np.clip(round(y), 0, h - 1)), int(np.clip(round(x), 0, w - 1))
    z_mm = float(frame_depth_mm[r, c])
    if z_mm <= 0 and view_depth_mm is not None:
        z_mm = float(view_depth_mm[v, u])
    if z_mm <= 0:
        pos = frame_depth_mm[frame_depth_mm > 0]
        z_mm = float(np.median(pos)) if pos.size else UNKNOWN_DEPTH_MM
    z = z_mm / 1000.0
    fx, fy, cx, cy = float(camk[0, 0]), float(camk[1, 1]), float(camk[0, 2]), float(camk[1, 2])
    theta = float(maps["angle_rad"][v, u])
    width_px, width_mm = opening_px_mm(maps[width_map_key(unit)][v, u], unit, fx, z, geom.scale)
    return {"u": int(u), "v": int(v), "x": float(x), "y": float(y), "theta": theta, "width_mm": width_mm,
            "width_px": width_px, "jaw_px": float(jaw_px_at_depth(z, fx)), "depth_m": z,
            "score": float(maps["score"][v, u]) if np.isfinite(maps["score"][v, u]) else None,
            "point_m": [(x - cx) * z / fx, (y - cy) * z / fy, z]}
