"""The host decoder: a hand-placed peak decodes to its frame pixel and camera geometry; NaN maps are refused."""

from __future__ import annotations

import numpy as np
import pytest

from fsg_jax.data.decode import NonFiniteMaps, ViewGeometry, decode_grasp


def _maps(size=8):
    score = np.full((size, size), -np.inf)  # masked out everywhere but the peak's neighbourhood
    score[2:6, 2:6] = 0.1
    score[3, 4] = 0.9
    return {"score": score, "angle_rad": np.full((size, size), 0.5), "width_mm": np.full((size, size), 40.0)}


def test_peak_decodes_to_its_frame_pixel_and_metric_width():
    geom = ViewGeometry(top=0, left=4, crop=16, size=8)  # a 16 px square of a 16 x 24 frame, at half size
    depth = np.full((16, 24), 500.0)
    k = np.array([[400.0, 0, 12], [0, 400.0, 8], [0, 0, 1]])
    g = decode_grasp(_maps(), geom, depth, k)
    assert (g["u"], g["v"]) == (4, 3)
    assert (g["x"], g["y"]) == (4 + 4.5 * 2 - 0.5, 3.5 * 2 - 0.5)  # pixel centres: x = left + (u + .5) s - .5
    assert g["width_px"] == pytest.approx(40.0 / 1000 * 400 / 0.5)  # 40 mm at 0.5 m with fx 400 -> 32 px
    assert g["jaw_px"] == pytest.approx(0.02 * 400 / 0.5) and g["score"] == pytest.approx(0.9)
    assert g["point_m"] == pytest.approx([(12.5 - 12) * 0.5 / 400, (6.5 - 8) * 0.5 / 400, 0.5])


@pytest.mark.parametrize("key", ["score", "width_mm"])
def test_nan_maps_are_refused_naming_the_map(key):
    maps = _maps()
    maps[key][1, 1] = np.nan
    with pytest.raises(NonFiniteMaps, match=rf"'{key}' \(1 of 64 pixels\) map holds NaN"):
        decode_grasp(maps, ViewGeometry(0, 0, 8, 8), np.full((8, 8), 500.0), np.eye(3) * 300)
