"""GraspNet 7-DoF labels -> 6-DoF grasp rows -> planar rectangles, vectorised.

Two routes to the same rectangles:

* ``load_grasps_6d`` enumerates every valid (point, view, angle, depth) grasp of a frame, exactly as
  graspnetAPI's ``loadGrasp(format='6d')`` does (same rows, same order, same float32 values), and
  ``rects_from_grasps_6d`` projects them as ``GraspGroup.to_rect_grasp_group`` does. That is the
  reference route; it is slow because it builds ~10^6-10^7 rows per frame.
* ``load_rects`` / ``scene_rects`` first keep only the *views* whose approach axis lies in the cone around
  the camera's +z (only ~0.5 % of the 300 views survive a 0.99 cosine), and only then expand angles and
  depths. The per-view approach axis does not depend on the in-plane angle (column 0 of the gripper
  rotation is the normalised approach vector, exactly, in floating point too), so the kept rows and their
  values are those of the reference route. ``scene_rects`` also walks a scene object by object, so peak
  memory is one object's labels, not the frame's.

Conventions (graspnetAPI's): views are a Fibonacci lattice, approach = -view; gripper frame x = approach,
y = closing direction, z = jaw height; score = 1.1 - mu and a grasp is kept iff 0 < mu <= fric_coef_thresh
and it is not scene-colliding. Rect rows are ``[cx, cy, ox, oy, height_px, score, object_id]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

from fsg_jax.data.graspnet import GraspLabels, GraspNetFormatError, GraspNetRoot

NUM_VIEWS, NUM_ANGLES, NUM_DEPTHS = 300, 12, 4
GRASP_HEIGHT = 0.02  # m, jaw thickness
DEPTH_BASE = 0.02  # m, palm inner face behind the grasp point
GRASPNET_API_COS_MIN = 0.99  # to_rect_grasp_group's approach filter: R[2, 0] > 0.99
# graspnetAPI's get_camera_intrinsic(): rounded values, used by its rect <-> 6-DoF conversions.
GRASPNET_API_INTRINSICS = {
    "kinect": np.array([[631.55, 0.0, 638.43], [0.0, 631.21, 366.50], [0.0, 0.0, 1.0]]),
    "realsense": np.array([[927.17, 0.0, 651.32], [0.0, 927.37, 349.62], [0.0, 0.0, 1.0]]),
}


def generate_views(n: int = NUM_VIEWS, phi: float = (np.sqrt(5) - 1) / 2) -> np.ndarray:
    """GraspNet's n Fibonacci-lattice view points on the unit sphere, (n, 3) float32.

    All arithmetic is float32, as graspnetAPI computes it under numpy 1.x (its supported numpy): there
    the float64 scalar `phi` does not upcast the float32 index array. Under numpy 2's promotion rules the
    same upstream line would silently compute in float64; we pin the numpy-1 values.
    """
    f32 = np.float32
    idx = np.arange(n, dtype=f32)
    z = (f32(2) * idx + f32(1)) / f32(n) - f32(1)
    ang = f32(2) * idx * f32(np.pi) * f32(phi)
    r = np.sqrt(f32(1) - z**2)
    return np.stack([r * np.cos(ang), r * np.sin(ang), z], axis=1)


def viewpoint_params_to_matrix(towards: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Gripper rotations (N, 3, 3) float32 from approach vectors (N, 3) and in-plane angles (N,).

    x = towards / |towards|, y0 = normalise(-t_y, t_x, 0) (or (0, 1, 0)), z0 = x cross y0, R = [x|y0|z0] Rx(angle).
    """
    axis_x = np.asarray(towards)
    ones = np.ones(axis_x.shape[0], dtype=axis_x.dtype)
    zeros = np.zeros(axis_x.shape[0], dtype=axis_x.dtype)
    axis_y = np.stack([-axis_x[:, 1], axis_x[:, 0], zeros], axis=-1)
    axis_y[np.linalg.norm(axis_y, axis=-1) == 0] = np.array([0, 1, 0])
    axis_x = axis_x / np.linalg.norm(axis_x, axis=-1, keepdims=True)
    axis_y = axis_y / np.linalg.norm(axis_y, axis=-1, keepdims=True)
    axis_z = np.cross(axis_x, axis_y)
    sin, cos = np.sin(angle), np.cos(angle)
    r1 = np.stack([ones, zeros, zeros, zeros, cos, -sin, zeros, sin, cos], axis=-1).reshape(-1, 3, 3)
    r2 = np.stack([axis_x, axis_y, axis_z], axis=-1)
    return np.matmul(r2, r1).astype(np.float32)


def _transform_points(points: np.ndarray, trans: np.ndarray) -> np.ndarray:
    ones = np.ones([points.shape[0], 1], dtype=points.dtype)
    return np.matmul(trans, np.concatenate([points, ones], axis=-1).T).T[:, :3]


@dataclass(frozen=True)
class ObjectInFrame:
    """One scene object as seen in one frame."""

    index: int  # position in the scene (XML / object_id_list / collision arr_i)
    obj_id: int
    trans: np.ndarray  # T_cam0<-obj, computed as graspnetAPI does: camera_pose @ xml_pose
    camera_pose: np.ndarray  # T_cam0<-camk


def frame_objects(gn: GraspNetRoot, scene_id: int, ann_id: int, camera_poses: np.ndarray | None = None) -> list[ObjectInFrame]:
    """Objects of a frame with their poses from the annotation XML (graspnetAPI's source of poses)."""
    poses = gn.camera_poses(scene_id) if camera_poses is None else camera_poses
    if not 0 <= ann_id < poses.shape[0]:
        raise ValueError(f"ann_id {ann_id} is outside 0..{poses.shape[0] - 1} for scene {scene_id}")
    cam = poses[ann_id]
    return [ObjectInFrame(i, oid, np.dot(cam, mat), cam) for i, (oid, mat) in enumerate(gn.annotation_poses(scene_id, ann_id))]


def _valid_mask(scores: np.ndarray, collision: np.ndarray | None, fric_coef_thresh: float) -> np.ndarray:
    # graspnetAPI compares its float32 mu with the threshold under numpy 1.x value-based casting, i.e. in
    # float32, whatever the threshold's type. Under numpy 2 a np.float64 threshold would promote the
    # comparison to float64 and drop the mu == float32(t) entries for t in {0.1, 0.2, 0.3, 0.4, 0.6, 0.8}
    # (float32(0.4) > 0.4), so pin the float32 comparison explicitly.
    thresh = np.float32(fric_coef_thresh)
    mask = (scores <= thresh) & (scores > 0)
    if collision is not None:
        mask &= ~collision
    return mask


def _rows_6d(labels: GraspLabels, obj: ObjectInFrame, views: np.ndarray, p, v, a, d) -> np.ndarray:
    """17-column float32 rows for the selected label entries, with graspnetAPI's arithmetic."""
    inv_cam = np.linalg.inv(obj.camera_pose)
    pts = _transform_points(labels.points[p], obj.trans)
    pts = _transform_points(pts, inv_cam)
    off = labels.offsets[p, v, a, d]
    mu = labels.scores[p, v, a, d]
    rs = viewpoint_params_to_matrix(-views[v], off[:, 0])
    rs = np.matmul(obj.trans[np.newaxis, :3, :3], rs)
    rs = np.matmul(inv_cam[np.newaxis, :3, :3], rs)
    n = mu.shape[0]
    return np.hstack(
        [
            (1.1 - mu).reshape(-1, 1),
            off[:, 2].reshape(-1, 1),
            GRASP_HEIGHT * np.ones((n, 1)),
            off[:, 1].reshape(-1, 1),
            rs.reshape(-1, 9),
            pts,
            obj.obj_id * np.ones((n, 1), dtype=np.int32),
        ]
    ).astype(np.float32)


def _check_collision(collision: list[np.ndarray], obj: ObjectInFrame, labels: GraspLabels, gn: GraspNetRoot, scene_id: int):
    if obj.index >= len(collision):
        raise GraspNetFormatError(
            f"{gn.collision_label_path(scene_id)} (GraspNet collision labels) has {len(collision)} arrays but the "
            f"frame's annotation lists object #{obj.index} (id {obj.obj_id})"
        )
    coll = collision[obj.index]
    if coll.shape != labels.scores.shape:
        raise GraspNetFormatError(
            f"{gn.collision_label_path(scene_id)} (GraspNet collision labels): arr_{obj.index} has shape {coll.shape}, "
            f"but object {obj.obj_id}'s grasp labels have {labels.scores.shape}"
        )
    return coll


def load_grasps_6d(root, scene_id: int, ann_id: int, camera: str = "kinect", fric_coef_thresh: float = 0.4) -> np.ndarray:
    """All valid 6-DoF grasps of a frame, (N, 17) float32, graspnetAPI's rows and order.

    Columns: ``[score, width, height, depth, R (9, row-major), t (3), object_id]`` in the camera frame of
    frame `ann_id`; score = 1.1 - mu; kept iff ``0 < mu <= fric_coef_thresh`` and not scene-colliding.
    """
    gn = root if isinstance(root, GraspNetRoot) else GraspNetRoot(root, camera)
    views = generate_views()
    collision = gn.collision_labels(scene_id)
    out = [np.zeros((0, 17), np.float32)]
    for obj in frame_objects(gn, scene_id, ann_id):
        labels = gn.grasp_labels(obj.obj_id)
        coll = _check_collision(collision, obj, labels, gn, scene_id)
        p, v, a, d = np.nonzero(_valid_mask(labels.scores, coll, fric_coef_thresh))
        out.append(_rows_6d(labels, obj, views, p, v, a, d))
    return np.concatenate(out)


def rects_from_grasps_6d(grasps: np.ndarray, intrinsics: np.ndarray, cos_min: float | None = GRASPNET_API_COS_MIN) -> np.ndarray:
    """Project 6-DoF rows to rect rows ``[cx, cy, ox, oy, height_px, score, object_id]`` (float32).

    graspnetAPI's ``to_rect_grasp_group``: keep rows with ``R[2, 0] > cos_min`` (None: keep all), key
    points K0 = (-0.02, 0, 0), K1 = (-0.02, -w/2, 0), K2/K3 = (-0.02, -w/2, +-0.01) in the gripper frame,
    mapped by R, t and projected with the pinhole `intrinsics`. Returns an empty (0, 7) array when nothing
    is left (graspnetAPI returns None).
    """
    g = np.asarray(grasps, np.float64)  # graspnetAPI holds its float32 rows in a float64 array
    rot = g[:, 4:13].reshape(-1, 3, 3)
    if cos_min is not None:
        keep = rot[:, 2, 0] > cos_min
        g, rot = g[keep], rot[keep]
    if g.shape[0] == 0:
        return np.zeros((0, 7), np.float32)
    kp = np.zeros((g.shape[0], 4, 3), dtype=np.float32)
    kp[:, :, 0] -= DEPTH_BASE
    kp[:, 1:, 1] -= g[:, 1][:, np.newaxis] / 2
    kp[:, 2, 2] += GRASP_HEIGHT / 2
    kp[:, 3, 2] -= GRASP_HEIGHT / 2
    kp = np.matmul(rot, kp.transpose(0, 2, 1)).transpose(0, 2, 1) + g[:, 13:16][:, np.newaxis, :]
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    uv = np.stack([kp[..., 0] / kp[..., 2] * fx + cx, kp[..., 1] / kp[..., 2] * fy + cy], axis=-1)
    heights = np.linalg.norm(uv[:, 2] - uv[:, 3], axis=-1, keepdims=True)
    return np.concatenate([uv[:, 0], uv[:, 1], heights, g[:, 0:1], g[:, 16:17]], axis=-1).astype(np.float32)


@dataclass(frozen=True)
class FrameRects:
    """Planar grasps of one frame. `rects` (M, 7) float32; per-row metric width and label indices."""

    rects: np.ndarray
    widths_m: np.ndarray  # (M,) float32 gripper opening in metres (the label's width)
    depths_m: np.ndarray  # (M,) float32 label depth (0.01..0.04)
    index: np.ndarray  # (M, 5) int32: scene object index, point, view, angle, depth

    @staticmethod
    def empty() -> "FrameRects":
        return FrameRects(np.zeros((0, 7), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, 5), np.int32))

    @staticmethod
    def concat(parts: Sequence["FrameRects"]) -> "FrameRects":
        parts = [FrameRects.empty(), *parts]
        return FrameRects(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("rects", "widths_m", "depths_m", "index")))


def resolve_intrinsics(gn: GraspNetRoot, scene_id: int, intrinsics, approach_cos_min) -> np.ndarray:
    """'camK' -> the scene's camK.npy; 'graspnetapi' -> graspnetAPI's rounded table; or a 3x3 array.

    None means 'graspnetapi' when `approach_cos_min` is given (reproducing to_rect_grasp_group exactly
    needs its projection too) and 'camK' otherwise.
    """
    if intrinsics is None:
        intrinsics = "graspnetapi" if approach_cos_min is not None else "camK"
    if isinstance(intrinsics, str):
        if intrinsics == "camK":
            return np.asarray(gn.camK(scene_id), np.float64)
        if intrinsics == "graspnetapi":
            return GRASPNET_API_INTRINSICS[gn.camera]
        raise ValueError(f"intrinsics must be 'camK', 'graspnetapi' or a 3x3 array, got {intrinsics!r}")
    k = np.asarray(intrinsics, np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3, got shape {k.shape}")
    return k


def _cone_views(obj: ObjectInFrame, views: np.ndarray, cos_min: float, strict: bool) -> np.ndarray:
    """Indices of the views whose camera-frame approach z passes the cone test.

    Column 0 of every gripper rotation of a view is the same normalised approach vector (Rx(angle) keeps
    the x axis), so it is computed once per view, with the same float32 -> float64 chain as the rows.
    """
    r = viewpoint_params_to_matrix(-views, np.zeros(views.shape[0], np.float32))
    r = np.matmul(obj.trans[np.newaxis, :3, :3], r)
    r = np.matmul(np.linalg.inv(obj.camera_pose)[np.newaxis, :3, :3], r)
    z = r[:, 2, 0].astype(np.float32).astype(np.float64)
    return np.nonzero(z > cos_min if strict else z >= cos_min)[0]


def _dedupe_depth_copies(rects: np.ndarray, widths: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Mask of rows that are not an exact copy (rect row and metric width) of an earlier depth of the same
    (object, point, view, angle). Rows come in C order, so the depth copies of one grasp are adjacent.
    """
    keep = np.ones(rects.shape[0], bool)
    for lag in range(1, NUM_DEPTHS):
        same = np.zeros(rects.shape[0], bool)
        same[lag:] = ((idx[lag:, :4] == idx[:-lag, :4]).all(axis=1) & (rects[lag:] == rects[:-lag]).all(axis=1)
                      & (widths[lag:] == widths[:-lag]))
        keep &= ~same
    return keep


def object_rects(
    labels: GraspLabels,
    collision: np.ndarray | None,
    obj: ObjectInFrame,
    intrinsics: np.ndarray,
    *,
    fric_coef_thresh: float = 1.0,
    cos_min: float = float(np.cos(0.1)),
    strict: bool = False,
    views: np.ndarray | None = None,
    dedupe: bool = True,
) -> FrameRects:
    """Rects of one object in one frame, filtering views by the approach cone before expanding."""
    views = generate_views() if views is None else views
    kept_views = _cone_views(obj, views, cos_min, strict)
    if kept_views.size == 0:
        return FrameRects.empty()
    sub_scores = labels.scores[:, kept_views]
    sub_coll = None if collision is None else collision[:, kept_views]
    p, vk, a, d = np.nonzero(_valid_mask(sub_scores, sub_coll, fric_coef_thresh))
    v = kept_views[vk]
    rows = _rows_6d(labels, obj, views, p, v, a, d)
    rects = rects_from_grasps_6d(rows, intrinsics, cos_min=None)
    idx = np.stack([np.full_like(p, obj.index), p, v, a, d], axis=1).astype(np.int32)
    keep = _dedupe_depth_copies(rects, rows[:, 1], idx) if dedupe else np.ones(rects.shape[0], bool)
    return FrameRects(rects[keep], rows[keep, 1], rows[keep, 3], idx[keep])


def _cone(max_approach_angle: float, approach_cos_min: float | None) -> tuple[float, bool]:
    if approach_cos_min is not None:
        return float(approach_cos_min), True  # graspnetAPI's strict R[2,0] > cos
    if not 0 <= max_approach_angle <= np.pi:
        raise ValueError(f"max_approach_angle must be in [0, pi] radians, got {max_approach_angle}")
    return float(np.cos(max_approach_angle)), False  # angle <= max  <=>  cos >= cos(max)


def load_frame_rects(
    root,
    scene_id: int,
    ann_id: int,
    camera: str = "kinect",
    fric_coef_thresh: float = 1.0,
    max_approach_angle: float = 0.1,
    approach_cos_min: float | None = None,
    intrinsics=None,
) -> FrameRects:
    """Rects of one frame with widths and label indices (see `load_rects`)."""
    gn = root if isinstance(root, GraspNetRoot) else GraspNetRoot(root, camera)
    [(_, rects)] = scene_rects(gn, scene_id, [ann_id], fric_coef_thresh, max_approach_angle, approach_cos_min, intrinsics)
    return rects


def load_rects(
    root,
    scene_id: int,
    ann_id: int,
    camera: str = "kinect",
    fric_coef_thresh: float = 1.0,
    max_approach_angle: float = 0.1,
    approach_cos_min: float | None = None,
    intrinsics=None,
    return_widths: bool = False,
):
    """Planar grasp rects of a frame, (M, 7) float32 ``[cx, cy, ox, oy, height_px, score, object_id]``.

    Approach filter: the angle between the gripper approach axis and the camera +z is at most
    `max_approach_angle` (the paper: 0.1 rad). Passing ``approach_cos_min`` instead applies graspnetAPI's
    strict ``R[2, 0] > approach_cos_min``; with 0.99 (and the default intrinsics) the result is
    graspnetAPI's ``loadGrasp(..., fric_coef_thresh).to_rect_grasp_group(camera)``, minus its duplicate
    depth copies, in the same order. `intrinsics`: see `resolve_intrinsics` (default camK of the frame).
    With ``return_widths`` also returns each rect's metric gripper width (m).
    """
    fr = load_frame_rects(root, scene_id, ann_id, camera, fric_coef_thresh, max_approach_angle, approach_cos_min, intrinsics)
    return (fr.rects, fr.widths_m) if return_widths else fr.rects


def scene_rects(
    gn: GraspNetRoot,
    scene_id: int,
    ann_ids: Sequence[int] | None = None,
    fric_coef_thresh: float = 1.0,
    max_approach_angle: float = 0.1,
    approach_cos_min: float | None = None,
    intrinsics=None,
) -> Iterator[tuple[int, FrameRects]]:
    """(ann_id, FrameRects) for the frames of a scene, computed object-major.

    Each object's labels are loaded once for all frames and dropped before the next object, so peak
    memory is one object's labels plus the frames' rects. Object order within a frame is the scene order,
    as in `load_rects`, so the results are identical.
    """
    ann_ids = gn.ann_ids(scene_id) if ann_ids is None else list(ann_ids)
    cos_min, strict = _cone(max_approach_angle, approach_cos_min)
    k = resolve_intrinsics(gn, scene_id, intrinsics, approach_cos_min)
    camera_poses = gn.camera_poses(scene_id)
    collision = gn.collision_labels(scene_id)
    views = generate_views()
    objects = {ann: frame_objects(gn, scene_id, ann, camera_poses) for ann in ann_ids}
    scene_order = gn.object_ids(scene_id)
    parts: dict[int, list[FrameRects]] = {ann: [] for ann in ann_ids}
    for index, obj_id in enumerate(scene_order):
        in_frames = [(ann, o) for ann in ann_ids for o in objects[ann] if o.index == index]
        if not in_frames:
            continue
        was_cached = gn.is_cached(obj_id)
        labels = gn.grasp_labels(obj_id)
        for ann, obj in in_frames:
            if obj.obj_id != obj_id:
                raise GraspNetFormatError(
                    f"{gn.frame_path(scene_id, 'annotations', ann)}: object #{index} is id {obj.obj_id}, "
                    f"but object_id_list.txt says {obj_id}"
                )
            coll = _check_collision(collision, obj, labels, gn, scene_id)
            parts[ann].append(object_rects(labels, coll, obj, k, fric_coef_thresh=fric_coef_thresh, cos_min=cos_min, strict=strict, views=views))
        del labels
        if not was_cached:  # drop what we loaded: peak memory stays one object's labels
            gn.evict(obj_id)
    for ann in ann_ids:
        yield ann, FrameRects.concat(parts[ann])
