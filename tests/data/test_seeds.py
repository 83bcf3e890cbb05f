"""ASGNet seed placement (fsg_jax/data/seeds.py) on hand-made masks and the reference notes' vectors."""

import numpy as np
import pytest

from fsg_jax.data.seeds import (feature_grid_size, nearest_indices, place_seed_points, place_seed_points_batch,
                                resize_mask_nearest)


def test_feature_grid_size():
    assert feature_grid_size(721) == 91
    assert feature_grid_size(473) == 60
    assert feature_grid_size(641) == 81


def test_empty_and_ignore_only_masks_give_no_seeds():
    assert not place_seed_points(np.zeros((473, 473)), 60).any()
    # 255 is "ignore", not target (upstream takes s_y == 1)
    assert not place_seed_points(np.full((473, 473), 255), 60).any()


def test_tiny_masks_give_no_seeds():
    # Grid area A -> num_sp = min(round_half_even(A / 100), 5): 0 for A <= 50, 1 for 50 < A < 150.
    one_px = np.zeros((60, 60)); one_px[30, 30] = 1
    assert place_seed_points(one_px, 60).tolist() == [[0, 0]] * 5
    a100 = np.zeros((60, 60)); a100[10:20, 10:20] = 1  # A = 100 -> 1 prototype -> MAP, no seeds
    assert not place_seed_points(a100, 60).any()
    a150 = np.zeros((60, 60)); a150[10:25, 10:20] = 1  # A = 150 -> 2 seeds
    s = place_seed_points(a150, 60)
    assert (s[:2] != 0).all() and not s[2:].any()


def test_round_half_even_thresholds():
    def count(area):
        block = np.zeros(50 * 50); block[:area] = 1
        m = np.zeros((60, 60)); m[5:55, 5:55] = block.reshape(50, 50)  # away from row/col 0
        return int((place_seed_points(m, 60).any(1)).sum())
    assert [count(a) for a in (50, 51, 149, 150, 250, 251, 350, 450, 451, 3000)] == [0, 0, 0, 2, 2, 3, 4, 4, 5, 5]


def test_reference_vectors_rectangle_and_ellipse():
    # ASGNet's published seeding vectors: a rectangle gets bbox-corner seeds (EDT of the unpadded crop), an ellipse
    # sensible ones. The masks are the ones that reproduce the published vectors on the 60 x 60 grid.
    rect = np.zeros((60, 60)); rect[13:49, 16:46] = 1
    assert place_seed_points(rect, 60).tolist() == [[48, 45], [13, 16], [18, 45], [43, 16], [28, 28]]
    yy, xx = np.mgrid[:60, :60]
    ellipse = (((yy - 30) / 19) ** 2 + ((xx - 30) / 26) ** 2 <= 1).astype(np.float32)
    assert place_seed_points(ellipse, 60).tolist() == [[30, 30], [30, 17], [30, 43], [22, 23], [22, 36]]


def test_seed_at_origin_is_what_the_model_undercounts():
    # Two full rows and a half row at the top-left: the EDT of the unpadded crop peaks at (0, 0), so the
    # first seed is (0, 0), which ASGNet's max(nnz(rows), nnz(cols)) count does not see (mirrored quirk).
    m = np.zeros((60, 60)); m.reshape(-1)[:150] = 1
    s = place_seed_points(m, 60)
    assert s[0].tolist() == [0, 0] and (s[1] != 0).any() and not s[2:].any()


def test_big_mask_gives_five_distinct_seeds_inside_the_mask():
    yy, xx = np.mgrid[:721, :721]
    mask = ((yy - 300) ** 2 + (xx - 400) ** 2 < 250 ** 2).astype(np.uint8)
    s = place_seed_points(mask, 91)
    assert s.dtype == np.int32 and s.shape == (5, 2)
    assert len({tuple(p) for p in s}) == 5
    grid = resize_mask_nearest(mask, (91, 91))
    assert all(grid[r, c] == 1 for r, c in s)


def test_nearest_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(0)
    for h, w, oh, ow in [(473, 473, 60, 60), (721, 721, 91, 91), (120, 97, 60, 13), (57, 57, 8, 8)]:
        m = (rng.random((h, w)) < 0.5).astype(np.float32)
        assert np.array_equal(resize_mask_nearest(m, (oh, ow)), cv2.resize(m, (ow, oh), interpolation=cv2.INTER_NEAREST))
    assert nearest_indices(473, 60)[:4].tolist() == [0, 7, 15, 23]  # floor(i * 473 / 60)


def test_batch_and_argument_errors():
    masks = np.zeros((2, 3, 57, 57)); masks[1, 2, 5:50, 5:50] = 1
    out = place_seed_points_batch(masks, 8, avg_sp_area=8)
    assert out.shape == (2, 3, 5, 2) and not out[0].any() and (out[1, 2] != 0).any(axis=1).sum() >= 4
    with pytest.raises(ValueError, match="mask must be"):
        place_seed_points(np.zeros((2, 4, 4)), 2)
    with pytest.raises(ValueError, match="down_size"):
        place_seed_points(np.zeros((4, 4)), 0)


def test_data_layer_does_not_import_jax():
    import subprocess, sys
    code = "import sys, fsg_jax.data.seeds; print('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
