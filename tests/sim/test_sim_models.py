"""Trained models in the simulated trials: `ModelPolicy` decodes like the Table II evaluation, work dirs
load through `fsg_jax.eval.checkpoints.load_predictor`, and the policies run the protocol."""

from __future__ import annotations

import os
import sys

import types

import numpy as np
import pytest

pytest.importorskip("pybullet")

from fsg_jax import models  # noqa: E402
from fsg_jax.inference import Predictor  # noqa: E402
from fsg_jax.models import torch_import  # noqa: E402
from fsg_jax.sim import policies, protocol, trials  # noqa: E402
from fsg_jax.testing.random_variables import random_like  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import test_predict_cli  # noqa: E402

SIM_SIZE = (160, 90)  # rendered query (W, H): the view is its centred 90 px square


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """The tiny random FSG-Net work dir of tests/test_predict_cli.py (17 px view, prototype few-shot module)."""
    return test_predict_cli.workdir.__wrapped__(tmp_path_factory)


class PeakRunner:
    """Maps with the score's maximum at view pixel (u, v) and a higher spike on the view border."""

    def __init__(self, size: int, u: int, v: int):
        self.size, self.u, self.v, self.batches = size, u, v, []

    def __call__(self, batch):
        self.batches.append(batch)
        score = np.zeros((1, self.size, self.size), np.float32)
        score[0, self.v, self.u] = 1.0
        score[0, 0, self.size // 2] = 5.0  # excluded by the evaluation's border rule
        return {"score": score, "angle_rad": np.full_like(score, 0.3), "width_mm": np.full_like(score, 40.0)}


def scene(h=SIM_SIZE[1], w=SIM_SIZE[0], shots=5):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 400.0, np.float32)
    supports = rng.integers(0, 255, (shots, h, w, 3), dtype=np.uint8)
    masks = np.zeros((shots, h, w), np.uint8)
    masks[:, 30:60, 60:100] = 1
    return rgb, depth, supports, masks


def peak_predictor(size: int, u: int, v: int) -> Predictor:
    """A tiny FSG-Net Predictor (nothing compiled) whose maps are `PeakRunner`'s."""
    heads = {"filters": (2, 4, 8, 16, 32)}
    small = dict(fss_name="prototype_fss", fss={"filters": 8}, internal_size=27, backbone=heads, angle=heads, width=heads)
    fsg = models.build("fsgnet", **small)
    template, _ = torch_import.template("fsgnet", fsg)
    predictor = Predictor(fsg, random_like(template), image_size=size, uses_seeds=False)
    predictor.maps = PeakRunner(size, u, v)
    return predictor


def test_model_policy_maps_the_view_argmax_back_like_the_evaluation():
    size = 65
    predictor = peak_predictor(size, u=40, v=12)
    policy = policies.ModelPolicy(predictor, "fsgnet")
    rgb, depth, supports, masks = scene()
    camk = protocol.TrialConfig(resolution=SIM_SIZE).camk
    g = policy(rgb, depth, camk, supports, masks)
    s = 90 / size  # centred 90 px crop of the 160 px wide frame: left = 35; the border is 2 px (20 of 721)
    assert (g.u, g.v) == pytest.approx((35 + (40 + 0.5) * s - 0.5, (12 + 0.5) * s - 0.5))  # not the border spike
    assert g.theta == pytest.approx(0.3)
    assert g.width_px == pytest.approx(0.040 * camk[0, 0] / 0.4)  # 40 mm at the frame's 0.4 m depth
    b = predictor.maps.batches[0]
    assert b["query_rgb"].shape == (1, size, size, 3) and b["supports"].shape == (1, 5, size, size, 3)
    assert b["support_masks"].shape == (1, 5, size, size) and b["support_masks"].max() == 1
    assert not b["seeds"].any()  # no ASGNet seeds for a non-ASGNet few-shot module, as in the evaluation
    np.testing.assert_allclose(b["query_depth_mm"], 400.0)


def test_model_policy_rescales_the_crop_from_the_training_frames():
    predictor = types.SimpleNamespace(crop_size=640)
    assert policies.ModelPolicy(predictor, frame_width=1280).crop((90, 160)) == 80  # half the width
    assert policies.ModelPolicy(predictor, frame_width=None).crop((720, 1280)) == 640


def test_work_dir_policies_run_the_protocol(workdir):
    """A baseline from a work dir, through its Predictor, in one short trial (FSG-Net: tests/test_demo.py)."""
    for kind in ("backbone_fss",):
        policy = trials.make_policy(workdir, kind)
        assert isinstance(policy, policies.ModelPolicy) and policy.predictor.kind == kind
        assert policy.predictor.image_size == test_predict_cli.SIZE and not policy.predictor.uses_seeds
        r = trials.run_trials(policy, kind, trials=1, objects=2, num_classes=32, resolution=SIM_SIZE, strip_attempts=0,
                              progress=False)
        assert len(r["attempts"]) == 2
        for a in r["attempts"]:
            g = a["pixel_grasp"]
            assert 0 <= g["u"] < SIM_SIZE[0] and 0 <= g["v"] < SIM_SIZE[1] and -np.pi / 2 <= g["theta"] <= np.pi / 2
            assert g["width_px"] > 0 and a["outcome"] in ("semantic", "agnostic", "dropped", "miss")
            left = (SIM_SIZE[0] - SIM_SIZE[1]) / 2  # the grasp lies in the model's (centred square) view
            assert left - 1 <= g["u"] <= left + SIM_SIZE[1]


def test_work_dir_without_the_kinds_modules_is_a_clear_error(workdir):
    with pytest.raises(ValueError, match=r"missing \['ggcnn'\]"):
        trials.make_policy(workdir, "ggcnn_fss")
    with pytest.raises(ValueError, match="--model 'nope'"):
        trials.make_policy(workdir, "nope")
