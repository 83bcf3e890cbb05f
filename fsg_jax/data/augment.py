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
Training crops are made over their window only (`augmented_crop`): the target mask goes through every step
on the whole frame to place the window, the other images only over it; bit for bit the whole-frame result.

Evaluation views are deterministic (upstream validated with random flips and crops): no blur, flip,
translation, scale or rotation, and one of two views (`VIEWS`, ``data.val_view`` in the trainer):
  'crop': the `view_window` crop: the centred square moved (and grown past the crop size if need be) to
     hold the whole target mask, for the query and for each support (upstream resizes the whole support
     frame; a centred square could cut the object out);
  'letterbox': ASGNet's few-shot validation view (`util/transform.py`, ``test_Resize``), for the query and
     each support: the whole frame, its long side resized to the crop size keeping the aspect, both sides
     floored to a multiple of 8 (1280 x 720 at 721 -> 720 x 400), at the top-left of a crop x crop canvas
     (RGB raw 0, the few-shot label 255 = ignored, depth and maps 0) (`letterbox_sample`).
"""

from __future__ import annotations

import cv2
import numpy as np

from fsg_jax.data.bins import NUM_ANGLE_BINS, angle_bin_centres, angle_to_bin
from fsg_jax.data.rects import wrap_angle

IMAGENET_MEAN_255 = (0.485 * 255, 0.456 * 255, 0.406 * 255)
VIEWS = ("crop", "letterbox")  # the deterministic (evaluation / validation) views (module docstring)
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
    if angle.dtype == np.uint8:  # a lookup table over the byte values (17 - b modulo 256, as the cast below)
        return where_grasp(owner, cv2.LUT(angle, _FLIP_LUT), angle)
    return np.where(owner > 0, (NUM_ANGLE_BINS - 1) - angle.astype(np.int32), angle).astype(angle.dtype)


_FLIP_LUT = ((NUM_ANGLE_BINS - 1 - np.arange(256)) % 256).astype(np.uint8)


def where_grasp(owner: np.ndarray, moved: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """`np.where(owner > 0, moved, kept)` for same-shape uint8 maps, by OpenCV's masked copy (several times
    faster than numpy's where on full frames)."""
    return cv2.copyTo(np.ascontiguousarray(moved), np.ascontiguousarray(owner > 0).view(np.uint8), kept.copy())


def flip_image(image: np.ndarray, axis: int) -> np.ndarray:
    """`np.flip(image, axis)` as a new contiguous array (axis 1 = horizontal, 0 = vertical); OpenCV's flip
    makes it in one vectorised pass, a strided numpy copy takes several times as long."""
    if image.dtype == np.bool_ or image.ndim > 3:
        return np.ascontiguousarray(np.flip(image, axis))
    out = cv2.flip(image, axis)  # OpenCV's flip code 1 reverses the columns, 0 the rows: numpy's axis
    return out.reshape(image.shape)  # OpenCV drops a trailing axis of length 1


def flip_sample(sample: dict, axis: int) -> dict:
    """Flip every image of `sample` along `axis` (1 = horizontal, 0 = vertical), remapping the angles."""
    out = {k: (flip_image(v, axis) if isinstance(v, np.ndarray) and v.ndim >= 2 else v) for k, v in sample.items()}
    if "angle" in out and "owner" in out:
        out["angle"] = flip_angle_bins(out["angle"], out["owner"])
    if "angle_rad" in out and "owner" in out:  # the continuous angle map (baseline targets): theta -> -theta
        out["angle_rad"] = np.where(out["owner"] > 0, -out["angle_rad"], out["angle_rad"]).astype(np.float32)
    return out


BLUR_MARGIN = 2  # px: the 5 x 5 blur's reach


def blur_rgb(rgb: np.ndarray) -> np.ndarray:
    """5x5 Gaussian blur (sigma from the kernel size, as upstream's cv2.GaussianBlur(radius 5, 0))."""
    return cv2.GaussianBlur(rgb, (5, 5), 0)


def translate_depth(depth_mm: np.ndarray, shift_mm: int) -> np.ndarray:
    """Add `shift_mm` to the non-zero (valid) depth pixels, clip at 0 (upstream `RandomDepthTranslation`).
    Depth holds whole millimetres (decoded uint16, then nearest warps), so float32 arithmetic is exact."""
    d = np.asarray(depth_mm, np.float32)
    out = d + np.float32(shift_mm)
    np.maximum(out, 0, out=out)
    out[d <= 0] = 0
    return out


def _pad_value(name: str):
    if name == "rgb":
        return IMAGENET_MEAN_255
    return IGNORE_LABEL if name == "fss_label" else 0


def image_keys(sample: dict) -> list[str]:
    """The keys of `sample`'s images: the arrays with the RGB's rows and columns (what every step moves)."""
    shape = sample["rgb"].shape[:2]
    return [k for k, v in sample.items() if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == shape]


def pad_to(sample: dict, height: int, width: int) -> dict:
    """Pad images at the bottom / right to at least (height, width) (upstream pads 720 -> 721 at the bottom)."""
    h, w = sample["rgb"].shape[:2]
    dh, dw = max(0, height - h), max(0, width - w)
    if dh == 0 and dw == 0:
        return sample
    out = dict(sample)
    for k in image_keys(sample):
        v = sample[k]
        out[k] = cv2.copyMakeBorder(v, 0, dh, 0, dw, cv2.BORDER_CONSTANT, value=_pad_value(k))
        if v.ndim == 2 and out[k].ndim == 3:
            out[k] = out[k][..., 0]
    return out


def crop_window(shape: tuple[int, int], mask: np.ndarray | None, size: tuple[int, int],
                rng: np.random.Generator) -> tuple[int, int]:
    """Top-left (row, col) of a random `size` crop of an image of `shape` that keeps >= 85 % of the non-zero
    pixels of `mask` (31 tries, then the last draw, as upstream); no mask or an empty one = any crop. `mask`
    may be smaller than `shape` (an image before its padding, which holds no mask pixel)."""
    h, w = shape[:2]
    ch, cw = size
    if mask is not None and mask.dtype != np.uint8:  # counted by OpenCV's countNonZero, several times numpy's sum
        mask = (np.asarray(mask) != 0).view(np.uint8)
    total = cv2.countNonZero(mask) if mask is not None else 0
    r = c = 0
    for _ in range(CROP_RETRIES):
        r, c = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        if total == 0 or cv2.countNonZero(mask[r:r + ch, c:c + cw]) >= KEEP_FRACTION * total:
            break
    return r, c


def crop_sample(sample: dict, top: int, left: int, size: tuple[int, int]) -> dict:
    ch, cw = size
    out = dict(sample)
    for k in image_keys(sample):
        out[k] = sample[k][top:top + ch, left:left + cw]
    return out


def resize_sample(sample: dict, size: int) -> dict:
    """Resize every image to size x size: nearest for labels / depth / maps, area (down) or linear (up) for RGB."""
    out = dict(sample)
    h, w = sample["rgb"].shape[:2]
    if (h, w) == (size, size):
        return out
    rgb_interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    for k in image_keys(sample):
        interp = rgb_interp if k == "rgb" else cv2.INTER_NEAREST
        out[k] = cv2.resize(sample[k], (size, size), interpolation=interp)
    return out


def rotate_angles(sample: dict, angle_deg: float) -> dict:
    """The grasp angles of a sample whose image was rotated `angle_deg` counter-clockwise: theta -> theta + phi
    (wrapped to [-pi/2, pi/2)) on grasp pixels; the bins re-bin their centres, 'angle_rad' is exact."""
    out = dict(sample)
    phi = np.deg2rad(angle_deg)
    grasp = out["owner"] > 0 if "owner" in out else None
    if grasp is None:
        return out
    if "angle" in out:  # a bin's new bin depends on the bin only: one lookup table over the uint8 values
        lut = angle_to_bin(angle_bin_centres()[np.minimum(np.arange(256), NUM_ANGLE_BINS - 1)] + phi)
        angle = out["angle"]
        if angle.dtype == np.uint8:
            out["angle"] = where_grasp(out["owner"], cv2.LUT(angle, lut), angle)
        else:
            out["angle"] = np.where(grasp, lut[np.minimum(angle, NUM_ANGLE_BINS - 1)], angle).astype(angle.dtype)
    if "angle_rad" in out:
        out["angle_rad"] = np.where(grasp, wrap_angle(out["angle_rad"] + phi), out["angle_rad"]).astype(np.float32)
    return out


def scale_rotate_geometry(shape: tuple[int, int], scale: float, angle_deg: float) -> tuple[int, int, np.ndarray]:
    """(rows, cols, 2x3 matrix) of ASGNet's RandScale + RandRotate of a frame of `shape`: the frame resized to
    round(scale x its sides), then rotated `angle_deg` counter-clockwise about the resized frame's centre."""
    h, w = shape[:2]
    nh, nw = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
    return nh, nw, cv2.getRotationMatrix2D((nw / 2, nh / 2), angle_deg, 1.0)


def scale_rotate_image(image: np.ndarray, key: str, geometry: tuple[int, int, np.ndarray], angle_deg: float,
                       region: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The image `key` of a sample resized and rotated as `geometry` (`scale_rotate_geometry`) says: RGB linear,
    maps nearest, padded as `pad_to` pads. `region` (r0, r1, c0, c1): only those rows / columns of the result,
    by a warp whose translation is shifted by (c0, r0) (the same pixels as cutting the whole warp; tested)."""
    nh, nw, m = geometry
    interp = cv2.INTER_LINEAR if key == "rgb" else cv2.INTER_NEAREST
    out = cv2.resize(image, (nw, nh), interpolation=interp)
    r0, r1, c0, c1 = region if region is not None else (0, nh, 0, nw)
    if angle_deg == 0.0:
        return out[r0:r1, c0:c1]
    shifted = m - np.array([[0.0, 0.0, c0], [0.0, 0.0, r0]])
    pad = _pad_value(key)
    return cv2.warpAffine(out, shifted, (c1 - c0, r1 - r0), flags=interp, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=pad if isinstance(pad, tuple) else (pad,) * 4)


def scale_rotate_sample(sample: dict, scale: float, angle_deg: float) -> dict:
    """Every image of a query sample scaled then rotated `angle_deg` counter-clockwise about the centre
    (`scale_rotate_image`, ASGNet's RandScale + RandRotate); the grasp angles turn with the image
    (`rotate_angles`); widths are metric and stay."""
    geometry = scale_rotate_geometry(sample["rgb"].shape, scale, angle_deg)
    out = dict(sample)
    for k in image_keys(sample):
        out[k] = scale_rotate_image(sample[k], k, geometry, angle_deg)
    return rotate_angles(out, angle_deg) if angle_deg != 0.0 else out


def augmented_crop(sample: dict, keep: str | None, crop: int, rng: np.random.Generator,
                   scale_angle: tuple[float, float] | None, blur: bool, flip_axes: tuple[int, ...]) -> dict:
    """The random crop x crop training crop of `sample` after (in this order) `scale_rotate_sample` (unless
    `scale_angle` is None), `blur_rgb` (if `blur`), `flip_sample` along each of `flip_axes` and `pad_to` crop:
    the window is `crop_window`'s over the pixels > 0 of image `keep` (the target mask, an image padded with 0;
    None = any window) taken through the same steps. Only the window's pixels are made, plus `BLUR_MARGIN` px
    for the blur, trimmed after: the whole-frame chain's crop, bit for bit (tested), at a fraction of its cost."""
    h, w = sample["rgb"].shape[:2]
    scale, angle = scale_angle if scale_angle is not None else (1.0, 0.0)
    geometry = scale_rotate_geometry((h, w), scale, angle) if scale_angle is not None else (h, w, None)
    nh, nw = geometry[:2]

    def frame(key: str, image: np.ndarray, region=None) -> np.ndarray:  # the scaled / rotated frame's pixels
        if scale_angle is None:
            r0, r1, c0, c1 = region if region is not None else (0, h, 0, w)
            return image[r0:r1, c0:c1]
        return scale_rotate_image(image, key, geometry, angle, region)

    mask = kept = None
    if keep is not None:  # the whole frame of the mask; its window's pixels are cut from it below
        mask = kept = frame(keep, sample[keep])
        for axis in flip_axes:
            mask = flip_image(mask, axis)
    top, left = crop_window((max(nh, crop), max(nw, crop)), mask, (crop, crop), rng)
    r0, r1, c0, c1 = top, min(top + crop, nh), left, min(left + crop, nw)  # the window's pixels of the frame
    if 0 in flip_axes:
        r0, r1 = nh - r1, nh - r0
    if 1 in flip_axes:
        c0, c1 = nw - c1, nw - c0
    out = dict(sample)
    for k in image_keys(sample):
        if k == "rgb" and blur:  # blurred with a margin of frame pixels around the window, then trimmed
            b0, b1 = max(0, r0 - BLUR_MARGIN), min(nh, r1 + BLUR_MARGIN)
            a0, a1 = max(0, c0 - BLUR_MARGIN), min(nw, c1 + BLUR_MARGIN)
            out[k] = blur_rgb(frame(k, sample[k], (b0, b1, a0, a1)))[r0 - b0:r1 - b0, c0 - a0:c1 - a0]
        else:
            out[k] = kept[r0:r1, c0:c1] if k == keep else frame(k, sample[k], (r0, r1, c0, c1))
    if angle != 0.0:
        out = rotate_angles(out, angle)
    for axis in flip_axes:
        out = flip_sample(out, axis)
    return pad_to(out, crop, crop)


def draw_scale_rotate(rng: np.random.Generator, scale_range=(0.8, 1.25), rotate_deg: float = 10.0) -> tuple[float, float]:
    """ASGNet's draws: scale U[0.8, 1.25]; rotation U[-10, 10] deg with p = 0.5, else 0."""
    scale = float(rng.uniform(*scale_range))
    angle = float(rng.uniform(-rotate_deg, rotate_deg)) if rng.random() < 0.5 else 0.0
    return scale, angle


def augment_query(sample: dict, target_mask: np.ndarray | None, crop: int, size: int,
                  rng: np.random.Generator | None, depth_span_mm: int = 400, scale_rotate: bool = False,
                  view: str = "crop") -> dict:
    """Query views: `sample` holds rgb (H,W,3), depth (H,W) mm (optional) and maps; rng None = deterministic
    eval view, the `view` of `VIEWS` ('letterbox': the whole frame letterboxed to `crop`, then resized to `size`).

    `target_mask` (H, W) bool (the target's pixels, or None) drives the 85 % crop rule; it is carried as
    'keep' so it follows the flips. `scale_rotate` (training only) first applies ASGNet's scale / rotation
    (`draw_scale_rotate`), as upstream's few-shot training does to its query.
    """
    has_depth = "depth" in sample  # the few-shot stage's items carry RGB and the target mask only
    if rng is None and view == "letterbox":
        s = dict(sample, depth=sample["depth"].astype(np.float32)) if has_depth else dict(sample)
        return resize_sample(letterbox_sample(s, crop), size)
    s = dict(sample)
    if has_depth and s["depth"].dtype != np.uint16:  # decoded uint16 depth stays so through the nearest warps
        s["depth"] = s["depth"].astype(np.float32)
    if rng is None:
        top, left, crop = view_window(s["rgb"].shape, target_mask, crop)
        s = crop_sample(pad_to(s, crop, crop), top, left, (crop, crop))
    else:  # the draws in upstream's order (module docstring), then the crop of their result
        scale_angle = draw_scale_rotate(rng) if scale_rotate else None
        blur = rng.random() < 0.5
        flip_axes = tuple(axis for axis in (1, 0) if rng.random() < 0.5)
        shift_mm = int(rng.integers(-depth_span_mm, depth_span_mm + 1)) if depth_span_mm > 0 else None
        if target_mask is not None:  # carried as an image, so that the crop window follows the scale, turns and flips
            s["keep"] = (np.asarray(target_mask) != 0).view(np.uint8)
        s = augmented_crop(s, "keep" if target_mask is not None else None, crop, rng, scale_angle, blur, flip_axes)
        s.pop("keep", None)
        if shift_mm is not None and has_depth:  # pointwise, and 0 (missing, padding) stays 0: crop or frame alike
            s["depth"] = translate_depth(s["depth"], shift_mm)
    s = resize_sample(s, size)
    if has_depth:
        s["depth"] = s["depth"].astype(np.float32, copy=False)
    return s


def letterbox_size(h: int, w: int, side: int) -> tuple[int, int]:
    """ASGNet's ``test_Resize`` content size (rows, cols): the long side to `side`, the other scaled by
    ``side / long`` and truncated, then both floored to a multiple of 8 (720 x 1280 at 721 -> 400 x 720)."""
    if h >= w:
        nh, nw = side, int(w * (side * 1.0 / h))
    else:
        nh, nw = int(h * (side * 1.0 / w)), side
    nh, nw = nh - nh % 8, nw - nw % 8
    if nh < 1 or nw < 1:
        raise ValueError(f"letterbox: a {h} x {w} frame at side {side} leaves a {nh} x {nw} image (sides are "
                         "floored to a multiple of 8); use a larger data.crop_size")
    return nh, nw


def letterbox_sample(sample: dict, side: int) -> dict:
    """Every image of `sample` letterboxed as ASGNet validates: resized to `letterbox_size` (RGB linear, maps
    nearest) at the top-left of a side x side canvas, padded with 0 (RGB in raw pixels, as ASGNet's
    ``np.zeros`` canvas; depth and maps) and 255 for the few-shot label (ignored by the IoU and the loss)."""
    h, w = sample["rgb"].shape[:2]
    nh, nw = letterbox_size(h, w, int(side))
    out = dict(sample)
    for k in image_keys(sample):
        v = sample[k]
        canvas = np.full((side, side) + v.shape[2:], IGNORE_LABEL if k == "fss_label" else 0, v.dtype)
        r = cv2.resize(v, (nw, nh), interpolation=cv2.INTER_LINEAR if k == "rgb" else cv2.INTER_NEAREST)
        canvas[:nh, :nw] = r.reshape((nh, nw) + v.shape[2:])
        out[k] = canvas
    return out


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
                    scale_range=(0.8, 1.25), rotate_deg: float = 10.0,
                    letterbox_side: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One support view: (size, size, 3) uint8 RGB and (size, size) uint8 mask (1 = target, 0 = not).

    Training crops a square of the *unscaled* frame's short side from the scaled frame (padded when scaled
    down), so the scale draw zooms the view as upstream's fixed-size crop does. `letterbox_side` (rng None
    only): the whole frame letterboxed to that side (the 'letterbox' view; padding is not target).
    """
    if rng is None and letterbox_side is not None:
        s = resize_sample(letterbox_sample({"rgb": rgb, "label": mask}, letterbox_side), size)
        return s["rgb"].astype(np.uint8), (s["label"] > 0).astype(np.uint8)
    crop = min(rgb.shape[:2])
    s = {"rgb": np.ascontiguousarray(rgb), "label": np.ascontiguousarray(mask)}  # OpenCV needs row-major arrays
    if rng is None:  # evaluation: a square holding the whole mask
        top, left, crop = view_window(rgb.shape, mask > 0, crop)
        cut = crop_sample(pad_to(s, crop, crop), top, left, (crop, crop))
    else:
        scale_angle = draw_scale_rotate(rng, scale_range, rotate_deg)
        blur = rng.random() < 0.5
        flip_axes = (1,) if rng.random() < 0.5 else ()
        cut = augmented_crop(s, "label", crop, rng, scale_angle, blur, flip_axes)
    s = resize_sample(cut, size)
    out = (s["label"] > 0).astype(np.uint8)
    if rng is None and not out.any() and cut["label"].any():  # a mask too small for the nearest resize
        area = cv2.resize((cut["label"] > 0).astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
        out = (area >= area.max()).astype(np.uint8)
    return s["rgb"].astype(np.uint8, copy=False), out
