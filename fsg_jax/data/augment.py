"""Host-side augmentation of queries and supports (numpy / OpenCV), upstream's recipe with its bugs fixed.

Query (training), in upstream's order (`util/transform_graspnet.py`):
  0. few-shot stages only (`data.query_scale_rotate`, as upstream's ASGNet training of the query): random
     scale [0.8, 1.25] and rotation U[-10, 10] deg with p = 0.5, the grasp angles turned with the image;
  1. Gaussian blur 5x5 of the RGB, p = 0.5;
  2. horizontal and vertical flips, p = 0.5 each, of every map **with the angle map remapped**: an image flip
     mirrors a grasp's closing axis, theta -> -theta, i.e. bin b -> 17 - b (18 bins over [-pi/2, pi/2)).
     Upstream flips the bin map spatially but never remaps it, so about half its samples carry mirrored
     angle labels; and it stores background as bin 9, which a remap would turn into 8. Here the remap is
     applied on grasp pixels only (owner > 0); owner-0 pixels keep angle 0;
  3. depth translation: add an integer drawn from [-span, span] mm to the non-zero depth pixels, clip at 0;
  4. pad-and-crop: pad to the crop size (RGB with the ImageNet mean, depth / label / maps with 0, the
     few-shot label with 255 = ignore) and take a random crop, retried up to 31 times until it keeps
     >= 85 % of the target's pixels (upstream `CropGrasp('rand')`);
  5. resize to the model size (nearest for label / depth / maps, area or linear for RGB).
Supports (training): random scale [0.8, 1.25], rotation U[-10, 10] deg with p = 0.5, blur p = 0.5,
horizontal flip p = 0.5, then the same 85 % crop and the resize. Upstream squashes a 721 x 1281 support
to 721 x 721; we crop a square instead (no anisotropic distortion).

Evaluation views are deterministic (upstream validated with random flips and crops): no blur, flip,
translation, scale or rotation, and the `view_window` crop: the centred square moved (and grown past the
crop size if need be) to hold the whole target mask, for the query and for each support (upstream resizes
the whole support frame; a centred square could cut the object out).
"""

from __future__ import annotations

import cv2
import numpy as np

from fsg_jax.data.bins import NUM_ANGLE_BINS, angle_bin_centres, angle_to_bin
from fsg_jax.data.rects import wrap_angle

IMAGENET_MEAN_255 = (0.485 * 255, 0.456 * 255, 0.406 * 255)
IGNORE_LABEL = 255
CROP_RETRIES = 31
KEEP_FRACTION = 0.85

# Map names by how they are padded and resized. 'fss_label' is the binary target mask (1 target, 0 not,
# 255 ignore); 'owner' / 'angle' / 'width' (and the continuous 'angle_rad' / 'width_mm') are the grasp maps of
# `fsg_jax.data.heatmaps`.
NEAREST_MAPS = ("depth", "label", "owner", "angle", "width", "fss_label", "angle_rad", "width_mm")


def flip_angle_bins(angle: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """theta -> -theta on grasp pixels: bin b -> 17 - b where owner > 0; owner-0 pixels stay as they are.

    Bin b covers [-pi/2 + b pi/18, -pi/2 + (b+1) pi/18), so -theta falls in bin 17 - b (up to the measure-zero
    bin edges). Upstream does not remap at all (see the module docstring).
    """
    return np.where(owner > 0, (NUM_ANGLE_BINS - 1) - angle.astype(np.int32), angle).astype(angle.dtype)


def flip_sample(sample: dict, axis: int) -> dict:
    """Flip every image of `sample` along `axis` (1 = horizontal, 0 = vertical), remapping the angles."""
    out = {k: (np.ascontiguousarray(np.flip(v, axis)) if isinstance(v, np.ndarray) and v.ndim >= 2 else v)
           for k, v in sample.items()}
    if "angle" in out and "owner" in out:
        out["angle"] = flip_angle_bins(out["angle"], out["owner"])
    if "angle_rad" in out and "owner" in out:  # the continuous angle map (baseline targets): theta -> -theta
        out["angle_rad"] = np.where(out["owner"] > 0, -out["angle_rad"], out["angle_rad"]).astype(np.float32)
    return out


def blur_rgb(rgb: np.ndarray) -> np.ndarray:
    """5x5 Gaussian blur (sigma from the kernel size, as upstream's cv2.GaussianBlur(radius 5, 0))."""
    return cv2.GaussianBlur(rgb, (5, 5), 0)


def translate_depth(depth_mm: np.ndarray, shift_mm: int) -> np.ndarray:
    """Add `shift_mm` to the non-zero (valid) depth pixels, clip at 0 (upstream `RandomDepthTranslation`)."""
    d = depth_mm.astype(np.int32)
    d = np.where(d > 0, np.maximum(d + int(shift_mm), 0), 0)
    return d.astype(np.float32)


def _pad_value(name: str):
    if name == "rgb":
        return IMAGENET_MEAN_255
    return IGNORE_LABEL if name == "fss_label" else 0


def pad_to(sample: dict, height: int, width: int) -> dict:
    """Pad images at the bottom / right to at least (height, width) (upstream pads 720 -> 721 at the bottom)."""
    h, w = sample["rgb"].shape[:2]
    dh, dw = max(0, height - h), max(0, width - w)
    if dh == 0 and dw == 0:
        return sample
    out = dict(sample)
    for k, v in sample.items():
        if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == (h, w):
            out[k] = cv2.copyMakeBorder(v, 0, dh, 0, dw, cv2.BORDER_CONSTANT, value=_pad_value(k))
            if v.ndim == 2 and out[k].ndim == 3:
                out[k] = out[k][..., 0]
    return out


def crop_window(shape: tuple[int, int], mask: np.ndarray | None, size: tuple[int, int],
                rng: np.random.Generator) -> tuple[int, int]:
    """Top-left (row, col) of a random `size` crop of an image of `shape` that keeps >= 85 % of `mask`'s
    pixels (31 tries, then the last draw, as upstream); no mask or an empty one = any crop."""
    h, w = shape[:2]
    ch, cw = size
    total = int(mask.sum()) if mask is not None else 0
    r = c = 0
    for _ in range(CROP_RETRIES):
        r, c = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        if total == 0 or mask[r:r + ch, c:c + cw].sum() >= KEEP_FRACTION * total:
            break
    return r, c


def crop_sample(sample: dict, top: int, left: int, size: tuple[int, int]) -> dict:
    h, w = sample["rgb"].shape[:2]
    ch, cw = size
    return {k: (v[top:top + ch, left:left + cw] if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == (h, w)
                else v) for k, v in sample.items()}


def resize_sample(sample: dict, size: int) -> dict:
    """Resize every image to size x size: nearest for labels / depth / maps, area (down) or linear (up) for RGB."""
    out = dict(sample)
    h, w = sample["rgb"].shape[:2]
    if (h, w) == (size, size):
        return out
    rgb_interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    for k, v in sample.items():
        if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == (h, w):
            interp = rgb_interp if k == "rgb" else cv2.INTER_NEAREST
            out[k] = cv2.resize(v, (size, size), interpolation=interp)
    return out


def rotate_angles(sample: dict, angle_deg: float) -> dict:
    """The grasp angles of a sample whose image was rotated `angle_deg` counter-clockwise: theta -> theta + phi
    (wrapped to [-pi/2, pi/2)) on grasp pixels; the bins re-bin their centres, 'angle_rad' is exact."""
    out = dict(sample)
    phi = np.deg2rad(angle_deg)
    grasp = out["owner"] > 0 if "owner" in out else None
    if grasp is None:
        return out
    if "angle" in out:
        moved = angle_to_bin(angle_bin_centres()[np.minimum(out["angle"], NUM_ANGLE_BINS - 1)] + phi)
        out["angle"] = np.where(grasp, moved, out["angle"]).astype(out["angle"].dtype)
    if "angle_rad" in out:
        out["angle_rad"] = np.where(grasp, wrap_angle(out["angle_rad"] + phi), out["angle_rad"]).astype(np.float32)
    return out


def scale_rotate_sample(sample: dict, scale: float, angle_deg: float) -> dict:
    """Every image of a query sample scaled then rotated `angle_deg` counter-clockwise about the centre (one
    affine warp, ASGNet's RandScale + RandRotate): RGB linear, every map nearest, padded as `pad_to` pads;
    the grasp angles turn with the image (`rotate_angles`); widths are metric and stay."""
    h, w = sample["rgb"].shape[:2]
    nh, nw = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
    m = cv2.getRotationMatrix2D((nw / 2, nh / 2), angle_deg, 1.0)
    out = dict(sample)
    for k, v in sample.items():
        if not (isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == (h, w)):
            continue
        interp = cv2.INTER_LINEAR if k == "rgb" else cv2.INTER_NEAREST
        v = cv2.resize(v, (nw, nh), interpolation=interp)
        if angle_deg != 0.0:
            pad = _pad_value(k)
            v = cv2.warpAffine(v, m, (nw, nh), flags=interp, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=pad if isinstance(pad, tuple) else (pad,) * 4)
        out[k] = v
    return rotate_angles(out, angle_deg) if angle_deg != 0.0 else out


def draw_scale_rotate(rng: np.random.Generator, scale_range=(0.8, 1.25), rotate_deg: float = 10.0) -> tuple[float, float]:
    """ASGNet's draws: scale U[0.8, 1.25]; rotation U[-10, 10] deg with p = 0.5, else 0."""
    scale = float(rng.uniform(*scale_range))
    angle = float(rng.uniform(-rotate_deg, rotate_deg)) if rng.random() < 0.5 else 0.0
    return scale, angle


def augment_query(sample: dict, target_mask: np.ndarray | None, crop: int, size: int,
                  rng: np.random.Generator | None, depth_span_mm: int = 400, scale_rotate: bool = False) -> dict:
    """Query views: `sample` holds rgb (H,W,3), depth (H,W) mm and maps; rng None = deterministic eval view.

    `target_mask` (H, W) bool (the target's pixels, or None) drives the 85 % crop rule; it is carried as
    'keep' so it follows the flips. `scale_rotate` (training only) first applies ASGNet's scale / rotation
    (`draw_scale_rotate`), as upstream's few-shot training does to its query.
    """
    s = dict(sample)
    s["depth"] = s["depth"].astype(np.float32)
    if target_mask is not None:
        s["keep"] = target_mask.astype(np.uint8)
    if rng is not None:
        if scale_rotate:
            s = scale_rotate_sample(s, *draw_scale_rotate(rng))
        if rng.random() < 0.5:
            s["rgb"] = blur_rgb(s["rgb"])
        if rng.random() < 0.5:
            s = flip_sample(s, 1)
        if rng.random() < 0.5:
            s = flip_sample(s, 0)
        if depth_span_mm > 0:
            s["depth"] = translate_depth(s["depth"], int(rng.integers(-depth_span_mm, depth_span_mm + 1)))
    if rng is None:
        top, left, crop = view_window(s["rgb"].shape, target_mask, crop)
        s = pad_to(s, crop, crop)
    else:
        s = pad_to(s, crop, crop)
        top, left = crop_window(s["rgb"].shape, s.get("keep"), (crop, crop), rng)
    s = crop_sample(s, top, left, (crop, crop))
    s.pop("keep", None)
    return resize_sample(s, size)


def view_window(shape: tuple[int, int], mask: np.ndarray | None, crop: int) -> tuple[int, int, int]:
    """The deterministic (evaluation) view of a frame of `shape`: (top, left, side) of a square window of the
    frame padded at the bottom / right to the side, that holds every pixel of `mask`.

    side = max(crop, the mask's bounding-box height and width); the window is the centred one moved as little
    as needed to hold the mask's bounding box (no mask or an empty one: the centred window).
    """
    h, w = shape[:2]
    ys, xs = (np.nonzero(mask) if mask is not None else (np.zeros(0, int),) * 2)
    side = int(crop)
    if ys.size:
        side = max(side, int(ys.max() - ys.min() + 1), int(xs.max() - xs.min() + 1))

    def place(n: int, lo_px, hi_px) -> int:  # start along one axis of extent n (padded to the side)
        start = (max(n, side) - side) // 2
        if lo_px is not None:
            start = min(max(start, int(hi_px) + 1 - side), int(lo_px))
        return int(np.clip(start, 0, max(n, side) - side))

    if ys.size:
        return place(h, ys.min(), ys.max()), place(w, xs.min(), xs.max()), side
    return place(h, None, None), place(w, None, None), side


def augment_support(rgb: np.ndarray, mask: np.ndarray, size: int, rng: np.random.Generator | None,
                    scale_range=(0.8, 1.25), rotate_deg: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """One support view: (size, size, 3) uint8 RGB and (size, size) uint8 mask (1 = target, 0 = not).

    Training crops a square of the *unscaled* frame's short side from the scaled frame (padded when scaled
    down), so the scale draw zooms the view as upstream's fixed-size crop does.
    """
    crop = min(rgb.shape[:2])
    if rng is not None:
        warped = scale_rotate_sample({"rgb": rgb, "label": mask}, *draw_scale_rotate(rng, scale_range, rotate_deg))
        rgb, mask = warped["rgb"], warped["label"]
        if rng.random() < 0.5:
            rgb = blur_rgb(rgb)
        if rng.random() < 0.5:
            rgb, mask = rgb[:, ::-1], mask[:, ::-1]
    s = {"rgb": np.ascontiguousarray(rgb), "label": np.ascontiguousarray(mask)}
    if rng is None:  # evaluation: a square holding the whole mask
        top, left, crop = view_window(s["rgb"].shape, s["label"] > 0, crop)
        s = pad_to(s, crop, crop)
    else:
        s = pad_to(s, crop, crop)
        top, left = crop_window(s["rgb"].shape, s["label"] > 0, (crop, crop), rng)
    cut = crop_sample(s, top, left, (crop, crop))
    s = resize_sample(cut, size)
    out = (s["label"] > 0).astype(np.uint8)
    if rng is None and not out.any() and cut["label"].any():  # a mask too small for the nearest resize
        area = cv2.resize((cut["label"] > 0).astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
        out = (area >= area.max()).astype(np.uint8)
    return s["rgb"].astype(np.uint8), out
