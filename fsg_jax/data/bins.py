"""The angle and width bins of the grasp maps, and their centres: the one definition every layer uses.

Angle: `NUM_ANGLE_BINS` (18) bins of 10 degrees over [-pi/2, pi/2); bin b covers [-pi/2 + b pi/18,
-pi/2 + (b+1) pi/18) and decodes to its centre -pi/2 + (b + 0.5) pi/18. Width: `NUM_WIDTH_BINS` (15) bins of
`WIDTH_BIN_MM` (10 mm) of the metric opening from 0, widths >= 150 mm in the last bin; centre (b + 0.5) 10 mm.

Width units (`WIDTH_UNITS`). Our Width heads are in 'mm' (paper §IV-C). Upstream's released Width heads are in
'px': `UPSTREAM_WIDTH_BINS` (16) bins of `WIDTH_BIN_PX` (10 px) of the opening in image pixels, >= 150 px in
bin 15, centre (b + 0.5) 10 px; `fsg-jax import-weights` records that unit. `width_bin_centres(n, unit)` is a
head's bin centres in its unit and `opening_px_mm` turns such a width into (frame px, mm) with the camera's
fx and the grasp's depth: the one conversion every decoder uses (`fsg_jax.data.decode.decode_grasp`).

The centre functions take the array module `xp` (numpy by default, ``jax.numpy`` inside jitted code), so
the host and the device compute the same formula in their own arrays; this module imports no JAX.
"""

from __future__ import annotations

import numpy as np

NUM_ANGLE_BINS = 18
NUM_WIDTH_BINS = 15
MAX_WIDTH_MM = 150.0
WIDTH_BIN_MM = MAX_WIDTH_MM / NUM_WIDTH_BINS
UPSTREAM_WIDTH_BINS = 16  # upstream's released Width heads: 15 bins of 10 px + one for >= 150 px
WIDTH_BIN_PX = 10.0
WIDTH_UNITS = ("mm", "px")  # the unit of a Width head's bins: ours (metric) / upstream's (image pixels)
_WIDTH_BIN_SIZE = {"mm": WIDTH_BIN_MM, "px": WIDTH_BIN_PX}
# Upstream's label of the pixels with no grasp, when its angle / width CE counts every pixel
# (`loss.background_bins`): angle bin 9 (the bin just below 0 rad), width bin 0.
ANGLE_BACKGROUND_BIN = 9
WIDTH_BACKGROUND_BIN = 0


def angle_to_bin(theta: np.ndarray) -> np.ndarray:
    """Angle (rad, any range; pi-periodic) -> bin 0..17 of [-pi/2, pi/2) in 10 degree steps."""
    wrapped = (np.asarray(theta, np.float64) + np.pi / 2) % np.pi
    return np.clip(np.floor(wrapped / (np.pi / NUM_ANGLE_BINS)), 0, NUM_ANGLE_BINS - 1).astype(np.uint8)


def width_to_bin(width_m: np.ndarray) -> np.ndarray:
    """Metric gripper opening (m) -> bin 0..14 of 10 mm; >= 150 mm -> 14, negative -> 0."""
    mm = np.asarray(width_m, np.float64) * 1000.0
    return np.clip(np.floor(mm / WIDTH_BIN_MM), 0, NUM_WIDTH_BINS - 1).astype(np.uint8)


def angle_bin_centre(b, num_bins: int = NUM_ANGLE_BINS, xp=np):
    """Centre (rad) of angle bin(s) `b` of `num_bins` equal bins over [-pi/2, pi/2): -pi/2 + (b + 0.5) pi/num_bins."""
    return -xp.pi / 2 + (b + 0.5) * (xp.pi / num_bins)


def angle_bin_centres(num_bins: int = NUM_ANGLE_BINS, xp=np):
    """Every angle bin's centre, (num_bins,)."""
    return angle_bin_centre(xp.arange(num_bins), num_bins, xp)


def width_bin_centre_mm(b, bin_mm: float = WIDTH_BIN_MM):
    """Centre of width bin(s) `b` of `bin_mm` (mm by default; any unit's bin size) from 0: (b + 0.5) bin_mm."""
    return (b + 0.5) * bin_mm


def width_bin_centres_mm(num_bins: int = NUM_WIDTH_BINS, bin_mm: float = WIDTH_BIN_MM, xp=np):
    """Every width bin's centre (mm), (num_bins,)."""
    return width_bin_centre_mm(xp.arange(num_bins), bin_mm)


def width_bin_size(unit: str) -> float:
    """The bin size of a Width head in `unit` ('mm': 10 mm, 'px': 10 px); ValueError for another unit."""
    if unit not in _WIDTH_BIN_SIZE:
        raise ValueError(f"width unit must be one of {WIDTH_UNITS}, got {unit!r}")
    return _WIDTH_BIN_SIZE[unit]


def width_bin_centres(num_bins: int = NUM_WIDTH_BINS, unit: str = "mm", xp=np):
    """Every bin centre of a `num_bins` Width head in its `unit`, (num_bins,): (b + 0.5) x 10 mm or px."""
    return width_bin_centres_mm(num_bins, width_bin_size(unit), xp)


def opening_px_mm(width: float, unit: str, fx: float, z_m: float, view_scale: float = 1.0) -> tuple[float, float]:
    """(frame px, mm) of an opening `width` in `unit` at depth `z_m` (m), focal length `fx` (frame px).

    'mm': px = mm / 1000 fx / z. 'px': pixels of the model view, `view_scale` frame pixels each (1 for
    upstream's views, unresized crops of the frame), so px = width view_scale and mm = px z / fx 1000."""
    width_bin_size(unit)
    if unit == "mm":
        return float(width) / 1000.0 * fx / z_m, float(width)
    px = float(width) * view_scale
    return px, px * z_m / fx * 1000.0


def bin_to_angle(b) -> np.ndarray:
    """Angle bin(s) -> centre in radians (float64, host side)."""
    return angle_bin_centre(np.asarray(b, np.float64))


def bin_to_width_m(b) -> np.ndarray:
    """Width bin(s) -> centre in metres (float64, host side)."""
    return width_bin_centre_mm(np.asarray(b, np.float64)) / 1000.0
