"""ASGNet superpixel seed placement on the host (numpy/scipy), as upstream's `util/seed_init.py`.

The seeds are the initial centres of ASGNet's superpixel-guided clustering. They need a Euclidean distance
transform, so they are computed here, once per support image, and handed to the model as a
(max_num_sp, 2) int32 array of (row, col) positions on the stride-8 feature grid, zero padded.

Upstream behaviour kept on purpose (the released weights were trained with it):
  * the mask is down-sampled with OpenCV's INTER_NEAREST rule (source index floor(i * in / out)), which
    differs slightly from the model's own `mask[::8, ::8]` grid;
  * the distance transform runs on the mask cropped to its bounding box *without* padding, so the bbox
    border is not background and a mask that fills its bbox gets seeds in the bbox corners;
  * `gaussian_filter(sigma=0.1)` (practically a no-op) before the first-in-row-major argmax;
  * 0 or 1 prototype -> all-zero seeds (the model then uses masked average pooling);
  * the model counts seeds as max(#nonzero rows, #nonzero cols) (see `fsg_jax.models.asgnet`), so a
    seed at row 0 or column 0 can be under-counted; we do not "fix" the seeds to avoid that.
One difference: `down_size` is (rows, cols). Upstream passes (h, w) as OpenCV's (width, height), which only
matters for non-square inputs (FSG-Net's 721 x 721 and PASCAL's 473 x 473 are square).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import distance_transform_edt, gaussian_filter

SEED_AVG_SP_AREA = 100  # upstream's feature-grid cells per superpixel


def feature_grid_size(image_size: int, stride: int = 8) -> int:
    """Upstream's down-sampled side: int((size - 1) / stride + 1) (721 -> 91, 473 -> 60)."""
    return int((image_size - 1) / stride + 1)


def nearest_indices(in_size: int, out_size: int) -> np.ndarray:
    """Source indices of OpenCV's INTER_NEAREST resize: floor(i * (1 / (out / in))), clamped."""
    inv_scale = 1.0 / (out_size / in_size)  # the same double arithmetic as cv::resize
    return np.minimum(np.floor(np.arange(out_size) * inv_scale).astype(np.int64), in_size - 1)


def resize_mask_nearest(mask: np.ndarray, down_size: tuple[int, int]) -> np.ndarray:
    """`cv2.resize(mask, (cols, rows), interpolation=cv2.INTER_NEAREST)` without OpenCV."""
    rows = nearest_indices(mask.shape[0], down_size[0])
    cols = nearest_indices(mask.shape[1], down_size[1])
    return mask[rows][:, cols]


def place_seed_points(mask: np.ndarray, down_size: int | tuple[int, int], max_num_sp: int = 5,
                      avg_sp_area: int = SEED_AVG_SP_AREA) -> np.ndarray:
    """Seeds of one support mask: (max_num_sp, 2) int32 (row, col) on the `down_size` grid, zero padded.

    `mask`: (H, W) label array; pixels == 1 are the target (255 = ignore counts as background, as
    upstream's `s_y == 1`). `down_size`: grid side or (rows, cols), e.g. `feature_grid_size(721)` = 91.
    The number of seeds is min(round_half_even(area / avg_sp_area), max_num_sp) of the down-sampled
    mask's area; 0 or 1 gives no seeds.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {mask.shape}")
    if isinstance(down_size, (int, np.integer)):
        down_size = (int(down_size), int(down_size))
    if len(down_size) != 2 or min(down_size) < 1:
        raise ValueError(f"down_size must be a positive int or (rows, cols), got {down_size}")
    seeds = np.zeros((max_num_sp, 2), np.int32)
    m = resize_mask_nearest((mask == 1).astype(np.float32), down_size)
    nz = np.nonzero(m)
    if len(nz[0]) == 0:
        return seeds
    r0, c0 = int(nz[0].min()), int(nz[1].min())
    roi = m[r0:int(nz[0].max()) + 1, c0:int(nz[1].max()) + 1].copy()
    num_sp = int(min(np.round((roi == 1).sum() / avg_sp_area), max_num_sp))
    if num_sp < 2:
        return seeds
    for i in range(num_sp):
        dist = gaussian_filter(distance_transform_edt(roi), sigma=0.1)
        r, c = np.unravel_index(int(np.argmax(dist)), dist.shape)  # first maximum in row-major order
        roi[r, c] = 0  # later seeds keep away from this one as well as from the border
        seeds[i] = (r + r0, c + c0)
    return seeds


def place_seed_points_batch(masks: np.ndarray, down_size: int | tuple[int, int], max_num_sp: int = 5,
                            avg_sp_area: int = SEED_AVG_SP_AREA) -> np.ndarray:
    """`place_seed_points` over leading axes: (..., H, W) -> (..., max_num_sp, 2) int32."""
    masks = np.asarray(masks)
    flat = masks.reshape((-1,) + masks.shape[-2:])
    out = np.stack([place_seed_points(m, down_size, max_num_sp, avg_sp_area) for m in flat])
    return out.reshape(masks.shape[:-2] + (max_num_sp, 2))
