"""ASGNet's letterbox validation view (`augment.letterbox_sample`, ``data.val_view='letterbox'``) on hand-made
frames: the content size, the padding values (RGB 0, few-shot label 255, depth 0), the mask's alignment with
the image, and the sampler's query and supports in that view."""

from __future__ import annotations

import numpy as np
import pytest

from fsg_jax.data import augment
from fsg_jax.data.episodes import EpisodeSampler, EpisodeSpec, InMemoryDataset, toy_example


def test_letterbox_size_is_asgnets():
    # GraspNet's 720 x 1280 at 721: 721 / 1280 * 720 = 405.6 -> 405 -> 400, 721 -> 720 (the reference notes)
    assert augment.letterbox_size(720, 1280, 721) == (400, 720)
    assert augment.letterbox_size(1280, 720, 721) == (720, 400)  # portrait: the long side is the height
    assert augment.letterbox_size(16, 32, 17) == (8, 16)  # 17 -> 16; 16 * 17 / 32 = 8.5 -> 8
    with pytest.raises(ValueError, match="multiple of 8"):
        augment.letterbox_size(4, 64, 17)  # 4 * 17 / 64 = 1.06 -> 1 -> 0


def _frame():
    """16 x 32: RGB colour = (row, col, 7), depth 500 + col, target label 1 on rows 4-7, cols 10-17."""
    rows, cols = np.mgrid[0:16, 0:32]
    rgb = np.stack([rows * 10, cols * 5, np.full_like(rows, 7)], -1).astype(np.uint8)
    label = np.zeros((16, 32), np.uint8)
    label[4:8, 10:18] = 1
    return {"rgb": rgb, "depth": (500 + cols).astype(np.float32), "fss_label": label}


def test_letterbox_pads_and_keeps_the_mask_on_its_pixels():
    """A 2x downscale (16 x 32 -> 8 x 16 at side 17): nearest keeps every even row / column, so the maps
    are the frame's [::2, ::2]; linear averages each 2 x 2 block's colours (10 r + 5, 5 c + 2.5, 7)."""
    f = _frame()
    out = augment.letterbox_sample(f, 17)
    assert all(out[k].shape[:2] == (17, 17) for k in f)
    np.testing.assert_array_equal(out["fss_label"][:8, :16], f["fss_label"][::2, ::2])
    np.testing.assert_array_equal(out["depth"][:8, :16], f["depth"][::2, ::2])
    assert out["fss_label"][:8, :16].sum() == 8 and out["fss_label"][2:4, 5:9].all()  # rows 4-7 -> 2-3, 10-17 -> 5-8
    r, c = np.mgrid[0:8, 0:16]
    np.testing.assert_allclose(out["rgb"][:8, :16, 0], 20 * r + 5, atol=1)
    np.testing.assert_allclose(out["rgb"][:8, :16, 1], 10 * c + 2.5, atol=1)
    # the padding: below the content and right of it
    pad = np.ones((17, 17), bool)
    pad[:8, :16] = False
    assert (out["fss_label"][pad] == 255).all() and (out["rgb"][pad] == 0).all() and (out["depth"][pad] == 0).all()
    assert out["rgb"].dtype == np.uint8 and out["fss_label"].dtype == np.uint8


def test_sampler_letterboxes_the_validation_query_and_supports():
    """The 'letterbox' view of an evaluation sampler: the query's target label is the frame's [::2, ::2]
    inside the content and 255 around it; each support is letterboxed too, its padding no target."""
    rng = np.random.default_rng(0)
    frames = [toy_example(rng, (16, 32), [1], ann_id=i) for i in range(3)]
    ds = InMemoryDataset({"test_seen": frames}, min_class_pixels=4)
    spec = EpisodeSpec(split="test_seen", batch_size=1, image_size=17, crop_size=17, shots=1, classes=(1,),
                       seeds=False, augment=False, min_support_frames=1, view="letterbox")
    item = EpisodeSampler(ds, spec).item(0, 0)
    ex = frames[int(item["frame"])]
    label = item["fss_label"]
    np.testing.assert_array_equal(label[:8, :16], (ex["label"] == 2)[::2, ::2])
    assert (label[8:] == 255).all() and (label[:, 16:] == 255).all() and (item["query_rgb"][8:] == 0).all()
    sup = frames[int(item["support_frames"][0])]
    np.testing.assert_array_equal(item["support_masks"][0][:8, :16], (sup["label"] == 2)[::2, ::2])
    assert not item["support_masks"][0][8:].any() and (item["supports"][0][:, 16:] == 0).all()
    crop = EpisodeSampler(ds, EpisodeSpec(**{**spec.__dict__, "view": "crop", "crop_size": None})).item(0, 0)
    assert (crop["fss_label"] != 255).all()  # the crop view of the same frame: a 16 x 16 window, no padding
    with pytest.raises(ValueError, match="view must be one of"):
        EpisodeSampler(ds, EpisodeSpec(**{**spec.__dict__, "view": "whole"}))
