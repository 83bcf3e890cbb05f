"""Per-frame grasp maps (owner / angle / width) and the target-conditioned quality map.

Each kept rect is drawn as its **compact patch**: centred on the rect centre, opening/6 along the closing
axis x jaw/2 across it (the paper's h/6 x w/2), filled with the inclusive polygon rule of
``skimage.draw.polygon`` (`fsg_jax.data.rects`), clipped to the image.

Overwrite order (documented, deterministic): rects are drawn in ascending score order, ties in input
order (a stable sort), and a later patch overwrites an earlier one. So where patches overlap, the pixel
shows the best-scored grasp (lowest friction coefficient).

Maps, all (H, W) uint8 at the frame's resolution:
  owner  object id + 1 of the winning patch, 0 where no patch is drawn
  angle  angle bin of the winning grasp: 18 bins of 10 degrees over [-pi/2, pi/2) (`fsg_jax.data.bins`),
         with the angle convention of `fsg_jax.data.rects` (positive = counter-clockwise in the image)
  width  width bin of the winning grasp's *metric* opening: 15 bins of 10 mm over [0, 150) mm, widths
         >= 150 mm in the last bin (`fsg_jax.data.bins`)
On pixels with owner 0 the angle and width maps hold 0; use owner > 0 as the mask. Bins decode to their
centres. `quality` (optional, float32) holds the winning grasp's score.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage

from fsg_jax.data.bins import NUM_WIDTH_BINS, angle_bin_centres, angle_to_bin, width_bin_centres_mm, width_to_bin
from fsg_jax.data.rect_spans import paint_winner
from fsg_jax.data.rects import rect_angle, rect_corners

# rect_corners' `a` spans half the opening on each side of the centre (2|a| = opening). The compact patch
# is opening/6 long, i.e. |a|/6 on each side: length_scale = 1/6. Across, the full rect is the jaw size h;
# the patch is h/2: height_scale = 1/2.
COMPACT_LENGTH_SCALE = 1.0 / 6.0
COMPACT_HEIGHT_SCALE = 1.0 / 2.0
UPSTREAM_SIGMA_PX, UPSTREAM_KERNEL_PX, UPSTREAM_SIZE_PX = 18.0, 55, 721


def draw_order(rects: np.ndarray) -> np.ndarray:
    """Indices in drawing order: ascending score, stable (see the module docstring)."""
    return np.argsort(np.asarray(rects)[:, 5], kind="stable")


def compact_patch_corners(rects: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners (x, y) of each rect's compact patch (opening/6 x jaw/2)."""
    return rect_corners(rects, COMPACT_LENGTH_SCALE, COMPACT_HEIGHT_SCALE)


def grasp_maps(rects: np.ndarray, widths_m: np.ndarray, shape: tuple[int, int], with_quality: bool = False,
               continuous: bool = False) -> dict:
    """owner / angle / width uint8 maps (and optionally the float32 quality map) of one frame; `continuous`
    adds the winning grasp's own angle 'angle_rad' and opening 'width_mm' (float32, 0 where owner is 0): the
    GG-CNN / GR-ConvNet regression targets, which upstream takes from the rects, not from bins."""
    rects = np.asarray(rects, np.float64)
    if rects.size == 0:
        rects = rects.reshape(0, 7)
    if rects.ndim != 2 or rects.shape[1] < 7:
        raise ValueError(f"rects must be (M, 7) rect rows, got shape {rects.shape}")
    widths_m = np.asarray(widths_m, np.float64).reshape(-1)
    if rects.shape[0] != widths_m.shape[0]:
        raise ValueError(f"rects ({rects.shape[0]}) and widths_m ({widths_m.shape[0]}) differ in length")
    h, w = int(shape[0]), int(shape[1])
    out = {name: np.zeros((h, w), np.uint8) for name in ("owner", "angle", "width")}
    if with_quality:
        out["quality"] = np.zeros((h, w), np.float32)
    if continuous:
        out["angle_rad"], out["width_mm"] = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    if rects.shape[0] == 0:
        return out
    order = draw_order(rects)
    winner_sorted = paint_winner(compact_patch_corners(rects[order]), (h, w))
    drawn = winner_sorted >= 0
    winner = order[winner_sorted[drawn]]
    out["owner"][drawn] = rects[winner, 6] + 1
    out["angle"][drawn] = angle_to_bin(rect_angle(rects))[winner]
    out["width"][drawn] = width_to_bin(widths_m)[winner]
    if with_quality:
        out["quality"][drawn] = rects[winner, 5]
    if continuous:
        out["angle_rad"][drawn] = rect_angle(rects)[winner]
        out["width_mm"][drawn] = widths_m[winner] * 1000.0
    return out


UPSTREAM_MAX_RECTS_PER_OBJECT = 300  # upstream's loader keeps ~300 of each object's grasps (every N // 300-th)


def subsample_per_object(object_ids: np.ndarray, max_per_object: int | None, seed: int, scene_id: int,
                         ann_id: int) -> np.ndarray:
    """Sorted row indices that keep at most `max_per_object` rows of each object id (all of them when None or
    0): a uniform draw without replacement from the generator seeded with (seed, scene, frame, object), so the
    choice is deterministic and independent of the other objects and frames."""
    ids = np.asarray(object_ids).astype(np.int64).reshape(-1)
    if not max_per_object:
        return np.arange(ids.size)
    keep = []
    for obj in np.unique(ids):
        rows = np.flatnonzero(ids == obj)
        if rows.size > max_per_object:
            rng = np.random.default_rng([int(seed), int(scene_id), int(ann_id), int(obj)])
            rows = rows[rng.choice(rows.size, int(max_per_object), replace=False)]
        keep.append(rows)
    return np.sort(np.concatenate(keep)) if keep else np.zeros(0, np.int64)


def continuous_grasp_maps(ex: dict) -> dict:
    """A decoded frame's continuous 'angle_rad' / 'width_mm' maps, repainted from its rect rows exactly as its
    stored owner map was drawn; grasp pixels the rects do not reproduce (a frame stored without its rects,
    e.g. the in-memory toy datasets) get their stored bins' centres."""
    owner = np.asarray(ex["owner"])
    rects = np.asarray(ex.get("rects", np.zeros((0, 7))), np.float64).reshape(-1, 7)
    widths = np.asarray(ex.get("rect_widths_m", np.zeros(len(rects))), np.float64).reshape(-1)
    if len(widths) != len(rects):
        rects, widths = rects[:0], widths[:0]
    m = grasp_maps(rects, widths, owner.shape, continuous=True)
    other = (owner > 0) & (m["owner"] != owner)
    if other.any():
        m["angle_rad"][other] = angle_bin_centres()[np.asarray(ex["angle"])[other]]
        m["width_mm"][other] = width_bin_centres_mm()[np.clip(np.asarray(ex["width"])[other], 0, NUM_WIDTH_BINS - 1)]
    m["angle_rad"][owner == 0] = 0.0
    m["width_mm"][owner == 0] = 0.0
    return {"angle_rad": m["angle_rad"], "width_mm": m["width_mm"]}


def sigma_for_size(size_px: int) -> float:
    """Upstream blurs with sigma 18 px at 721 px; scale linearly with the image size."""
    return UPSTREAM_SIGMA_PX * float(size_px) / UPSTREAM_SIZE_PX


def quality_target(owner: np.ndarray, target_id: int, sigma_px: float, other_value: float = 0.25) -> np.ndarray:
    """Target-conditioned quality map: 1 on the target's patches, `other_value` on other objects', 0 elsewhere,
    Gaussian-blurred with `sigma_px` (reflect borders, truncated at the upstream kernel's half-width ratio).

    `target_id` is the 0-based object id (the owner map stores id + 1).
    """
    owner = np.asarray(owner)
    one, other, zero = np.float32(1.0), np.float32(other_value), np.float32(0.0)  # float32 throughout
    raw = np.where(owner == target_id + 1, one, np.where(owner > 0, other, zero))
    if sigma_px <= 0:
        return raw
    # upstream: cv2.GaussianBlur(kernel 55, sigma 18) -> radius 27 = 1.5 sigma
    truncate = ((UPSTREAM_KERNEL_PX - 1) / 2) / UPSTREAM_SIGMA_PX
    return sparse_gaussian_filter(raw, sigma_px, truncate)


def sparse_gaussian_filter(image: np.ndarray, sigma_px: float, truncate: float) -> np.ndarray:
    """`scipy.ndimage.gaussian_filter(image, sigma_px, mode='reflect', truncate=truncate)` of a float32 (H, W)
    image, bit for bit, filtering only where the result can be non-zero: the first pass (along axis 0) over the
    columns that hold a non-zero value, within the kernel's reach of the non-zero rows; the second pass (along
    axis 1) over the rows the first made non-zero, within its reach of the non-zero columns. An all-zero line
    filters to zeros; a band that ends inside the image reflects only zeros there, as the whole line reads."""
    out = np.zeros_like(image, np.float32)
    cols = np.flatnonzero(image.any(axis=0))
    if cols.size == 0:
        return out
    reach = int(float(truncate) * float(sigma_px) + 0.5) + 1  # scipy's kernel radius, and one more
    rows = np.flatnonzero(image.any(axis=1))
    r0, r1 = max(0, rows[0] - reach), min(image.shape[0], rows[-1] + 1 + reach)
    c0, c1 = max(0, cols[0] - reach), min(image.shape[1], cols[-1] + 1 + reach)
    out[r0:r1, cols] = scipy.ndimage.gaussian_filter1d(image[r0:r1, cols], sigma_px, axis=0, mode="reflect",
                                                       truncate=truncate)
    rows = r0 + np.flatnonzero(out[r0:r1, cols].any(axis=1))
    out[rows, c0:c1] = scipy.ndimage.gaussian_filter1d(out[rows, c0:c1], sigma_px, axis=1, mode="reflect",
                                                       truncate=truncate)
    return out
