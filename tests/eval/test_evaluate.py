"""The evaluation loop on hand-built frames whose answers are known, with stub runners (fixed maps)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fsg_jax.data.episodes import InMemoryDataset
from fsg_jax.eval import evaluate as ev
from fsg_jax.data.decode import argmax_pixel
from fsg_jax.testing.frames import CENTRES, two_object_frame

S = 64  # frame and model view are both 64 x 64: the view geometry is the identity
FX = 500.0  # with depth 500 mm: 1 mm of width = 1 px, jaw = 0.02 m * 500 / 0.5 m = 20 px
TARGET_C, OTHER_C = CENTRES  # GT grasp centres of the target (class 1, opening 30 px horizontal) and class 2


def frame(i: int) -> dict:
    return two_object_frame(i, S, FX, 500)


@pytest.fixture(scope="module")
def ds():
    return InMemoryDataset({"test_similar": [frame(i) for i in range(3)]}, min_class_pixels=100)


SPEC = ev.EvalSpec(split="test_similar", episodes=3, image_size=S, shots=2, batch_size=2, classes=(1,),
                   asgnet_seeds=False)


class StubRunner:
    """Fixed maps: a score peak at (u, v), a constant angle and width; the few-shot mask = `fss_mask`."""

    def __init__(self, u, v, theta, width_mm, fss_mask=None):
        self.calls = 0
        score = np.zeros((S, S), np.float32)
        score[v, u] = 1.0
        self.maps = {"score": score, "angle_rad": np.full((S, S), theta, np.float32),
                     "width_mm": np.full((S, S), width_mm, np.float32)}
        if fss_mask is not None:
            self.maps["fss_mask"] = fss_mask

    def __call__(self, batch):
        self.calls += 1
        b = batch["query_rgb"].shape[0]
        assert b == SPEC.batch_size and batch["supports"].shape[1] == SPEC.shots
        return {k: np.repeat(v[None], b, 0) for k, v in self.maps.items()}


def accuracies(summary):
    return {m: summary["accuracy"][m]["accuracy"] for m in ("A_Sem", "A_SemGR", "A_AgnGR")}


def test_perfect_prediction(ds):
    s = ev.evaluate(ds, StubRunner(*TARGET_C, 0.0, 30.0), SPEC, progress=False)
    assert s["n"] == 3 and all(r["target_id"] == 1 for r in s["records"])
    assert accuracies(s) == {"A_Sem": 1.0, "A_SemGR": 1.0, "A_AgnGR": 1.0}
    r = s["records"][0]
    assert r["max_iou_target"] == pytest.approx(1.0)
    assert (r["grasp"]["x"], r["grasp"]["y"]) == TARGET_C
    assert r["grasp"]["width_px"] == pytest.approx(30.0) and r["grasp"]["jaw_px"] == pytest.approx(20.0)
    assert r["grasp"]["point_m"] == pytest.approx([(20 - 32) * 0.5 / FX, (20 - 32) * 0.5 / FX, 0.5])
    assert s["random_object_A_Sem"] == pytest.approx(0.5)  # two objects in every frame


def test_wrong_object(ds):
    s = ev.evaluate(ds, StubRunner(*OTHER_C, 0.0, 30.0), SPEC, progress=False)
    assert accuracies(s) == {"A_Sem": 0.0, "A_SemGR": 0.0, "A_AgnGR": 1.0}


def test_forty_degree_error(ds):
    s = ev.evaluate(ds, StubRunner(*TARGET_C, np.deg2rad(40.0), 30.0), SPEC, progress=False)
    assert accuracies(s) == {"A_Sem": 0.0, "A_SemGR": 0.0, "A_AgnGR": 0.0}
    assert s["records"][0]["max_iou_target"] == 0.0
    # right place, 40 deg off: the location-only reading hits where the literal one misses
    assert s["accuracy"]["A_Loc"]["accuracy"] == 1.0 and s["unscorable"] == 0


def test_unscorable_episodes_are_counted_and_excluded_on_request():
    """Frame 1 keeps only the other object's rect: its episode (target 1) is unscorable. A perfect grasp then
    scores 2 / 3 on the semantic metrics with 'fail', 2 / 2 with 'exclude'; A_AgnGR is 2 / 3 either way (the
    other object's rect is not where the grasp is)."""
    frames = [frame(i) for i in range(3)]
    frames[1]["rects"] = frames[1]["rects"][1:]
    data = InMemoryDataset({"test_similar": frames}, min_class_pixels=100)
    for rule, n_sem in (("fail", 3), ("exclude", 2)):
        spec = ev.EvalSpec(**{**SPEC.__dict__, "unscorable": rule})
        s = ev.evaluate(data, StubRunner(*TARGET_C, 0.0, 30.0), spec, progress=False)
        assert s["unscorable"] == 1 and s["accuracy"]["unscorable"] == 1 and s["accuracy"]["episodes"] == 3
        for metric in ("A_Sem", "A_Loc", "A_SemGR"):
            assert (s["accuracy"][metric]["correct"], s["accuracy"][metric]["n"]) == (2, n_sem)
        assert (s["accuracy"]["A_AgnGR"]["correct"], s["accuracy"]["A_AgnGR"]["n"]) == (2, 3)
        assert [r["scorable"] for r in s["records"]] == [r["frame"] != 1 for r in s["records"]]


def test_shifted_grasp_locates_but_misses(ds):
    # 20 px along the opening: overlap 10 x 20 px of two 30 x 20 rects -> IoU ~ 10/50 = 0.2 (in (0, 0.25])
    s = ev.evaluate(ds, StubRunner(TARGET_C[0] + 20, TARGET_C[1], 0.0, 30.0), SPEC, progress=False)
    iou = s["records"][0]["max_iou_target"]
    assert 0.15 < iou < 0.25
    assert accuracies(s) == {"A_Sem": 1.0, "A_SemGR": 0.0, "A_AgnGR": 0.0}


def test_fss_iou_and_resume(ds, tmp_path):
    half = np.zeros((S, S), bool)
    half[10:31, 5:20] = True  # 15 of the target's 31 columns, nothing else
    runner = StubRunner(*TARGET_C, 0.0, 30.0, fss_mask=half)
    spec2 = ev.EvalSpec(**{**SPEC.__dict__, "episodes": 2})
    s = ev.evaluate(ds, runner, spec2, out_dir=str(tmp_path), row="stub", progress=False)
    assert runner.calls == 1 and s["n"] == 2
    assert s["fss"]["class_iou"]["1"] == pytest.approx(15 / 31)
    lines = (tmp_path / "stub__test_similar.jsonl").read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["sem_gr"] is True
    s3 = ev.evaluate(ds, runner, SPEC, out_dir=str(tmp_path), row="stub", progress=False)
    assert runner.calls == 2 and s3["n"] == 3  # only episode 2 was run again
    assert s3["fss"]["miou"] == pytest.approx(15 / 31)
    assert s3["fss"]["fb_iou"] == pytest.approx(0.5 * (15 / 31 + (S * S - 21 * 31) / (S * S - 21 * 15)))


def test_view_geometry_round_trip():
    g = ev.ViewGeometry.of_frame((180, 320), 65)
    assert (g.top, g.left, g.crop) == (0, 70, 180)
    x, y = g.to_frame(32, 32)  # the view's centre pixel maps to the crop's centre
    assert x == pytest.approx(70 + 89.5) and y == pytest.approx(89.5)
    assert g.to_frame(-0.5, -0.5) == pytest.approx((70 - 0.5, -0.5))  # view corner = crop corner


def test_argmax_skips_missing_depth():
    score = np.zeros((4, 4))
    score[0, 0], score[2, 3] = 5.0, 1.0
    valid = np.ones((4, 4), bool)
    valid[0, 0] = False
    assert argmax_pixel(score, valid) == (3, 2)
    assert argmax_pixel(score, np.zeros((4, 4), bool)) == (0, 0)  # no valid pixel: all of them


def test_mask_score_restricts_and_falls_back():
    import jax.numpy as jnp

    q = jnp.array([[[1.0, 5.0], [2.0, 3.0]], [[1.0, 5.0], [2.0, 3.0]]])
    logits = jnp.zeros((2, 2, 2, 2))
    logits = logits.at[0, 1, 0, 1].set(4.0)  # image 0: mask = pixel (1, 0) only
    logits = logits.at[1, :, :, 1].set(jnp.array([[-3.0, -1.0], [-2.0, -4.0]]))  # image 1: empty mask
    from fsg_jax.inference import mask_score

    score, fg, mask = mask_score(jnp, q, logits)
    score = np.asarray(score)
    assert np.isneginf(score[0]).sum() == 3 and score[0, 1, 0] == 2.0
    assert argmax_pixel(score[0]) == (0, 1)
    assert not np.asarray(mask[1]).any()
    assert np.allclose(score[1], np.asarray(q[1] * fg[1]))
    assert argmax_pixel(score[1]) == (1, 0)  # 5 * sigmoid(-1) beats 3 * sigmoid(-4) and 2 * sigmoid(-2)
    assert math.isclose(float(fg[1, 0, 1]), 1 / (1 + math.exp(1.0)), rel_tol=1e-6)


def test_border_is_excluded_like_upstream_peak_picking():
    assert ev.upstream_border_px(721) == 20 and ev.upstream_border_px(65) == 2 and ev.upstream_border_px(17) == 1
    score = np.zeros((S, S), np.float32)
    score[1, 30], score[S - 2, 5], score[10, 12] = 9.0, 8.0, 1.0  # the two border peaks are skipped
    maps = {"score": score, "angle_rad": np.zeros((S, S)), "width_mm": np.full((S, S), 30.0)}
    g = ev.decode_grasp(maps, ev.ViewGeometry.of_frame((S, S), S), np.full((S, S), 500.0), frame(0)["camK"],
                        np.full((S, S), 500.0), border_px=2)
    assert (g["u"], g["v"]) == (12, 10)
    g0 = ev.decode_grasp(maps, ev.ViewGeometry.of_frame((S, S), S), np.full((S, S), 500.0), frame(0)["camK"],
                         np.full((S, S), 500.0), border_px=0)
    assert (g0["u"], g0["v"]) == (30, 1)


# ------------------------------------------------------------------------------------------------------
# evaluation views hold the target (query and supports), GT rects in the view's coordinates


def _wide_frame(i: int, box: tuple[int, int, int, int]) -> dict:
    """A 40 x 100 frame whose target (class 1) fills rows r0:r1, columns c0:c1; one GT rect at its centre."""
    r0, r1, c0, c1 = box
    label = np.zeros((40, 100), np.uint8)
    label[r0:r1, c0:c1] = 2
    rgb = np.full((40, 100, 3), 90, np.uint8)
    rgb[label == 2] = (200, 40, 40)
    cx, cy = (c0 + c1 - 1) / 2, (r0 + r1 - 1) / 2
    rects = np.array([[cx, cy, cx + 4, cy, 6, 0.1, 1], [50, 20, 54, 20, 6, 0.1, 7]], np.float32)
    z = np.zeros((40, 100), np.uint8)
    return {"rgb": rgb, "depth": np.full((40, 100), 500, np.uint16), "label": label, "owner": z, "angle": z,
            "width": z, "rects": rects, "object_ids": np.array([1], np.int32),
            "object_pixels": np.array([(label == 2).sum()], np.int32),
            "camK": np.array([[FX, 0, 50], [0, FX, 20], [0, 0, 1]]), "scene_id": 1, "ann_id": i}


BORDER_BOXES = {"left": (10, 20, 0, 8), "right": (12, 30, 93, 100), "top": (0, 6, 70, 80),
                "bottom": (30, 40, 5, 15), "corner": (34, 40, 96, 100)}


@pytest.mark.parametrize("where", sorted(BORDER_BOXES))
def test_view_window_holds_a_target_touching_the_border(where):
    from fsg_jax.data.augment import augment_query, augment_support

    r0, r1, c0, c1 = BORDER_BOXES[where]
    ex = _wide_frame(0, BORDER_BOXES[where])
    mask = ex["label"] == 2
    g = ev.ViewGeometry.of_frame((40, 100), 40, None, mask)
    assert g.crop == 40 and g.top == 0 and g.left <= c0 and c1 <= g.left + 40 and 0 <= g.left <= 60
    q = augment_query({"rgb": ex["rgb"], "depth": ex["depth"], "fss_label": mask.astype(np.uint8)}, mask, 40, 40,
                      None)
    assert q["fss_label"].sum() == mask.sum()  # the whole mask, at the window the scoring uses
    rgb, m = augment_support(ex["rgb"], mask.astype(np.uint8), 40, None)
    assert m.sum() == mask.sum() and (rgb[m > 0] == (200, 40, 40)).all()


def test_view_window_hand_cases():
    from fsg_jax.data.augment import view_window

    mask = np.zeros((40, 100), bool)
    assert view_window((40, 100), None, 40) == (0, 30, 40)  # centred
    mask[5:9, 2:6] = True
    assert view_window((40, 100), mask, 40) == (0, 2, 40)  # the centred window moved left just enough
    mask[:] = False
    mask[10:12, 40:60] = True
    assert view_window((40, 100), mask, 40) == (0, 30, 40)  # already inside: the centred one
    mask[10:12, 10:70] = True  # 60 columns: the window grows to 60 (padded to 60 rows)
    assert view_window((40, 100), mask, 40) == (0, 10, 60)
    assert view_window((40, 100), None, 41) == (0, 29, 41)  # 721-style crop of a 720-row frame: padded


def test_support_view_never_empty_for_a_tiny_mask():
    from fsg_jax.data.augment import augment_support

    mask = np.zeros((40, 100), np.uint8)
    mask[21, 97] = 1  # one pixel at the right border: a nearest 40 -> 8 resize can miss it
    _, m = augment_support(np.zeros((40, 100, 3), np.uint8), mask, 8, None)
    assert m.sum() >= 1 and m[:, -1].any()


def test_rects_mapped_into_view_coordinates():
    g = ev.ViewGeometry(top=0, left=30, crop=40, size=20)  # s = 2
    rects = np.array([[40.5, 10.5, 44.5, 10.5, 6, 0.1, 1],  # inside
                      [10.0, 10.0, 14.0, 10.0, 6, 0.1, 2]])  # centre left of the window: dropped
    v = g.rects_to_view(rects)
    assert v.shape == (1, 7)
    assert v[0, :5] == pytest.approx([(40.5 - 30 + 0.5) / 2 - 0.5, (10.5 + 0.5) / 2 - 0.5, (44.5 - 30 + 0.5) / 2 - 0.5,
                                      (10.5 + 0.5) / 2 - 0.5, 3.0])
    assert g.to_frame(v[0, 0], v[0, 1]) == pytest.approx((40.5, 10.5))  # the inverse of to_frame
    w = g.rects_to_view(rects, resize=False)
    assert w[0, :5] == pytest.approx([10.5, 10.5, 14.5, 10.5, 6.0]) and w[0, 6] == 1


def test_episode_scores_a_border_target_in_its_view():
    """The target touches the left border, outside the centred window: the view moves onto it, the record's
    grasp at the view's pixel maps back onto the target's GT rect, and the other object's rect (outside
    the view) is dropped."""
    box = BORDER_BOXES["left"]
    frames = [_wide_frame(i, box) for i in range(3)]
    ds2 = InMemoryDataset({"test_similar": frames}, min_class_pixels=10)
    spec = ev.EvalSpec(split="test_similar", episodes=1, image_size=40, shots=2, batch_size=1, classes=(1,),
                       asgnet_seeds=False)
    item = ev.episode_item(ev.eval_sampler(ds2, spec), 0)
    assert item["fss_label"].sum() == (frames[0]["label"] == 2).sum()
    assert (item["support_masks"].reshape(2, -1).sum(1) == (frames[0]["label"] == 2).sum()).all()
    score = np.zeros((40, 40), np.float32)
    score[14, 3] = 1.0  # the GT rect's centre (3.5, 14.5) rounded down, in a view whose left is 0
    maps = {"score": score, "angle_rad": np.zeros((40, 40), np.float32), "width_mm": np.full((40, 40), 8.0, np.float32)}
    rec = ev.episode_record(0, item, maps, frames[int(item["frame"])], spec)
    assert rec["view"] == [0, 0, 40]
    assert (rec["grasp"]["x"], rec["grasp"]["y"]) == (3.0, 14.0)
    assert rec["sem_gr"] is True and rec["max_iou_target"] > 0.25
    assert rec["max_iou_any"] == rec["max_iou_target"]  # object 7's rect at x = 50 lies outside the view
