"""Plausibility warnings on valid but probably wrong inputs (fsg_jax.data.plausibility)."""

import numpy as np
import pytest

from fsg_jax.data.plausibility import depth_warnings, support_mask_warnings


def test_depth_in_millimetres_passes_and_other_units_warn():
    table = np.full((48, 64), 600, np.uint16)  # a table 0.6 m away
    table[:10] = 0  # some missing depth is normal
    assert depth_warnings(table, "d.png") == []
    (line,) = depth_warnings(np.full((48, 64), 65535, np.uint16), "d.png (--depth)")
    assert line == ("warning: d.png (--depth): depth is outside 0.1-10 m over 100% of the frame (median 65535 mm); "
                    "depth must be in millimetres (a uint16 PNG, 0 = missing)")
    metres = np.full((48, 64), 0.6, np.float32)  # 0.6 "mm": metres given where millimetres belong
    assert "over 100% of the frame (median 1 mm)" in depth_warnings(metres, "q")[0]
    far = table.copy()
    far[:36] = 20_000  # 36 of 48 rows at 20 m
    assert "over 75% of the frame" in depth_warnings(far, "q")[0]
    far[:24] = 600  # a quarter of the frame far away is plausible (a far background)
    assert depth_warnings(far, "q") == []


def test_empty_support_masks():
    full, empty = np.ones((8, 8), bool), np.zeros((8, 8), np.uint8)
    assert support_mask_warnings([full, full], ["a_mask.png", "b_mask.png"]) == []
    assert support_mask_warnings([full, empty], ["a_mask.png", "b_mask.png"]) == [
        "warning: support mask b_mask.png is empty: that support shows no target"]
    with pytest.raises(ValueError, match=r"^every support mask is empty \(a, b, c and 2 more\): nothing marks"):
        support_mask_warnings([empty] * 5, list("abcde"))
