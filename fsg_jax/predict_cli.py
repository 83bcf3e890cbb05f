"""`fsg-jax predict`: one semantic grasp per query from K support image + mask pairs, as JSON; or, with
``--model grconvnet|ggcnn|ggcnn2``, the class-agnostic grasp of a released baseline (no supports).

    fsg-jax predict --rgb Q.png --depth D.png --support SUPPORT_DIR --checkpoint W [--camk K.npy] [--overlay out.png]
    fsg-jax predict --rgb QUERY_RGB_DIR --depth QUERY_DEPTH_DIR --support SUPPORT_DIR --checkpoint W --overlay OUT_DIR
    fsg-jax import-weights --name grconvnet --pth epoch_30_iou_0.97 --out ckpt/grconvnet
    fsg-jax predict --model grconvnet --checkpoint ckpt/grconvnet --rgb Q.png --depth D.png --overlay out.png

Baselines (`fsg_jax.baselines`): upstream's input (the centred 224 / 300 px crop at the frame's resolution,
``--size`` to change it), post-processing (Gaussian-smoothed Q, angle and width maps) and best grasp (the
highest peak of Q above 0.2, 20 px inside the view); ``"grasp": null`` with a ``no_grasp`` reason when
there is none. The overlay also shows the crop the network saw.

Inputs
- ``--rgb``: 8-bit RGB image (PNG / JPEG); ``--depth``: 16-bit PNG depth in millimetres (0 = missing), same
  size. Batch mode: both are folders; queries are paired by file name (``--depth`` files with the same stem,
  any image extension) and the support is encoded once.
- ``--support DIR``: K pairs ``NAME.png`` (or .jpg) + ``NAME_mask.png`` (non-zero = the target object); K
  is whatever the folder holds (the models were trained with 5).
- ``--checkpoint W``: one or more work dirs holding, together, the modules fss, backbone, angle, width and
  quality (a `fsg-jax tables` export, ``DEMO/runs/fsgnet``, or the Quality + Angle + Width stage dirs;
  later dirs override earlier ones; an `fsg-jax import-weights` dir of one module, e.g. upstream's released
  Width head, counts as that module's dir). The model view (square centred crop, resized) is read from their
  config.json (``data.image_size`` / ``crop_size``). Widths are decoded in the Width head's unit (mm for
  ours, px for upstream's released 16-bin heads, as recorded by import-weights).
- ``--camk K.npy``: 3x3 intrinsics of the given image; default: Azure Kinect's scaled to the image size
  (what the synthetic data uses; reported in the output as ``camk_source``).

Output (stdout, or ``--json FILE``): for each query ``{"query", "grasp": {"x", "y", "theta_rad",
"theta_deg", "width_px", "width_mm", "jaw_px", "score"}, "pose_camera": {"position_m", "rotation",
"approach", "closing_axis"}, ...}``; a single query gives one object, batch mode a list. Angles: θ is
counter-clockwise in the image from the +x (column) axis, the closing axis is (cos θ, -sin θ, 0) in the
camera frame (x right, y down, z forward); the approach is the camera's +z (a top-down planar grasp); the
rotation's columns are (closing axis, approach × closing axis, approach).

Errors (exit status 2, one line naming the file or argument): a mask with no foreground, images of
mismatched sizes, a depth image that is all zero, a missing / unreadable file (``--camk`` not a 3x3 .npy,
a missing ``--checkpoint``), no support pairs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import cv2
import numpy as np

from fsg_jax.data.bins import opening_px_mm
from fsg_jax.data.decode import support_views
from fsg_jax.data.graspnet import kinect_camk
from fsg_jax.data.output_files import check_output_dir
from fsg_jax.data.plausibility import depth_warnings
from fsg_jax.data.rects import rect_corners
from fsg_jax.eval.metrics import pred_rect
from fsg_jax.models import GRASP_NETWORKS

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rgb", required=True, help="query RGB image, or a folder of them (batch mode)")
    parser.add_argument("--depth", required=True, help="query depth PNG (uint16 mm), or a folder (batch mode)")
    parser.add_argument("--model", default="fsgnet", choices=("fsgnet",) + GRASP_NETWORKS,
                        help="fsgnet (semantic, needs --support) or a class-agnostic baseline (no supports): "
                             "--checkpoint is then an `fsg-jax import-weights` dir of its released weights")
    parser.add_argument("--support", default=None, help="folder of NAME.png + NAME_mask.png support pairs (fsgnet)")
    parser.add_argument("--checkpoint", required=True, nargs="+",
                        help="fsgnet: work dir(s) holding the five modules; a baseline: its import-weights dir")
    parser.add_argument("--size", type=int, default=None,
                        help="baselines: side of the centred square crop the network sees (default upstream's: "
                             "224 GR-ConvNet, 300 GG-CNN); a smaller frame is cropped to its short side and resized")
    parser.add_argument("--camk", default=None, help="3x3 camera intrinsics .npy of the query image")
    parser.add_argument("--overlay", default=None, help="PNG to draw the grasp on (a folder in batch mode)")
    parser.add_argument("--json", default=None, help="write the JSON here instead of stdout")


# ------------------------------------------------------------------------------------------------------
# reading and checking inputs (no JAX)


def read_image(path: str, what: str, depth: bool = False) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} ({what}) does not exist")
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path} ({what}) is not a readable image")
    if depth:
        if img.ndim == 3:
            raise ValueError(f"{path} ({what}) has {img.shape[2]} channels; depth must be a 1-channel uint16 PNG in mm")
        if img.dtype != np.uint16:
            raise ValueError(f"{path} ({what}) is {img.dtype}; depth must be a uint16 PNG in millimetres")
        if not (img > 0).any():
            raise ValueError(f"{path} ({what}) is all zero (no valid depth)")
        return img
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        raise ValueError(f"{path} ({what}) is {img.dtype}; RGB must be 8-bit")
    return cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)


def read_mask(path: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (support mask) does not exist")
    m = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if m is None:
        raise ValueError(f"{path} (support mask) is not a readable image")
    if m.ndim == 3:
        m = m[..., :3].max(axis=2)
    m = (m > 0).astype(np.uint8)
    if not m.any():
        raise ValueError(f"{path} (support mask) has no foreground pixel (every value is 0)")
    return m


def support_pairs(folder: str) -> list[tuple[str, str]]:
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{folder} (support folder) does not exist")
    names = sorted(os.listdir(folder))
    pairs = []
    for n in names:
        stem, ext = os.path.splitext(n)
        if ext.lower() not in IMAGE_EXTS or stem.endswith("_mask"):
            continue
        mask = os.path.join(folder, stem + "_mask.png")
        if not os.path.isfile(mask):
            raise FileNotFoundError(f"{mask} (mask of support {os.path.join(folder, n)}) does not exist")
        pairs.append((os.path.join(folder, n), mask))
    if not pairs:
        raise ValueError(f"{folder} holds no support pairs (NAME.png + NAME_mask.png)")
    return pairs


def load_supports(folder: str, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, size, size, 3) uint8 and (K, size, size) uint8 model-view supports (`inference.support_views`)."""
    rgbs, masks = [], []
    for img_path, mask_path in support_pairs(folder):
        rgb = read_image(img_path, "support image")
        m = read_mask(mask_path)
        if m.shape != rgb.shape[:2]:
            raise ValueError(f"{mask_path} (support mask) is {m.shape[1]}x{m.shape[0]} but {img_path} is "
                             f"{rgb.shape[1]}x{rgb.shape[0]}")
        (r,), (mv,) = support_views([rgb], [m], size)
        if not mv.any():
            raise ValueError(f"{mask_path} (support mask): its foreground lies outside the centred square crop "
                             f"the model sees; centre the object")
        rgbs.append(r)
        masks.append(mv)
    return np.stack(rgbs), np.stack(masks)


def query_pairs(rgb: str, depth: str) -> tuple[list[tuple[str, str]], bool]:
    if os.path.isdir(rgb) != os.path.isdir(depth):
        raise ValueError(f"--rgb {rgb} and --depth {depth}: both must be files or both folders (batch mode)")
    if not os.path.isdir(rgb):
        return [(rgb, depth)], False
    by_stem = {os.path.splitext(n)[0]: n for n in os.listdir(depth) if os.path.splitext(n)[1].lower() in IMAGE_EXTS}
    pairs = []
    for n in sorted(os.listdir(rgb)):
        stem, ext = os.path.splitext(n)
        if ext.lower() not in IMAGE_EXTS:
            continue
        if stem not in by_stem:
            raise FileNotFoundError(f"{os.path.join(depth, stem)}.png (depth of query {os.path.join(rgb, n)}) does not exist")
        pairs.append((os.path.join(rgb, n), os.path.join(depth, by_stem[stem])))
    if not pairs:
        raise ValueError(f"{rgb} holds no query images")
    return pairs, True


def grasp_pose(x, y, theta, z, k) -> dict:
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    p = [(x - cx) * z / fx, (y - cy) * z / fy, z]
    closing = np.array([np.cos(theta), -np.sin(theta), 0.0])
    approach = np.array([0.0, 0.0, 1.0])
    rot = np.stack([closing, np.cross(approach, closing), approach], axis=1)
    return {"position_m": [float(v) for v in p], "rotation": rot.round(9).tolist(),
            "approach": approach.tolist(), "closing_axis": closing.round(9).tolist()}


def draw_overlay(path: str, rgb: np.ndarray, g: dict | None, view=None) -> None:
    """The grasp rectangle (red, jaws thick) and centre (yellow) on the frame; `view` (a baseline's
    centred crop) as a thin grey square. `g` None: the frame (and the view) only."""
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).copy()
    if view is not None:
        cv2.rectangle(img, (view.left, view.top), (view.left + view.crop - 1, view.top + view.crop - 1),
                      (160, 160, 160), 1)
    if g is not None:
        c = rect_corners(pred_rect(g["x"], g["y"], g["theta"], g["width_px"], g["jaw_px"])[None])[0]
        pts = np.round(c).astype(np.int32)
        cv2.polylines(img, [pts], True, (0, 0, 255), 1, cv2.LINE_AA)
        cv2.line(img, tuple(pts[0]), tuple(pts[3]), (0, 0, 255), 2, cv2.LINE_AA)  # jaws: the two short sides
        cv2.line(img, tuple(pts[1]), tuple(pts[2]), (0, 0, 255), 2, cv2.LINE_AA)
        cv2.circle(img, (int(round(g["x"])), int(round(g["y"]))), 2, (0, 255, 255), -1)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, img):
        raise ValueError(f"{path} (overlay) could not be written")


def read_camk(path: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (--camk camera intrinsics) does not exist")
    try:
        camk = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError):
        raise ValueError(f"{path} (--camk camera intrinsics) is not a .npy file of a 3x3 matrix") from None
    if camk.shape != (3, 3) or not np.issubdtype(camk.dtype, np.number):
        raise ValueError(f"{path} (--camk camera intrinsics) must be a 3x3 matrix, got shape {camk.shape}")
    camk = camk.astype(np.float64)
    if camk[0, 0] <= 0 or camk[1, 1] <= 0:
        raise ValueError(f"{path} (--camk camera intrinsics) must have fx, fy > 0")
    return camk


def read_queries(pairs) -> list[tuple]:
    queries = []
    for rp, dp in pairs:
        rgb = read_image(rp, "query RGB")
        depth = read_image(dp, "query depth", depth=True)
        for line in depth_warnings(depth, f"{dp} (query depth)"):
            print(line, file=sys.stderr)
        if rgb.shape[:2] != depth.shape:
            raise ValueError(f"{dp} (query depth) is {depth.shape[1]}x{depth.shape[0]} but {rp} (query RGB) is "
                             f"{rgb.shape[1]}x{rgb.shape[0]}")
        queries.append((rp, dp, rgb, depth))
    return queries


def grasp_record(g: dict, depth: np.ndarray, k: np.ndarray) -> dict:
    """The JSON grasp of a decoded grasp in frame pixels (x, y, theta, width_px, jaw_px, score)."""
    h, w = depth.shape
    z_mm = float(depth[int(np.clip(round(g["y"]), 0, h - 1)), int(np.clip(round(g["x"]), 0, w - 1))])
    if z_mm <= 0:
        z_mm = float(np.median(depth[depth > 0]))
    z = z_mm / 1000.0
    return {"x": g["x"], "y": g["y"], "theta_rad": g["theta"], "theta_deg": float(np.rad2deg(g["theta"])),
            "width_px": g["width_px"], "width_mm": opening_px_mm(g["width_px"], "px", float(k[0, 0]), z)[1],
            "jaw_px": g["jaw_px"], "score": g["score"], "depth_m": z}


def predict_baseline(args, queries, camk, camk_source, batch) -> list[dict] | dict:
    """--model ggcnn / ggcnn2 / grconvnet: upstream's input, post-processing and best grasp (fsg_jax.baselines)."""
    from fsg_jax.baselines import BaselinePredictor

    predictor = BaselinePredictor(args.model, args.checkpoint[0], args.size)
    out = []
    for rp, dp, rgb, depth in queries:
        k = camk if camk is not None else kinect_camk(depth.shape[1::-1])
        g, view = predictor.predict(rgb, depth)
        res = {"query": {"rgb": rp, "depth": dp, "width": int(depth.shape[1]), "height": int(depth.shape[0])},
               "model": args.model, "grasp": None, "pose_camera": None,
               "view": {"top": view.top, "left": view.left, "crop": view.crop, "size": view.size},
               "camk": k.tolist(), "camk_source": camk_source, "checkpoint": args.checkpoint[0]}
        if g is None:
            res["no_grasp"] = "no peak of the quality map above 0.2 at least 20 px inside the view (upstream's rule)"
        else:
            res["grasp"] = grasp_record(g, depth, k)
            res["pose_camera"] = grasp_pose(g["x"], g["y"], g["theta"], res["grasp"]["depth_m"], k)
        if args.overlay:
            path = (os.path.join(args.overlay, os.path.splitext(os.path.basename(rp))[0] + "_grasp.png")
                    if batch else args.overlay)
            draw_overlay(path, rgb, g, view)
            res["overlay"] = path
        out.append(res)
    return out if batch else out[0]


def check_outputs(args, batch: bool) -> None:
    """--overlay (a folder in batch mode, else an image file) and --json can be written: checked before any
    inference, one line naming the argument."""
    if args.overlay and batch:
        check_output_dir(args.overlay, "--overlay")
    for what, path in (("--overlay", None if batch else args.overlay), ("--json", getattr(args, "json", None))):
        if not path:
            continue
        if os.path.isdir(path):
            raise ValueError(f"{what} {path} is a folder, not a file")
        if what == "--overlay" and os.path.splitext(path)[1].lower() not in IMAGE_EXTS:
            raise ValueError(f"--overlay {path}: not an image file name (one of {', '.join(IMAGE_EXTS)})")
        check_output_dir(os.path.dirname(os.path.abspath(path)), what)


def predict_files(args) -> list[dict] | dict:
    model = getattr(args, "model", "fsgnet")
    pairs, batch = query_pairs(args.rgb, args.depth)
    check_outputs(args, batch)
    # Check every input before loading the model (fast, clear failures).
    queries = read_queries(pairs)
    camk, camk_source = None, "default Azure Kinect intrinsics scaled to the image"
    if args.camk:
        camk, camk_source = read_camk(args.camk), args.camk
    for path in args.checkpoint:
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path} (--checkpoint) does not exist")
    if model != "fsgnet":
        if len(args.checkpoint) != 1:
            raise ValueError(f"--checkpoint: --model {model} takes one import-weights dir, got {len(args.checkpoint)}")
        if args.support:
            raise ValueError(f"--support: --model {model} is class-agnostic and takes no supports")
        return predict_baseline(args, queries, camk, camk_source, batch)
    if not args.support:
        raise ValueError("--support: --model fsgnet needs a folder of support pairs (NAME.png + NAME_mask.png)")
    pairs_s = support_pairs(args.support)
    for _, mask_path in pairs_s:  # fail on a bad mask before the model loads
        read_mask(mask_path)
    from fsg_jax.eval.checkpoints import load_predictor

    predictor = load_predictor(args.checkpoint, "fsgnet")
    supports, masks = load_supports(args.support, predictor.image_size)
    out = []
    for rp, dp, rgb, depth in queries:
        k = camk if camk is not None else kinect_camk(depth.shape[1::-1])
        g, _ = predictor.grasp(rgb, depth, supports, masks, k)
        res = {"query": {"rgb": rp, "depth": dp, "width": int(depth.shape[1]), "height": int(depth.shape[0])},
               "grasp": {"x": g["x"], "y": g["y"], "theta_rad": g["theta"], "theta_deg": float(np.rad2deg(g["theta"])),
                         "width_px": g["width_px"], "width_mm": g["width_mm"], "jaw_px": g["jaw_px"],
                         "score": g["score"], "depth_m": g["depth_m"]},
               "pose_camera": grasp_pose(g["x"], g["y"], g["theta"], g["depth_m"], k),
               "camk": k.tolist(), "camk_source": camk_source, "supports": len(supports),
               "checkpoint": list(args.checkpoint)}
        if args.overlay:
            path = (os.path.join(args.overlay, os.path.splitext(os.path.basename(rp))[0] + "_grasp.png")
                    if batch else args.overlay)
            draw_overlay(path, rgb, g)
            res["overlay"] = path
        out.append(res)
    return out if batch else out[0]


def run(args) -> int:
    result = predict_files(args)
    text = json.dumps(result, indent=2)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    else:
        print(text)
    return 0
