"""The evaluation loop on hand-built frames whose answers are known, with stub runners (fixed maps)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fsg_jax.data.episodes import InMemoryDataset
from fsg_jax.eval import evaluate as ev

S = 64  # frame and model view are both 64 x 64: the view geometry is the identity
FX = 500.0  # with depth 500 mm: 1 mm of width = 1 px, jaw = 0.02 m * 500 / 0.5 m = 20 px
TARGET_C = (20, 20)  # GT grasp centre of the target (class 1), opening 30 px horizontal
OTHER_C = (44, 44)  # GT grasp centre of the other object (class 2)


def frame(i: int) -> dict:
    label = np.zeros((S, S), np.uint8)
    label[10:31, 5:36] = 2  # class 1 (label = id + 1)
    label[34:55, 29:60] = 3  # class 2
    rgb = np.full((S, S, 3), 90, np.uint8)
    rgb[label == 2] = (200, 40, 40)
    rgb[label == 3] = (40, 200, 40)
    rects = np.array([[TARGET_C[0], TARGET_C[1], TARGET_C[0] + 15, TARGET_C[1], 20, 0.1, 1],
                      [OTHER_C[0], OTHER_C[1], OTHER_C[0] + 15, OTHER_C[1], 20, 0.1, 2]], np.float32)
    z = np.zeros((S, S), np.uint8)
    return {"rgb": rgb, "depth": np.full((S, S), 500, np.uint16), "label": label, "owner": z, "angle": z,
            "width": z, "rects": rects, "object_ids": np.array([1, 2], np.int32),
            "object_pixels": np.array([(label == 2).sum(), (label == 3).sum()], np.int32),
            "camK": np.array([[FX, 0, S / 2], [0, FX, S / 2], [0, 0, 1]]), "scene_id": 130, "ann_id": i}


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
    assert ev.argmax_pixel(score, valid) == (3, 2)
    assert ev.argmax_pixel(score, np.zeros((4, 4), bool)) == (0, 0)  # no valid pixel: all of them


def test_mask_score_restricts_and_falls_back():
    import jax.numpy as jnp

    q = jnp.array([[[1.0, 5.0], [2.0, 3.0]], [[1.0, 5.0], [2.0, 3.0]]])
    logits = jnp.zeros((2, 2, 2, 2))
    logits = logits.at[0, 1, 0, 1].set(4.0)  # image 0: mask = pixel (1, 0) only
    logits = logits.at[1, :, :, 1].set(jnp.array([[-3.0, -1.0], [-2.0, -4.0]]))  # image 1: empty mask
    from fsg_jax.eval.runners import mask_score

    score, fg, mask = mask_score(jnp, q, logits)
    score = np.asarray(score)
    assert np.isneginf(score[0]).sum() == 3 and score[0, 1, 0] == 2.0
    assert ev.argmax_pixel(score[0]) == (0, 1)
    assert not np.asarray(mask[1]).any()
    assert np.allclose(score[1], np.asarray(q[1] * fg[1]))
    assert ev.argmax_pixel(score[1]) == (1, 0)  # 5 * sigmoid(-1) beats 3 * sigmoid(-4) and 2 * sigmoid(-2)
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
