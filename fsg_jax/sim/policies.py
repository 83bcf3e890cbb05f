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
* `ModelPolicy`: a checkpoint, through the evaluation runners (`fsg_jax.eval.evaluate`, all four model
  kinds) where this checkout has them, else `fsg_jax.inference.Predictor` (fsgnet); JAX is imported only
  when one is built.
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
# the trained model


def fsgnet_variables_from_modules(modules: dict) -> dict:
    """{'fss': {'params', 'batch_stats'}, 'backbone': ...} (a train work dir's `params` item) -> FSGNet
    variables {'params': {'fss': ..., ...}, 'batch_stats': {...}}."""
    out = {"params": {}, "batch_stats": {}}
    for name, tree in modules.items():
        for collection in ("params", "batch_stats"):
            if collection in tree and tree[collection]:
                out[collection][name] = tree[collection]
    return out


FSGNET_MODULES = ("fss", "backbone", "angle", "width", "quality")


def fsgnet_build_config(model_meta: dict) -> dict:
    """`models.build('fsgnet', **cfg)` overrides from a train work dir's meta['model'] (the stage config's model
    section: {'fss_name', 'fss': {...}, 'backbone': {...}, ...}); a dict already in build form passes through."""
    model_meta = dict(model_meta or {})
    if "fss_name" not in model_meta and not isinstance(model_meta.get("fss"), dict):
        return model_meta
    cfg = {"fss": model_meta.get("fss_name", "asgnet"), "fss_overrides": dict(model_meta.get("fss") or {})}
    for part in ("backbone", "angle", "width", "quality"):
        if model_meta.get(part):
            cfg[part] = dict(model_meta[part])
    return cfg


def _workdir_modules(path: str) -> tuple[dict, dict] | None:
    """({module: variables}, meta) of a `fsg-jax train` work dir (best/ then ckpt/), None if `path` is not one."""
    for sub in ("best", "ckpt"):
        d = os.path.join(path, sub)
        if os.path.isdir(d):
            try:
                from fsg_jax.train import checkpoint as ckpt  # the train branch's layout
            except ImportError as err:
                raise ValueError(f"{path} is a train work dir, reading it needs fsg_jax.train (the train branch): {err}") from err

            m = ckpt.manager(d, None)
            if m.latest_step() is not None:
                r = ckpt.restore(m, with_opt=False)
                return dict(r["params"]), dict(r["meta"])
    return None


def load_fsgnet_checkpoint(paths) -> tuple[dict, dict]:
    """(FSGNet variables, build config) from one checkpoint directory or several (a list or a comma-separated
    string; later ones override earlier ones module by module). Accepted layouts:

    * `fsg-jax train` work dirs (`W/best/<step>/`, else `W/ckpt/<step>/`; items params = {module:
      {'params', 'batch_stats'}} and meta['model'] = the build config): the joint stage's alone, or e.g. the
      quality stage's plus the angle and width stages' (`runs/quality,runs/angle,runs/width`);
    * an orbax variables directory of the whole FSG-Net, {'params', 'batch_stats'} as written by
      `fsg_jax.models.import_cli.save_variables` (no config inside: give `model_config`).
    """
    import json

    if isinstance(paths, str):
        paths = [p for p in paths.split(",") if p]
    modules, config = {}, {}
    for path in paths:
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path} (--checkpoint) does not exist — a `fsg-jax train` work dir or an "
                                    "orbax variables directory is expected")
        cfg_file = os.path.join(path, "config.json")
        if os.path.isfile(cfg_file):
            with open(cfg_file) as f:
                config = {**config, **fsgnet_build_config(json.load(f).get("model", {}))}
        found = _workdir_modules(path)
        if found is None:
            if len(paths) != 1:
                raise ValueError(f"{path} is not a train work dir; an orbax FSG-Net variables dir must come alone")
            from fsg_jax.models.import_cli import load_variables

            return load_variables(path), config
        params, meta = found
        modules.update(params)
        config = {**config, **fsgnet_build_config(meta.get("model", {}))}
    missing = [m for m in FSGNET_MODULES if m not in modules]
    if missing:
        raise ValueError(f"{','.join(paths)}: the checkpoints hold modules {sorted(modules)}, FSG-Net also needs {missing} "
                         "(give the joint stage's work dir, or several work dirs separated by commas)")
    return fsgnet_variables_from_modules({m: modules[m] for m in FSGNET_MODULES}), config


FULL_FRAME_WIDTH = 1280  # the dataset frames' width: a config's crop_size is in these pixels


class ModelPolicy:
    """A trained model as a policy. Two back ends, chosen by what this checkout has:

    * the evaluation runners (`fsg_jax.eval.evaluate.make_runner`, on the evalrun branch): every `--model`
      (fsgnet, backbone_fss, ggcnn_fss, grconvnet_fss) exactly as the rectangle evaluation decodes it, on
      the evaluation's model view — the centred square crop (`data.crop_size` frame pixels, scaled from
      the 1280-wide dataset frames to the rendered width; None = min(H, W)) resized to `data.image_size`,
      supports by `augment_support`, ASGNet seeds by `place_seed_points`. `checkpoint` is one work dir or
      several, comma-separated (e.g. the joint stage's, or a baseline's plus the fss stage's), loaded by
      `evaluate.load_modules`;
    * otherwise `fsg_jax.inference.Predictor` (fsgnet only) on the full rendered image, from
      `load_fsgnet_checkpoint`'s layouts (a quality/joint work dir, or an orbax FSG-Net variables dir).
    """

    uses_truth = False
    needs_supports = True

    def __init__(self, checkpoint: str, model: str = "fsgnet", model_config: dict | None = None, variables=None,
                 backend: str | None = None):
        paths = [p for p in os.fspath(checkpoint).split(",") if p]
        for p in paths:
            if not os.path.exists(p):
                raise FileNotFoundError(f"{p} (--checkpoint) does not exist — a `fsg-jax train` work dir or an "
                                        "orbax variables directory is expected")
        self.name = model
        self._codes: dict = {}
        self.backend = backend or ("runner" if variables is None and _evaluate_module() is not None else "predictor")
        if self.backend == "runner":
            self._init_runner(paths, model)
            return
        if model != "fsgnet":
            raise ValueError(f"--model {model} needs the evaluation runners (fsg_jax.eval.evaluate.make_runner, evalrun "
                             "branch); this checkout only has the Predictor, which runs fsgnet")
        if variables is None:
            variables, found = load_fsgnet_checkpoint(paths)
            model_config = {**found, **(model_config or {})}
        from fsg_jax.inference import Predictor

        cfg = {k: v for k, v in dict(model_config or {}).items() if k != "name"}
        self.predictor = Predictor.from_config({"name": "fsgnet", **cfg}, variables, batch_size=1)

    # ---- evaluation-runner back end ----
    def _init_runner(self, paths, model):
        evaluate = _evaluate_module()
        needed = {"fsgnet": ("fss", "backbone", "angle", "width", "quality"), "backbone_fss": ("fss", "backbone", "angle", "width"),
                  "ggcnn_fss": ("fss", "ggcnn"), "grconvnet_fss": ("fss", "grconvnet")}[model]
        models, variables, meta = evaluate.load_modules(paths, needed)
        self.runner = evaluate.make_runner(model, models, variables)
        data = meta.get("data", {}) or {}
        self.image_size = int(data.get("image_size") or 0) or None
        if self.image_size is None:
            raise ValueError(f"{paths}: the work dirs' config.json has no data.image_size (the model's input side)")
        self.crop_size = data.get("crop_size")
        self.max_sp = int(data.get("max_sp", 5))

    def _view(self, shape):
        evaluate = _evaluate_module()
        h, w = shape
        crop = None if self.crop_size is None else max(1, int(round(self.crop_size * w / FULL_FRAME_WIDTH)))
        return evaluate.ViewGeometry.of_frame((h, w), self.image_size, crop)

    def _runner_grasp(self, query_rgb, query_depth_mm, camk, supports, masks) -> PixelGrasp:
        from fsg_jax.data import augment
        from fsg_jax.data.seeds import feature_grid_size, place_seed_points

        evaluate = _evaluate_module()
        geom = self._view(query_depth_mm.shape)
        q = augment.augment_query({"rgb": np.asarray(query_rgb), "depth": np.asarray(query_depth_mm, np.float32)}, None,
                                  geom.crop, self.image_size, None, 0)
        views = [augment.augment_support(r, m, self.image_size, None) for r, m in zip(supports, masks)]
        s_rgb = np.stack([v[0] for v in views])
        s_mask = np.stack([v[1] for v in views])
        grid = feature_grid_size(self.image_size)
        seeds = np.stack([place_seed_points(m, grid, self.max_sp) for m in s_mask]).astype(np.int32)
        batch = {"query_rgb": q["rgb"][None], "query_depth_mm": q["depth"][None].astype(np.float32), "supports": s_rgb[None],
                 "support_masks": s_mask[None], "seeds": seeds[None]}
        maps = {k: np.asarray(v)[0] for k, v in self.runner(batch).items()}
        g = evaluate.decode_grasp(maps, geom, np.asarray(query_depth_mm, np.float32), camk, q["depth"])
        return PixelGrasp(float(g["x"]), float(g["y"]), float(g["theta"]), width_px=float(g["width_px"]))

    # ---- Predictor back end ----
    def _code(self, supports, masks):
        from fsg_jax.data.seeds import feature_grid_size, place_seed_points_batch

        key = (supports.shape, hash(supports.tobytes()), hash(np.asarray(masks, np.uint8).tobytes()))
        if key not in self._codes:
            h, w = masks.shape[1:]
            seeds = place_seed_points_batch(np.asarray(masks), (feature_grid_size(h), feature_grid_size(w)))
            self._codes = {key: self.predictor.encode_support(supports, masks, seeds)}  # keep one: the current target
        return self._codes[key]

    def __call__(self, query_rgb, query_depth_mm, camk, supports, masks) -> PixelGrasp | None:
        if self.backend == "runner":
            return self._runner_grasp(query_rgb, query_depth_mm, camk, np.asarray(supports), np.asarray(masks))
        code = self._code(np.asarray(supports), np.asarray(masks))
        out = self.predictor.predict(np.asarray(query_rgb)[None], np.asarray(query_depth_mm, np.float32)[None], code, camk)
        g = {k: np.asarray(v)[0] for k, v in out["grasp"].items()}
        return PixelGrasp(float(g["u"]), float(g["v"]), float(g["angle_rad"]), width_m=float(g["width_mm"]) / 1000.0)


def _evaluate_module():
    """`fsg_jax.eval.evaluate` when this checkout has the evaluation runners (imports JAX lazily), else None."""
    import importlib.util

    if importlib.util.find_spec("fsg_jax.eval.evaluate") is None:
        return None
    import importlib

    mod = importlib.import_module("fsg_jax.eval.evaluate")
    return mod if hasattr(mod, "make_runner") else None
