"""The released class-agnostic baselines (GG-CNN, GG-CNN2, GR-ConvNet) on one RGB-D frame, as upstream runs
them: its input, its post-processing and its grasp detection (inference layer: imports data / models only).

Upstream (GR-ConvNet `inference/post_process.py` and `utils/data/camera_data.py`, GG-CNN `models/common.py`
and `utils/dataset_processing/grasp.py`, read, not copied):

* input: the centred ``size`` x ``size`` crop of the frame at its own resolution (224 px for GR-ConvNet,
  300 for GG-CNN), depth in metres minus its mean, clipped to [-1, 1]; RGB as ``/255`` minus its mean
  (one scalar over the crop); GR-ConvNet's channels are [depth, R, G, B]. Missing depth (0) is filled
  first (`fill_missing_depth`), as upstream's datasets do before normalising. This is the normalisation
  the released weights were trained with (the datasets' ``DepthImage``); GR-ConvNet's offline / realtime
  ``CameraData`` instead normalises depth with the RGB rule (``/255`` minus the mean), which we do not copy.
* `post_process` (`fsg_jax.models.baseline_maps`, shared with the evaluation's baseline rows): Q, angle =
  atan2(sin, cos) / 2 and width = 150 x the width map, each smoothed by skimage's ``gaussian`` (sigma 2, 2,
  1; mode 'nearest', truncate 4).
* `best_grasp`: ``peak_local_max(Q, min_distance=20, threshold_abs=0.2, num_peaks=1)`` (skimage's defaults:
  a peak is the maximum of its 41 x 41 window, strictly above 0.2, at least 20 px from every edge of the
  view); the grasp's opening is the width map there (px), its jaw half of it.
"""

from __future__ import annotations

import dataclasses
import os

import cv2
import jax
import numpy as np
from scipy.ndimage import maximum_filter

from fsg_jax.data.decode import check_finite_maps
from fsg_jax import models
from fsg_jax.models import import_cli, torch_import
from fsg_jax.models.baseline_maps import post_process
from fsg_jax.models.ggcnn import normalize_depth_ggcnn

VIEW_SIZE = {"ggcnn": 300, "ggcnn2": 300, "grconvnet": 224}  # upstream's network input (crop side, px)
WIDTH_SCALE_PX = 150.0  # the width map is opening_px / 150 (`post_process` scales by WIDTH_SCALE_MM, the same 150)
PEAK_MIN_DISTANCE = 20
PEAK_THRESHOLD = 0.2


def best_peak(q: np.ndarray, min_distance: int = PEAK_MIN_DISTANCE,
              threshold: float = PEAK_THRESHOLD) -> tuple[int, int] | None:
    """(row, col) of the highest peak of `q` as skimage's ``peak_local_max(q, min_distance, threshold_abs,
    num_peaks=1)`` finds it (ties: the first in row-major order), or None when there is none."""
    q = np.asarray(q)
    peaks = (q == maximum_filter(q, size=2 * min_distance + 1, mode="nearest")) & (q > threshold)
    b = min_distance
    if b > 0:
        peaks[:b], peaks[-b:], peaks[:, :b], peaks[:, -b:] = False, False, False, False
    idx = np.flatnonzero(peaks)
    if idx.size == 0:
        return None
    r, c = np.unravel_index(idx[np.argmax(q.flat[idx])], q.shape)
    return int(r), int(c)


@dataclasses.dataclass(frozen=True)
class CentreCrop:
    """The centred square of side `crop` at (`top`, `left`) of the frame, resized to `size` for the network."""

    top: int
    left: int
    crop: int
    size: int

    @classmethod
    def of_frame(cls, shape, size: int) -> "CentreCrop":
        h, w = shape[:2]
        crop = min(size, h, w)
        return cls((h - crop) // 2, (w - crop) // 2, crop, size)

    def cut(self, img: np.ndarray, interpolation: int) -> np.ndarray:
        out = img[self.top:self.top + self.crop, self.left:self.left + self.crop]
        return out if self.crop == self.size else cv2.resize(out, (self.size, self.size), interpolation=interpolation)

    def to_frame(self, row: float, col: float) -> tuple[float, float]:
        """A view pixel -> frame (x, y); pixel centres map to pixel centres."""
        s = self.crop / self.size
        return self.left + (col + 0.5) * s - 0.5, self.top + (row + 0.5) * s - 0.5


def fill_missing_depth(depth_mm: np.ndarray) -> np.ndarray:
    """Depth with its zeros filled by OpenCV's Navier-Stokes inpainting (radius 1), float32 mm."""
    d = np.asarray(depth_mm, np.float32)
    missing = d <= 0
    if not missing.any():
        return d
    scale = float(d.max())
    padded = cv2.copyMakeBorder(d / scale, 1, 1, 1, 1, cv2.BORDER_DEFAULT)  # inpaint sees no hard edge
    mask = cv2.copyMakeBorder(missing.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_DEFAULT)
    return cv2.inpaint(padded, mask, 1, cv2.INPAINT_NS)[1:-1, 1:-1] * scale


def network_input(rgb: np.ndarray, depth_mm: np.ndarray, view: CentreCrop, in_channels: int) -> np.ndarray:
    """(1, size, size, in_channels) float32: [depth] (1), [R, G, B] (3) or [depth, R, G, B] (4), upstream's
    normalisation per crop."""
    d = np.asarray(normalize_depth_ggcnn(view.cut(fill_missing_depth(depth_mm), cv2.INTER_NEAREST)))[..., None]
    c = view.cut(np.asarray(rgb), cv2.INTER_LINEAR).astype(np.float32) / 255.0
    c = c - c.mean()
    parts = {1: [d], 3: [c], 4: [d, c]}.get(in_channels)
    if parts is None:
        raise ValueError(f"a baseline takes 1 (depth), 3 (RGB) or 4 (RGB-D) input channels, not {in_channels}")
    return np.concatenate(parts, -1)[None].astype(np.float32)


def decode(maps: dict, view: CentreCrop) -> dict | None:
    """Raw network maps {'pos', 'cos', 'sin', 'width'} ((H, W) or (1, H, W, 1)) -> the best grasp in frame
    pixels, or None when Q has no peak above `PEAK_THRESHOLD` (upstream then returns no grasp)."""
    raw = {k: np.asarray(v, np.float32) for k, v in maps.items()}
    raw = {k: v[0, ..., 0] if v.ndim == 4 else v for k, v in raw.items()}
    if raw["pos"].shape != (view.size, view.size):  # GG-CNN gives other sizes than its input's off 300 px
        raw = {k: cv2.resize(v, (view.size, view.size), interpolation=cv2.INTER_LINEAR) for k, v in raw.items()}
    check_finite_maps(raw, ("pos", "cos", "sin", "width"))
    q, angle, opening = post_process(raw["pos"], raw["cos"], raw["sin"], raw["width"])
    peak = best_peak(q)
    if peak is None:
        return None
    r, c = peak
    x, y = view.to_frame(r, c)
    s = view.crop / view.size
    return {"x": x, "y": y, "theta": float(angle[r, c]), "width_px": float(opening[r, c]) * s,
            "jaw_px": float(opening[r, c]) * s / 2.0, "score": float(q[r, c]), "view_row": r, "view_col": c}


def _leaf_shapes(tree) -> dict:
    return {jax.tree_util.keystr(p): tuple(np.shape(x)) for p, x in jax.tree_util.tree_leaves_with_path(tree)}


class BaselinePredictor:
    """A released baseline from an `import-weights` checkpoint: `predict(rgb, depth_mm) -> grasp dict | None`."""

    def __init__(self, name: str, checkpoint: str, size: int | None = None):
        if name not in models.GRASP_NETWORKS:
            raise ValueError(f"--model {name!r}: a baseline is one of {', '.join(models.GRASP_NETWORKS)}")
        if not os.path.isdir(checkpoint):
            raise FileNotFoundError(f"{checkpoint} (--checkpoint, an import-weights directory) does not exist")
        model = import_cli.read_meta(checkpoint).get("model") or {}
        if model.get("name") != name:
            got = f"--name {model['name']}" if model.get("name") else f"no {import_cli.META_FILE}"
            raise ValueError(f"{checkpoint} (--checkpoint) is not an `fsg-jax import-weights --name {name}` "
                             f"directory ({got}); import the weights with it")
        overrides = {k: v for k, v in model.items() if k != "name"}
        try:
            variables = import_cli.load_variables(checkpoint)
        except Exception as err:  # orbax's errors span lines and do not say what was expected
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise ValueError(f"{checkpoint} (--checkpoint) is not an `fsg-jax import-weights --name {name}` "
                             f"directory ({first})") from None
        self.name, self.size = name, int(size or VIEW_SIZE[name])
        self.model = models.build(name, **overrides)
        want, _ = torch_import.template(name, self.model)
        if _leaf_shapes(want) != _leaf_shapes(variables):
            raise ValueError(f"{checkpoint} (--checkpoint) does not hold {name} weights (its variables do not fit "
                             f"{name}'s layers); import them with `fsg-jax import-weights --name {name}`")
        self.in_channels = int(self.model.in_channels)
        apply = jax.jit(lambda v, x: self.model.apply(v, x, train=False))
        self.run = lambda x: apply(variables, x)

    def predict(self, rgb: np.ndarray, depth_mm: np.ndarray) -> tuple[dict | None, CentreCrop]:
        view = CentreCrop.of_frame(depth_mm.shape, self.size)
        maps = self.run(network_input(rgb, depth_mm, view, self.in_channels))
        return decode(maps, view), view
