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
* `RunnerPolicy`: a trained model (fsgnet, backbone_fss, ggcnn_fss, grconvnet_fss) from `fsg-jax train`
  work dirs, through the rectangle evaluation's own code (`fsg_jax.eval.checkpoints.load_modules`,
  `make_runner`, the deterministic model view and `decode_grasp`), so a simulated attempt and a Table II
  episode decode a grasp the same way;
* `PredictorPolicy`: FSG-Net from an orbax variables directory (`fsg-jax import-weights`) through
  `fsg_jax.inference.Predictor`.

`model_policy(checkpoint, model)` picks one of the two; JAX is imported only when one is built.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from fsg_jax.data.antipodal import FINGER_HEIGHT, FINGER_WIDTH, MAX_WIDTH_M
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
    import cv2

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


class RunnerPolicy:
    """A model through the rectangle evaluation's own code path (`fsg_jax.eval.evaluate`): the jitted
    `make_runner` of its kind, the evaluation's deterministic model view (centred square crop, resized to
    `spec.image_size`; supports by `augment_support`, ASGNet seeds by `place_seed_points` when
    `spec.asgnet_seeds`), and `decode_grasp` with the evaluation's border exclusion (`spec.border`). So a
    simulated attempt sees exactly what a Table II episode sees, except that the frame is rendered live.

    `frame_width`: the width of the frames the model was trained on; `spec.crop_size` (in those frames'
    pixels) is rescaled to the rendered width (None: no crop size, min(H, W) as in the evaluation)."""

    uses_truth = False
    needs_supports = True

    def __init__(self, runner, spec, name: str = "model", frame_width: int | None = None):
        self.runner, self.spec, self.name = runner, spec, name
        self.frame_width = frame_width

    @classmethod
    def from_workdirs(cls, checkpoint, model: str = "fsgnet", frame_width: int | None = KINECT_FRAME_WIDTH) -> "RunnerPolicy":
        """Load `model`'s modules from work dirs exactly as `fsg-jax tables` loads a Table II row
        (`checkpoints.load_modules`, later dirs override earlier ones) and build its runner."""
        from fsg_jax.eval.checkpoints import load_modules
        from fsg_jax.eval.runners import KINDS, MODULES_OF_KIND, make_runner

        if model not in KINDS:
            raise ValueError(f"--model {model!r}: a model kind is one of {', '.join(KINDS)}")
        paths = checkpoint_paths(checkpoint)
        models, variables, meta = load_modules(paths, MODULES_OF_KIND[model])
        return cls(make_runner(model, models, variables), view_spec(meta, paths), model, frame_width)

    def view(self, shape: tuple[int, int]):
        from fsg_jax.eval.evaluate import ViewGeometry

        h, w = shape
        crop = self.spec.crop_size
        if crop is not None and self.frame_width:
            crop = max(1, int(round(crop * w / self.frame_width)))
        return ViewGeometry.of_frame((h, w), self.spec.image_size, crop)

    def batch(self, query_rgb, query_depth_mm, supports, masks, geom) -> dict:
        """The runner's inputs (batch of one), built like `EpisodeSampler.make_item` without augmentation."""
        from fsg_jax.data import augment
        from fsg_jax.data.seeds import feature_grid_size, place_seed_points

        size = self.spec.image_size
        q = augment.augment_query({"rgb": np.asarray(query_rgb), "depth": np.asarray(query_depth_mm, np.float32)}, None,
                                  geom.crop, size, None)
        views = [augment.augment_support(r, m, size, None) for r, m in zip(supports, masks)]
        s_mask = np.stack([v[1] for v in views])
        if self.spec.asgnet_seeds:
            seeds = np.stack([place_seed_points(m, feature_grid_size(size), self.spec.max_sp) for m in s_mask])
        else:
            seeds = np.zeros((len(views), self.spec.max_sp, 2), np.int32)
        return {"query_rgb": q["rgb"][None].astype(np.uint8), "query_depth_mm": q["depth"][None].astype(np.float32),
                "supports": np.stack([v[0] for v in views])[None], "support_masks": s_mask[None],
                "seeds": seeds[None].astype(np.int32)}

    def __call__(self, query_rgb, query_depth_mm, camk, supports, masks) -> PixelGrasp:
        from fsg_jax.eval.evaluate import decode_grasp

        depth = np.asarray(query_depth_mm, np.float32)
        geom = self.view(depth.shape)
        b = self.batch(query_rgb, depth, np.asarray(supports), np.asarray(masks), geom)
        maps = {k: np.asarray(v)[0] for k, v in self.runner(b).items()}
        g = decode_grasp(maps, geom, depth, camk, b["query_depth_mm"][0], self.spec.border)
        return PixelGrasp(float(g["x"]), float(g["y"]), float(g["theta"]), width_px=float(g["width_px"]))


def view_spec(meta: dict, paths=()):
    """The evaluation's `EvalSpec` view settings from work-dir meta (as `fsg_jax.eval.run_tables` builds them)."""
    from fsg_jax.eval.evaluate import EvalSpec

    data = meta.get("data") or {}
    if not data.get("image_size"):
        raise ValueError(f"{list(paths)}: the work dirs' config.json has no data.image_size (the model's input side)")
    return EvalSpec(split="sim", image_size=int(data["image_size"]), crop_size=data.get("crop_size"),
                    shots=int(data.get("shots", 5)), max_sp=int(data.get("max_sp", 5)),
                    asgnet_seeds=(meta.get("model") or {}).get("fss_name", "asgnet") == "asgnet")


class PredictorPolicy:
    """FSG-Net from an orbax variables directory (`fsg-jax import-weights` layout, e.g. converted upstream
    weights) through `fsg_jax.inference.Predictor` on the full rendered image; `model_config` = the
    `models.build('fsgnet', ...)` overrides (or a `config.json` with a 'model' section next to the weights)."""

    uses_truth = False
    needs_supports = True
    name = "fsgnet"

    def __init__(self, checkpoint, model_config: dict | None = None, variables=None):
        from fsg_jax.inference import Predictor

        if variables is None:
            from fsg_jax.models.import_cli import load_variables
            from fsg_jax.train.checkpoint import read_workdir_config

            (path,) = checkpoint_paths(checkpoint)[:1]
            found = dict((read_workdir_config(path) or {}).get("model") or {})
            variables = load_variables(path)
            model_config = {**found, **(model_config or {})}
        cfg = {k: v for k, v in dict(model_config or {}).items() if k != "name"}
        self.predictor = Predictor.from_config({"name": "fsgnet", **cfg}, variables, batch_size=1)
        self._codes: dict = {}

    def _code(self, supports, masks):
        from fsg_jax.data.seeds import feature_grid_size, place_seed_points_batch

        key = (supports.shape, hash(supports.tobytes()), hash(np.asarray(masks, np.uint8).tobytes()))
        if key not in self._codes:
            h, w = masks.shape[1:]
            seeds = place_seed_points_batch(np.asarray(masks), (feature_grid_size(h), feature_grid_size(w)))
            self._codes = {key: self.predictor.encode_support(supports, masks, seeds)}  # keep one: the current target
        return self._codes[key]

    def __call__(self, query_rgb, query_depth_mm, camk, supports, masks) -> PixelGrasp | None:
        code = self._code(np.asarray(supports), np.asarray(masks))
        out = self.predictor.predict(np.asarray(query_rgb)[None], np.asarray(query_depth_mm, np.float32)[None], code, camk)
        g = {k: np.asarray(v)[0] for k, v in out["grasp"].items()}
        return PixelGrasp(float(g["u"]), float(g["v"]), float(g["angle_rad"]), width_m=float(g["width_mm"]) / 1000.0)


def is_workdir(path: str) -> bool:
    """Whether `path` is a `fsg-jax train` work dir (best/ or ckpt/ with a saved step)."""
    from fsg_jax.train.checkpoint import find_module_checkpoint

    return find_module_checkpoint(path)[0] == "workdir"


def model_policy(checkpoint, model: str = "fsgnet", frame_width: int | None = KINECT_FRAME_WIDTH,
                 model_config: dict | None = None):
    """A policy for `--model` from `--checkpoint`: work dirs (every model kind) -> `RunnerPolicy`; an orbax
    FSG-Net variables directory (fsgnet only) -> `PredictorPolicy`."""
    paths = checkpoint_paths(checkpoint)
    if all(is_workdir(p) for p in paths):
        return RunnerPolicy.from_workdirs(paths, model, frame_width)
    if model != "fsgnet" or len(paths) != 1:
        raise ValueError(f"--checkpoint {','.join(paths)}: --model {model} needs `fsg-jax train` work dirs (with best/ or "
                         "ckpt/); only fsgnet also runs from a single orbax variables directory")
    return PredictorPolicy(paths[0], model_config)
