"""Grasp policies for the simulated trials: a trained model, a ground-truth oracle and a random-object policy.

A policy is a callable

    policy(query_rgb (H,W,3) uint8, query_depth_mm (H,W) float, camk (3,3), supports (K,H,W,3) uint8,
           masks (K,H,W) {0,1}) -> PixelGrasp | None

(None = no grasp: the attempt counts as a miss). Policies with ``uses_truth = True`` also get
``truth=QueryTruth(...)`` (the query's instance masks; only the oracle and the random-object policy, which
are references, look at it). ``needs_supports = False`` lets the protocol skip rendering support sets.

* `OraclePolicy`: the target's ground-truth visible mask + `mask_antipodal_grasp` (an upper bound for
  "the right object, a sensible grasp"; it also exercises the physics in the tests).
* `RandomObjectPolicy`: the same rule on a uniformly random object of the scene (lower bound: A_SemGR
  ~ 1/N, A_AgnGR like the oracle's).
* `ModelPolicy`: a trained model (fsgnet, backbone_fss, ggcnn_fss, grconvnet_fss) from `fsg-jax train`
  work dirs, or FSG-Net from an orbax variables directory (`fsg-jax import-weights`), through its
  `Predictor`: the path `fsg-jax predict` and the Table II evaluation take from a frame to a grasp.

`model_policy(checkpoint, model)` builds it; JAX is imported only when one is built.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np

from fsg_jax.data.antipodal import FINGER_HEIGHT, FINGER_WIDTH, MAX_WIDTH_M
from fsg_jax.models import KINDS
from fsg_jax.sim.geometry import PixelGrasp

ORACLE_ANGLES = np.arange(18) * np.pi / 18 - np.pi / 2  # candidate closing directions, 10 deg apart


@dataclass
class QueryTruth:
    """Ground truth of a query image: instance label image (0 = none, i + 1 = object i) and the target index."""

    labels: np.ndarray  # (H, W) int
    target: int  # index into the scene's objects


def chord_half_lengths(mask: np.ndarray, u: int, v: int, d: np.ndarray, step: float = 0.5) -> tuple[float, float]:
    """Distances (px) from (u, v) to the mask's boundary along +d and -d."""
    h, w = mask.shape
    out = []
    for sign in (1.0, -1.0):
        s = 0.0
        while True:
            s_next = s + step
            uu, vv = int(round(u + sign * s_next * d[0])), int(round(v + sign * s_next * d[1]))
            if not (0 <= uu < w and 0 <= vv < h) or not mask[vv, uu]:
                break
            s = s_next
        out.append(s)
    return out[0], out[1]


def finger_spot_free(depth_mm: np.ndarray, fu: float, fv: float, d: np.ndarray, finger_px: float, height_px: float,
                     min_depth_m: float) -> bool:
    """Whether a finger's footprint (finger_px along d, height_px across it, centred at (fu, fv)) lies inside
    the image and everywhere deeper than `min_depth_m` (nothing there the fingertip would land on)."""
    h, w = depth_mm.shape
    n = np.array([d[1], -d[0]])
    a = np.linspace(-finger_px / 2, finger_px / 2, 3)
    b = np.linspace(-height_px / 2, height_px / 2, 5)
    pts = np.array([fu, fv]) + a[:, None, None] * d + b[None, :, None] * n
    cols, rows = np.round(pts[..., 0]).astype(int).ravel(), np.round(pts[..., 1]).astype(int).ravel()
    if cols.min() < 0 or rows.min() < 0 or cols.max() >= w or rows.max() >= h:
        return False
    z = depth_mm[rows, cols] / 1000.0
    return bool(np.all((z <= 0) | (z >= min_depth_m)))


def mask_antipodal_grasp(mask: np.ndarray, depth_mm: np.ndarray, camk: np.ndarray, margin_m: float = 0.005,
                         reach_m: float = 0.02) -> PixelGrasp | None:
    """A top-down grasp of one object from its visible mask: centre at the mask's most interior pixel (the
    distance-transform maximum), closing direction the narrowest chord through it (18 directions) whose
    width fits the gripper and whose two finger spots are free — their depth at least `reach_m` beyond the
    centre's, i.e. not on top of this or another object. Width = 2·(longer half-chord) + 2·margin."""
    mask = np.asarray(mask, bool) & (depth_mm > 0)
    if mask.sum() < 4:
        return None
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
    z_m = float(depth_mm[v, u]) / 1000.0
    px_per_m = camk[0, 0] / z_m
    finger_px = FINGER_WIDTH * px_per_m
    height_px = FINGER_HEIGHT * px_per_m
    best = None
    for theta in ORACLE_ANGLES:
        d = np.array([np.cos(theta), -np.sin(theta)])
        pos, neg = chord_half_lengths(mask, u, v, d)
        half_px = max(pos, neg) + 1.0 + margin_m * px_per_m
        width_m = 2 * half_px / px_per_m
        if width_m > MAX_WIDTH_M:
            continue
        free = all(finger_spot_free(depth_mm, u + sign * (half_px + finger_px / 2) * d[0],
                                    v + sign * (half_px + finger_px / 2) * d[1], d, finger_px, height_px, z_m + reach_m)
                   for sign in (1.0, -1.0))
        score = width_m + (0.0 if free else 1.0)  # a free narrow chord first, else the narrowest one
        if best is None or score < best[0]:
            best = (score, float(theta), 2 * half_px)
    if best is None:
        return None
    return PixelGrasp(float(u), float(v), best[1], width_px=best[2])


class OraclePolicy:
    """Ground-truth target mask + `mask_antipodal_grasp`."""

    uses_truth = True
    needs_supports = False
    name = "oracle"

    def __call__(self, query_rgb, query_depth_mm, camk, supports, masks, truth: QueryTruth) -> PixelGrasp | None:
        return mask_antipodal_grasp(truth.labels == truth.target + 1, query_depth_mm, camk)


class RandomObjectPolicy:
    """`mask_antipodal_grasp` on a uniformly random visible object (ignores the support set)."""

    uses_truth = True
    needs_supports = False
    name = "random"

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))

    def __call__(self, query_rgb, query_depth_mm, camk, supports, masks, truth: QueryTruth) -> PixelGrasp | None:
        visible = [int(i) for i in np.unique(truth.labels) if i > 0]
        if not visible:
            return None
        pick = visible[int(self.rng.integers(len(visible)))]
        return mask_antipodal_grasp(truth.labels == pick, query_depth_mm, camk)


# ---------------------------------------------------------------------------------------------------------
# the trained models

KINECT_FRAME_WIDTH = 1280  # GraspNet's (and `fsg-jax synth`'s default) frame width


def checkpoint_paths(checkpoint) -> list[str]:
    """One path, a list, or a comma-separated string -> existing paths (a clear error for a missing one)."""
    paths = [p for p in checkpoint.split(",") if p] if isinstance(checkpoint, str) else [os.fspath(p) for p in checkpoint]
    if not paths:
        raise ValueError("--checkpoint is empty: give a `fsg-jax train` work dir (or several, comma-separated)")
    for p in paths:
        if not os.path.exists(p):
            raise FileNotFoundError(f"{p} (--checkpoint) does not exist — a `fsg-jax train` work dir or an "
                                    "orbax variables directory is expected")
    return paths


class ModelPolicy:
    """A trained model through its `Predictor` (`fsg_jax.inference`): the evaluation's model view
    (the centred square crop, resized to the predictor's `image_size`; supports by `support_views`, ASGNet
    seeds on the host), the evaluation's programs and `decode_grasp` with its border, so a simulated attempt
    sees what a Table II episode sees, except that the frame is rendered live.

    `frame_width`: the width of the frames the model was trained on; the predictor's `crop_size` (in those
    frames' pixels) is rescaled to the rendered width (None: no rescaling)."""

    uses_truth = False
    needs_supports = True

    def __init__(self, predictor, name: str = "model", frame_width: int | None = None):
        self.predictor, self.name, self.frame_width = predictor, name, frame_width

    @classmethod
    def from_workdirs(cls, checkpoint, model: str = "fsgnet",
                      frame_width: int | None = KINECT_FRAME_WIDTH) -> "ModelPolicy":
        """`model`'s Predictor from work dirs exactly as `fsg-jax tables` loads a Table II row
        (`checkpoints.load_predictor`, later dirs override earlier ones)."""
        from fsg_jax.eval.checkpoints import load_predictor

        if model not in KINDS:
            raise ValueError(f"--model {model!r}: a model kind is one of {', '.join(KINDS)}")
        return cls(load_predictor(checkpoint_paths(checkpoint), model), model, frame_width)

    @classmethod
    def from_variables(cls, checkpoint, model_config: dict | None = None, variables=None) -> "ModelPolicy":
        """FSG-Net from an orbax variables directory (`fsg-jax import-weights`, `checkpoints.load_imported_predictor`);
        no model view is recorded there, so the view is the rendered frame's centred square, unresized."""
        from fsg_jax.eval.checkpoints import load_imported_predictor

        (path,) = checkpoint_paths(checkpoint)[:1]
        return cls(load_imported_predictor(path, model_config, variables), "fsgnet", None)

    def crop(self, shape: tuple[int, int]) -> int | None:
        """The view's crop side in the rendered frame (the predictor's crop_size rescaled by `frame_width`)."""
        crop = self.predictor.crop_size
        if crop is not None and self.frame_width:
            crop = max(1, int(round(crop * shape[1] / self.frame_width)))
        return crop

    def __call__(self, query_rgb, query_depth_mm, camk, supports, masks) -> PixelGrasp:
        depth = np.asarray(query_depth_mm, np.float32)
        crop = self.crop(depth.shape)
        size = self.predictor.view_size(depth.shape, crop)
        views, view_masks = self.predictor.support_views(np.asarray(supports), np.asarray(masks), size)
        g, _ = self.predictor.grasp(np.asarray(query_rgb), depth, views, view_masks, camk, crop)
        return PixelGrasp(float(g["x"]), float(g["y"]), float(g["theta"]), width_px=float(g["width_px"]))


def model_policy(checkpoint, model: str = "fsgnet", frame_width: int | None = KINECT_FRAME_WIDTH,
                 model_config: dict | None = None) -> ModelPolicy:
    """A policy for `--model` from `--checkpoint`: work dirs (every model kind), or an orbax FSG-Net
    variables directory (fsgnet only)."""
    from fsg_jax.eval.checkpoints import is_workdir

    paths = checkpoint_paths(checkpoint)
    if all(is_workdir(p) for p in paths):
        return ModelPolicy.from_workdirs(paths, model, frame_width)
    if model != "fsgnet" or len(paths) != 1:
        raise ValueError(f"--checkpoint {','.join(paths)}: --model {model} needs `fsg-jax train` work dirs (with best/ or "
                         "ckpt/); only fsgnet also runs from a single orbax variables directory")
    return ModelPolicy.from_variables(paths[0], model_config)
