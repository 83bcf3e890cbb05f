"""GG-CNN / GR-ConvNet regression targets are the grasps' continuous angle and width (as upstream), not bins."""

import math

import jax.numpy as jnp
import numpy as np

from fsg_jax.data import augment
from fsg_jax.data.episodes import EpisodeSampler, EpisodeSpec, InMemoryDataset
from fsg_jax.data.heatmaps import continuous_grasp_maps, grasp_maps
from fsg_jax.train.losses import grasp_map_targets

# one grasp at (20, 12) opening towards (26, 12 - 6 tan 23 deg): theta = +23 deg (counter-clockwise, image rows
# down; angle bin 11 = [20, 30) deg, centre 25), width 0.043 m = 43 mm (width bin 4 = [40, 50) mm, centre 45)
THETA = math.radians(23.0)
RECT = np.array([[20.0, 12.0, 26.0, 12.0 - 6.0 * math.tan(THETA), 8.0, 0.3, 4]])
WIDTH_M = np.array([0.043])


def frame():
    m = grasp_maps(RECT, WIDTH_M, (24, 40))
    return {"rgb": np.zeros((24, 40, 3), np.uint8), "depth": np.full((24, 40), 500, np.uint16),
            "label": np.where(m["owner"] > 0, 5, 0).astype(np.uint8), "rects": RECT.astype(np.float32),
            "rect_widths_m": WIDTH_M.astype(np.float32), "object_ids": np.array([4], np.int32),
            "object_pixels": np.array([int((m["owner"] > 0).sum())], np.int32), **m}


def test_continuous_maps_and_targets_hand_case():
    ex = frame()
    c = continuous_grasp_maps(ex)
    on = ex["owner"] > 0
    assert on.sum() > 0 and on[12, 20]
    np.testing.assert_allclose(c["angle_rad"][on], THETA, rtol=1e-6)  # 23 deg, not bin 11's centre 25 deg
    np.testing.assert_allclose(c["width_mm"][on], 43.0, rtol=1e-6)  # not bin 4's centre 45 mm
    assert (c["angle_rad"][~on] == 0).all() and (c["width_mm"][~on] == 0).all()
    batch = {"grasp": on[None].astype(np.uint8), "angle": ex["angle"][None], "width": ex["width"][None],
             "angle_rad": c["angle_rad"][None], "width_mm": c["width_mm"][None]}
    t = {k: np.asarray(v[0]) for k, v in grasp_map_targets(jax_batch(batch)).items()}
    np.testing.assert_allclose(t["cos"][12, 20], math.cos(2 * THETA), rtol=1e-6)
    np.testing.assert_allclose(t["sin"][12, 20], math.sin(2 * THETA), rtol=1e-6)
    np.testing.assert_allclose(t["width"][12, 20], 43.0 / 150.0, rtol=1e-6)
    assert t["pos"][12, 20] == 1 and t["cos"][0, 0] == 0 and t["width"][0, 0] == 0
    old = {k: np.asarray(v[0]) for k, v in grasp_map_targets(jax_batch(
        {k: batch[k] for k in ("grasp", "angle", "width")})).items()}  # without them: the bins' centres
    np.testing.assert_allclose(old["sin"][12, 20], math.sin(2 * math.radians(25.0)), rtol=1e-5)
    np.testing.assert_allclose(old["width"][12, 20], 45.0 / 150.0, rtol=1e-6)


def jax_batch(b):
    return {k: jnp.asarray(v) for k, v in b.items()}


def test_frame_without_rects_falls_back_to_bin_centres():
    ex = frame()
    ex["rects"], ex["rect_widths_m"] = np.zeros((0, 7), np.float32), np.zeros(0, np.float32)
    c = continuous_grasp_maps(ex)
    on = ex["owner"] > 0
    np.testing.assert_allclose(c["angle_rad"][on], math.radians(25.0), rtol=1e-6)
    np.testing.assert_allclose(c["width_mm"][on], 45.0, rtol=1e-6)


def test_flip_negates_the_continuous_angle():
    ex = frame()
    s = {"rgb": ex["rgb"], "owner": ex["owner"], "angle": ex["angle"], **continuous_grasp_maps(ex)}
    f = augment.flip_sample(s, 1)
    on = f["owner"] > 0
    np.testing.assert_allclose(f["angle_rad"][on], -THETA, rtol=1e-6)


def test_sampler_items_carry_the_continuous_maps():
    ds = InMemoryDataset({"train": [frame() for _ in range(2)]}, min_class_pixels=1)
    spec = EpisodeSpec(split="train", batch_size=1, image_size=40, crop_size=40, class_agnostic=True,
                       with_supports=False, augment=False, continuous_grasp=True)
    it = EpisodeSampler(ds, spec).item(0, 0)
    on = it["grasp"] > 0
    assert on.any() and it["angle_rad"].dtype == np.float32
    np.testing.assert_allclose(it["angle_rad"][on], THETA, rtol=1e-6)
    np.testing.assert_allclose(it["width_mm"][on], 43.0, rtol=1e-6)
    assert "angle_rad" not in EpisodeSampler(ds, EpisodeSpec(split="train", batch_size=1, image_size=40,
                                                             class_agnostic=True, augment=False)).item(0, 0)
