"""Inputs that are valid but probably wrong: a depth image in other units, support masks that mark nothing.

Each check returns the warning lines to print (the caller prints them to stderr) or raises ValueError when
the input cannot mean anything; every message names the input it is about (`what` / the mask names).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

DEPTH_RANGE_MM = (100.0, 10_000.0)  # 0.1-10 m: beyond any tabletop RGB-D camera's range on both sides
IMPLAUSIBLE_FRACTION = 0.5  # warn when more of the frame than this lies outside DEPTH_RANGE_MM


def depth_warnings(depth_mm: np.ndarray, what: str) -> list[str]:
    """A warning when most of the frame is outside 0.1-10 m (missing depth, 0, counts as outside): metres
    or 1/10 mm stored as millimetres, a saturated sensor (65535), an empty scene."""
    d = np.asarray(depth_mm, np.float64)
    lo, hi = DEPTH_RANGE_MM
    inside = (d >= lo) & (d <= hi)  # NaN is outside
    outside = 1.0 - float(inside.mean()) if d.size else 1.0
    if outside <= IMPLAUSIBLE_FRACTION:
        return []
    finite = d[np.isfinite(d)]
    median = f"{np.median(finite):.0f} mm" if finite.size else "no finite value"
    return [f"warning: {what}: depth is outside 0.1-10 m over {100 * outside:.0f}% of the frame (median {median}); "
            f"depth must be in millimetres (a uint16 PNG, 0 = missing)"]


def support_mask_warnings(masks: Sequence[np.ndarray], names: Sequence[str]) -> list[str]:
    """A warning per empty support mask (that support shows no target); ValueError when every mask is empty
    (nothing says which object is the target)."""
    if len(masks) != len(names):
        raise ValueError(f"{len(masks)} support masks but {len(names)} names")
    empty = [n for m, n in zip(masks, names) if not np.any(np.asarray(m))]
    if empty and len(empty) == len(names):
        shown = ", ".join(empty[:3]) + (f" and {len(empty) - 3} more" if len(empty) > 3 else "")
        raise ValueError(f"every support mask is empty ({shown}): nothing marks the target object")
    return [f"warning: support mask {n} is empty: that support shows no target" for n in empty]
