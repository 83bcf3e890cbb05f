"""Runners of the evaluation: a batch of episode items (numpy, model view) -> per-pixel maps (numpy).

A model runner is `Predictor.maps` (`fsg_jax.inference`: the device program of each model kind,
fsgnet / backbone_fss / ggcnn_fss / grconvnet_fss / fss, with the programs `fsg-jax predict` and the simulated
trials use); the oracle gives the episode's ground truth as maps.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import jax.numpy as jnp
import numpy as np

from fsg_jax.data.bins import NUM_ANGLE_BINS, NUM_WIDTH_BINS, angle_bin_centres, width_bin_centres_mm
from fsg_jax.inference import Predictor, plain_program

# A runner gets the stacked episode items (query_rgb, query_depth_mm, supports, support_masks, seeds, and the
# sampler's targets fss_label / grasp / angle / width / quality, which only oracle runners may use) and returns
Runner = Callable[[dict], dict]  # maps: 'score', 'angle_rad', 'width_mm' or 'width_px' (the Width head's unit)
# (+ 'fss_fg', 'fss_mask', 'quality')


def make_runner(kind: str, models: Mapping[str, Any], variables: Mapping[str, Any]) -> Runner:
    """The runner of `kind` over modules {'fss', 'backbone', 'angle', 'width', 'quality', 'ggcnn' |
    'grconvnet'} (only those the kind needs) with their variables (``{collection: {module: ...}}``): the
    maps of a `Predictor` with the evaluation's programs (`plain_program`)."""
    return Predictor(models, variables, kind=kind, program=plain_program).maps


def oracle_runner(batch: dict) -> dict:
    """The GT maps of the episode as predictions (a check of the evaluation path and an upper bound at the
    model view's resolution): score = the target's Quality target, angle / width = centres of the GT bins,
    few-shot mask = the GT target mask."""
    # the centres the model runners decode to (float32, computed as on the device)
    centres_a = np.asarray(angle_bin_centres(NUM_ANGLE_BINS, xp=jnp))
    centres_w = np.asarray(width_bin_centres_mm(NUM_WIDTH_BINS, xp=jnp))
    label = np.asarray(batch["fss_label"])
    return {"score": np.asarray(batch["quality"], np.float32), "angle_rad": centres_a[np.asarray(batch["angle"])],
            "width_mm": centres_w[np.clip(np.asarray(batch["width"]), 0, NUM_WIDTH_BINS - 1)],
            "fss_mask": label == 1, "fss_fg": (label == 1).astype(np.float32)}
