"""Episode sampler and augmentation: determinism, class rules (no leaks), supports, flips that remap angles."""

import numpy as np
import pytest

from fsg_jax.data import augment
from fsg_jax.data.episodes import (TABLE_I_FOLDS, EpisodeSampler, EpisodeSpec, any_class, few_shot_classes,
                                   grasp_target_classes, toy_dataset)
from fsg_jax.data.heatmaps import grasp_maps
from fsg_jax.data.loader import BatchLoader


@pytest.fixture(scope="module")
def ds():
    return toy_dataset(seed=0, classes=tuple(range(8)), frames={"train": 24, "test_seen": 8})


def test_batch_is_pure_function_of_seed_epoch_step(ds):
    spec = EpisodeSpec("train", 4, 33, seed=3)
    a, b = EpisodeSampler(ds, spec), EpisodeSampler(ds, spec)
    x, y = a.batch(1, 2), b.batch(1, 2)
    assert x.keys() == y.keys()
    for k in x:
        np.testing.assert_array_equal(x[k], y[k])
    z = a.batch(2, 2)
    assert not all(np.array_equal(x[k], z[k]) for k in ("frame", "query_rgb"))
    # the threaded loader, resumed mid-epoch, gives the same batches as the sampler
    loader = BatchLoader(a, start_step=a.steps_per_epoch + 2, workers=2, prefetch=2)
    got = next(loader)
    loader.close()
    for k in x:
        np.testing.assert_array_equal(got[k], x[k])


def test_fixed_shapes_and_supports(ds):
    sp = EpisodeSampler(ds, EpisodeSpec("train", 3, 33, shots=5))
    for step in range(sp.steps_per_epoch):
        b = sp.batch(0, step)
        assert b["query_rgb"].shape == (3, 33, 33, 3) and b["supports"].shape == (3, 5, 33, 33, 3)
        assert b["support_masks"].shape == (3, 5, 33, 33) and b["seeds"].shape == (3, 5, 5, 2)
        for i in range(3):
            frames = b["support_frames"][i]
            assert len(set(frames.tolist())) == 5, "supports must be distinct"
            assert b["frame"][i] not in frames, "a support must never be the query frame"
            t = int(b["target_id"][i])
            for f in frames:
                assert f in ds.class_frames("train")[t]
            assert t in ds.example("train", int(b["frame"][i]))["object_ids"]


@pytest.mark.parametrize("fold", range(4))
def test_fss_train_never_draws_the_held_out_fold(fold):
    folds = ((0, 1), (2, 3), (4, 5), (6, 7))
    ds = toy_dataset(seed=1, classes=tuple(range(8)), frames={"train": 40}, per_frame=4)
    classes, exclude = few_shot_classes(folds, fold)["train"]
    sp = EpisodeSampler(ds, EpisodeSpec("train", 4, 17, classes=tuple(classes), exclude_classes=tuple(exclude),
                                        seeds=False))
    held = set(folds[fold])
    assert not held & set(sp.target_classes)
    drawn = {int(t) for e in range(3) for s in range(sp.steps_per_epoch) for t in sp.batch(e, s)["target_id"]}
    assert drawn and not drawn & held


def test_stage_class_rules_table_i():
    train, val = few_shot_classes(TABLE_I_FOLDS, 1).values()
    assert set(val[0]) == set(TABLE_I_FOLDS[1]) and not set(train[0]) & set(TABLE_I_FOLDS[1])
    q_train = grasp_target_classes(TABLE_I_FOLDS)["train"]
    assert q_train[0] is None and set(q_train[1]) == set(TABLE_I_FOLDS[0] + TABLE_I_FOLDS[1] + TABLE_I_FOLDS[2])
    assert any_class(TABLE_I_FOLDS, 1) == {"train": (None, []), "val": (None, [])}
    with pytest.raises(ValueError, match="fold must be in 0..3"):
        few_shot_classes(TABLE_I_FOLDS, 4)


def test_quality_sampler_excludes_fss_training_classes():
    folds = ((0,), (1,), (2,), (3, 4))
    ds = toy_dataset(seed=2, classes=tuple(range(6)), frames={"train": 30}, per_frame=3)
    classes, exclude = grasp_target_classes(folds)["train"]
    sp = EpisodeSampler(ds, EpisodeSpec("train", 2, 17, classes=classes, exclude_classes=tuple(exclude), seeds=False))
    assert set(sp.target_classes) <= {3, 4, 5}
    classes, exclude = grasp_target_classes(folds, quality_classes="all")["train"]
    assert classes is None and exclude == []
    sp = EpisodeSampler(ds, EpisodeSpec("train", 2, 17, classes=classes, exclude_classes=tuple(exclude), seeds=False))
    assert set(sp.target_classes) == set(range(6))
    with pytest.raises(ValueError, match="data.quality_classes must be one of"):
        grasp_target_classes(folds, quality_classes="seen")


# upstream's lists/train_cls.npy and val_cls.npy, as it compares them: with label values (object id + 1)
UPSTREAM_TRAIN_CLS = (1, 6, 13, 19, 25, 32, 35, 39, 43, 46, 50, 54, 57, 60, 63, 66, 69, 72, 75, 78, 81, 84, 87)
UPSTREAM_VAL_CLS = (3, 15, 28, 36, 44, 52, 58, 64, 70, 76, 82)


def test_upstream_quality_classes_through_the_stage_record():
    """'upstream' = the label values 1, 6, 19, 35, 39, 57, 63 of train_cls.npy (objects 0, 5, 18, 34, 38, 56,
    62); the quality stage's episodes draw targets among exactly those."""
    from fsg_jax.train.config import load_config
    from fsg_jax.train.stages import get_stage

    classes, exclude = grasp_target_classes(TABLE_I_FOLDS, 0, "upstream")["train"]
    assert tuple(c + 1 for c in classes) == (1, 6, 19, 35, 39, 57, 63) and exclude == []
    assert set(c + 1 for c in classes) <= set(UPSTREAM_TRAIN_CLS)
    val, _ = grasp_target_classes(TABLE_I_FOLDS, 0, "upstream")["val"]
    assert tuple(c + 1 for c in val) == UPSTREAM_VAL_CLS
    assert grasp_target_classes(TABLE_I_FOLDS)["train"] == (None, sorted(c for f in TABLE_I_FOLDS[:3] for c in f))
    config = load_config("experiments/quality.py:quick", ["--config.data.quality_classes=upstream"])
    spec = get_stage("quality").episode_spec(config, "train", train=True)
    toy = toy_dataset(seed=1, classes=(0, 1, 5, 7, 18, 33, 34, 62, 63), frames={"train": 30}, per_frame=4)
    sp = EpisodeSampler(toy, EpisodeSpec(**{**spec.__dict__, "image_size": 17, "seeds": False}))
    assert set(sp.target_classes) == {0, 5, 18, 34, 62}  # the upstream classes the toy frames hold


@pytest.mark.parametrize("agnostic", [False, True])
def test_scene_filter_keeps_queries_and_supports_inside_the_scenes(ds, agnostic):
    keep = (0, 2, 3, 5, 7, 8, 9, 11)  # toy frames (scene, ann): two views per scene
    scene_of = [s for s, _ in ds.frames("train")]
    spec = EpisodeSpec("train", 2, 17, shots=1, class_agnostic=agnostic, with_supports=not agnostic, seeds=False,
                       scenes=keep)
    sp = EpisodeSampler(ds, spec)
    assert {scene_of[f] for f, _ in sp.queries} == set(keep)  # every kept scene serves queries, no other
    everything = EpisodeSampler(ds, EpisodeSpec("train", 2, 17, shots=1, class_agnostic=agnostic,
                                                with_supports=not agnostic, seeds=False))
    assert len(sp.queries) < len(everything.queries)
    for step in range(sp.steps_per_epoch):
        b = sp.batch(0, step)
        assert {scene_of[int(f)] for f in b["frame"]} <= set(keep)
        if not agnostic:
            assert {scene_of[int(f)] for f in b["support_frames"].ravel()} <= set(keep)
    with pytest.raises(ValueError, match="no frame of scenes"):
        EpisodeSampler(ds, EpisodeSpec("train", 2, 17, seeds=False, scenes=(99,)))


def test_eval_views_are_deterministic(ds):
    sp = EpisodeSampler(ds, EpisodeSpec("test_seen", 2, 33, augment=False, min_support_frames=2))
    a = sp.make_item(0, [int(ds.example("test_seen", 0)["object_ids"][0])], np.random.default_rng(0))
    b = sp.make_item(0, [int(ds.example("test_seen", 0)["object_ids"][0])], np.random.default_rng(99))
    for k in ("query_rgb", "query_depth_mm", "grasp", "angle", "fss_label"):
        np.testing.assert_array_equal(a[k], b[k])


def _flip_rects(rects, shape, axis):
    r = rects.copy()
    h, w = shape
    if axis == 1:
        r[:, [0, 2]] = (w - 1) - r[:, [0, 2]]
    else:
        r[:, [1, 3]] = (h - 1) - r[:, [1, 3]]
    return r


def _random_rects(seed, n, xs, ys, halves, heights):
    """`n` random GraspNet rect rows (centres in `xs` x `ys`, half-openings `halves`, jaw sizes `heights`,
    3 objects) and their metric widths."""
    rng = np.random.default_rng(seed)
    c = np.stack([rng.uniform(*xs, n), rng.uniform(*ys, n)], 1)
    theta = rng.uniform(-np.pi / 2, np.pi / 2, n)
    o = c + rng.uniform(*halves, n)[:, None] * np.stack([np.cos(theta), -np.sin(theta)], 1)
    rects = np.concatenate([c, o, rng.uniform(*heights, (n, 1)), rng.uniform(0.1, 1, (n, 1)),
                            rng.integers(0, 3, (n, 1))], 1)
    return rects, rng.uniform(0.01, 0.14, n)


@pytest.mark.parametrize("axis", [0, 1])
def test_flipped_sample_decodes_to_flipped_grasps(axis):
    shape = (60, 80)
    rects, widths = _random_rects(5, 12, (10, 70), (10, 50), (12, 30), (8, 14))
    maps = grasp_maps(rects, widths, shape)
    flipped = augment.flip_sample({"rgb": np.zeros(shape + (3,), np.uint8), **maps}, axis)
    expected = grasp_maps(_flip_rects(rects, shape, axis), widths, shape)
    same_owner = (flipped["owner"] == expected["owner"])
    assert same_owner.mean() > 0.995
    on = same_owner & (expected["owner"] > 0)
    assert on.sum() > 100
    assert (flipped["angle"][on] == expected["angle"][on]).mean() > 0.99
    np.testing.assert_array_equal(flipped["width"][on], expected["width"][on])
    # background stays angle 0 (upstream's bin-9 background would have become 8)
    assert np.all(flipped["angle"][flipped["owner"] == 0] == 0)
    # without the remap (upstream's bug) most grasp pixels would carry the mirrored angle
    raw = np.flip(maps["angle"], axis)
    assert (raw[on] == expected["angle"][on]).mean() < 0.5


def test_scaled_rotated_query_decodes_to_the_moved_grasps():
    """ASGNet's query scale / rotation: every map warped alike, the angles turned with the image (checked
    against maps painted from the rects moved by the same affine matrix)."""
    import cv2

    shape, scale, phi = (60, 80), 1.1, 7.0
    rects, widths = _random_rects(7, 10, (20, 60), (18, 42), (10, 18), (8, 12))
    maps = grasp_maps(rects, widths, shape, continuous=True)
    got = augment.scale_rotate_sample({"rgb": np.zeros(shape + (3,), np.uint8), **maps}, scale, phi)
    nh, nw = round(shape[0] * scale), round(shape[1] * scale)
    assert got["owner"].shape == (nh, nw) and got["rgb"].shape == (nh, nw, 3)
    m = cv2.getRotationMatrix2D((nw / 2, nh / 2), phi, 1.0)
    move = lambda p: (np.concatenate([p * scale, np.ones((len(p), 1))], 1) @ m.T)  # noqa: E731
    moved = rects.copy()
    moved[:, 0:2], moved[:, 2:4], moved[:, 4] = move(rects[:, 0:2]), move(rects[:, 2:4]), rects[:, 4] * scale
    expected = grasp_maps(moved, widths, (nh, nw), continuous=True)
    same = got["owner"] == expected["owner"]
    assert same.mean() > 0.97
    on = same & (expected["owner"] > 0)
    assert on.sum() > 150
    # the continuous angle turns exactly (a few pixels where overlapping rects of one object trade the win
    # at the warped edges aside); the bins re-bin their centres (one bin off at most, mostly exact)
    diff = (got["angle_rad"][on] - expected["angle_rad"][on] + np.pi / 2) % np.pi - np.pi / 2
    exact = np.abs(diff) < 1e-5
    assert exact.mean() > 0.95
    off = np.abs(got["angle"][on].astype(int) - expected["angle"][on].astype(int))[exact]
    off = np.minimum(off, 18 - off)
    assert off.max() <= 1 and (off == 0).mean() > 0.2
    np.testing.assert_array_equal(got["width"][on][exact], expected["width"][on][exact])  # metric: unmoved
    # the bins did turn: without the remap, (7 / 10) of the pixels would sit in the old bin
    stale = cv2.resize(maps["angle"], (nw, nh), interpolation=cv2.INTER_NEAREST)[on] == expected["angle"][on]
    assert stale.mean() < 0.6
    # the few-shot label pads with ignore (255), the RGB with the mean
    sr = augment.scale_rotate_sample({"rgb": np.zeros(shape + (3,), np.uint8),
                                      "fss_label": np.ones(shape, np.uint8)}, 1.0, 10.0)
    assert sr["fss_label"][0, 0] == augment.IGNORE_LABEL and tuple(sr["rgb"][0, 0]) == (124, 116, 104)


@pytest.mark.parametrize("scale", [0.8, 1.25])
def test_support_scale_zooms_the_view(scale):
    """The support's scale draw changes the object's size in the view (area x scale^2), as upstream's
    scale-then-fixed-crop does; a scaled-down frame is padded, not stretched back."""
    shape = (60, 90)
    mask = np.zeros(shape, np.uint8)
    mask[24:36, 39:51] = 1
    rgb = np.full(shape + (3,), 50, np.uint8)
    areas = {}
    for s in (1.0, scale):
        _, out = augment.augment_support(rgb, mask, 30, np.random.default_rng(0), scale_range=(s, s), rotate_deg=0.0)
        areas[s] = out.sum()
    assert areas[scale] / areas[1.0] == pytest.approx(scale ** 2, rel=0.15)


def test_query_scale_rotate_only_when_asked(ds):
    plain = EpisodeSampler(ds, EpisodeSpec("train", 2, 33, seed=4))
    turned = EpisodeSampler(ds, EpisodeSpec("train", 2, 33, seed=4, query_scale_rotate=True))
    a, b = plain.batch(0, 0), turned.batch(0, 0)
    assert not np.array_equal(a["query_rgb"], b["query_rgb"])
    assert np.array_equal(a["frame"], b["frame"]) and np.array_equal(a["target_id"], b["target_id"])
    # evaluation views stay deterministic either way
    ev = dict(augment=False, seed=4, min_support_frames=1)
    x = EpisodeSampler(ds, EpisodeSpec("test_seen", 2, 33, **ev)).batch(0, 0)
    y = EpisodeSampler(ds, EpisodeSpec("test_seen", 2, 33, query_scale_rotate=True, **ev)).batch(0, 0)
    for k in x:
        np.testing.assert_array_equal(x[k], y[k])


def test_real_offline_dataset_episode(fixture_root, tmp_path):
    from fsg_jax.data.convert import ConvertParams, convert
    from fsg_jax.data.dataset import OfflineDataset

    root, _ = fixture_root
    out = str(tmp_path / "offline")
    convert(root, out, params=ConvertParams(min_class_pixels=1), progress=False)
    ds = OfflineDataset(out)
    spec = EpisodeSpec("train", 1, 33, shots=5, min_support_frames=1, depth_span_mm=20)
    sp = EpisodeSampler(ds, spec)
    b = sp.batch(0, 0)
    assert b["supports"].shape == (1, 5, 33, 33, 3)
    assert b["target_id"][0] in (3, 7)
    assert b["query_depth_mm"].max() > 0


def _edgy_frame(rng: np.random.Generator, shape: tuple[int, int]) -> dict:
    """A query-like sample with sharp edges everywhere (where a misplaced warp coordinate would show): RGB
    noise with saturated stripes, uint16 depth, grasp maps (bins and radians), the few-shot label and the
    target mask 'keep'."""
    h, w = shape
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    rgb[::7] = 255
    owner = np.zeros(shape, np.uint8)
    owner[h // 4:h // 2, w // 5:w // 2] = 3
    owner[h // 2:3 * h // 4, w // 2:4 * w // 5] = 5
    return {"rgb": rgb, "depth": rng.integers(0, 1500, shape).astype(np.uint16), "owner": owner,
            "angle": np.where(owner > 0, rng.integers(0, 18, shape), 0).astype(np.uint8),
            "width": np.where(owner > 0, rng.integers(0, 15, shape), 0).astype(np.uint8),
            "angle_rad": np.where(owner > 0, rng.uniform(-1.5, 1.5, shape), 0).astype(np.float32),
            "fss_label": (owner == 3).view(np.uint8).copy(), "keep": (owner == 3).view(np.uint8).copy()}


def test_windowed_warp_is_the_whole_warps_window():
    """`scale_rotate_image` over a region (the warp's translation shifted) gives exactly the whole warp's
    pixels there, linear and nearest, over random scales, angles and regions."""
    rng = np.random.default_rng(0)
    frame = _edgy_frame(rng, (90, 160))
    for _ in range(60):
        scale, angle = float(rng.uniform(0.8, 1.25)), float(rng.uniform(-10, 10))
        geometry = augment.scale_rotate_geometry((90, 160), scale, angle)
        nh, nw = geometry[:2]
        r0, c0 = int(rng.integers(0, nh - 1)), int(rng.integers(0, nw - 1))
        r1, c1 = int(rng.integers(r0 + 1, nh + 1)), int(rng.integers(c0 + 1, nw + 1))
        for k in ("rgb", "depth", "owner"):
            whole = augment.scale_rotate_image(frame[k], k, geometry, angle)
            part = augment.scale_rotate_image(frame[k], k, geometry, angle, (r0, r1, c0, c1))
            np.testing.assert_array_equal(part, whole[r0:r1, c0:c1])


def _whole_frame_crop(sample, keep, crop, rng, scale_angle, blur, flip_axes):
    """The training crop made on whole frames, step by step (what `augment.augmented_crop` shortcuts)."""
    s = augment.scale_rotate_sample(sample, *scale_angle) if scale_angle is not None else dict(sample)
    if blur:
        s["rgb"] = augment.blur_rgb(s["rgb"])
    for axis in flip_axes:
        s = augment.flip_sample(s, axis)
    s = augment.pad_to(s, crop, crop)
    top, left = augment.crop_window(s["rgb"].shape, s[keep] > 0 if keep else None, (crop, crop), rng)
    return augment.crop_sample(s, top, left, (crop, crop))


@pytest.mark.parametrize("keep", ["keep", None])
def test_augmented_crop_is_the_whole_frame_chains_crop(keep):
    """The window-only training crop equals the crop of the whole-frame chain (scale / rotate, blur, flips,
    pad, the 85 % window), bit for bit, map by map, over random draws (scaled up and down, turned or not)."""
    rng = np.random.default_rng(1)
    frame = _edgy_frame(rng, (90, 160))
    for i in range(24):
        scale_angle = None if i % 6 == 5 else (float(rng.uniform(0.8, 1.25)), float(rng.uniform(-10, 10)) * (i % 2))
        blur, flip_axes = bool(rng.random() < 0.5), tuple(a for a in (1, 0) if rng.random() < 0.5)
        seed = int(rng.integers(1 << 30))
        got = augment.augmented_crop(frame, keep, 90, np.random.default_rng(seed), scale_angle, blur, flip_axes)
        want = _whole_frame_crop(frame, keep, 90, np.random.default_rng(seed), scale_angle, blur, flip_axes)
        assert sorted(got) == sorted(want)
        for k in want:
            assert got[k].dtype == want[k].dtype, k
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"{k}, draw {i}")
