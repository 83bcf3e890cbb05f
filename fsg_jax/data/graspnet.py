"""Reader for the GraspNet-1Billion on-disk layout (real data and our synthetic data alike).

    <root>/scenes/scene_%04d/{object_id_list.txt, rs_wrt_kn.npy, <camera>/...}
    <root>/scenes/scene_%04d/<camera>/{rgb,depth,label}/%04d.png, meta/%04d.mat, annotations/%04d.xml,
                                     camK.npy, camera_poses.npy, cam0_wrt_table.npy, [rect/%04d.npy]
    <root>/models/%03d/nontextured.ply
    <root>/grasp_label/%03d_labels.npz
    <root>/collision_label/scene_%04d/collision_labels.npz

Every loader names the file and what it is when that file is missing or malformed
(`GraspNetFormatError`, a ValueError; missing files raise FileNotFoundError). Arrays are loaded with
``allow_pickle=False``. Grasp labels are loaded lazily and kept in a small LRU cache: real GraspNet labels
are ~0.5-1 GB per object, so the cache holds few objects (``label_cache_size``).
"""

from __future__ import annotations

import collections
import os
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from typing import Iterable, Sequence

import cv2
import numpy as np
import scipy.io

CAMERAS = ("kinect", "realsense")
NUM_SCENES = 190
SPLITS: dict[str, range] = {
    "train": range(0, 100),
    "test_seen": range(100, 130),
    "test_similar": range(130, 160),
    "test_novel": range(160, 190),
    "test": range(100, 190),
    "all": range(0, 190),
}
SPLIT_ORDER = ("train", "test_seen", "test_similar", "test_novel")  # the four disjoint splits, in scene order
IMAGE_SHAPE = (720, 1280)  # (H, W) of both GraspNet cameras
KINECT_K = np.array([[631.54864502, 0.0, 638.43517329], [0.0, 631.20751953, 366.49904066], [0.0, 0.0, 1.0]])
KINECT_SIZE = IMAGE_SHAPE[::-1]  # (W, H) of the frames KINECT_K describes


def kinect_camk(size: tuple[int, int]) -> np.ndarray:
    """KINECT_K scaled to an image of `size` = (W, H) resampled from the full frame."""
    k = np.array(KINECT_K, np.float64)
    k[0] *= size[0] / KINECT_SIZE[0]
    k[1] *= size[1] / KINECT_SIZE[1]
    return k


class GraspNetFormatError(ValueError):
    """A GraspNet file exists but does not hold what the format says."""


def split_scene_ids(split: str | Sequence[int]) -> list[int]:
    """Scene ids of a named split (train, test_seen, test_similar, test_novel, test, all) or a custom list."""
    if isinstance(split, str):
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {sorted(SPLITS)} or a list of scene ids")
        return list(SPLITS[split])
    ids = [int(s) for s in split]
    bad = [s for s in ids if s < 0]
    if bad:
        raise ValueError(f"scene ids must be >= 0, got {bad}")
    return ids


def scene_split(scene_id: int) -> str:
    """The GraspNet split a scene id belongs to."""
    for name in ("train", "test_seen", "test_similar", "test_novel"):
        if scene_id in SPLITS[name]:
            return name
    raise ValueError(f"scene id {scene_id} is outside GraspNet's 0..189")


@dataclass(frozen=True)
class GraspLabels:
    """One object's raw grasp labels (object frame). Shapes: P points, 300 views, 12 angles, 4 depths."""

    points: np.ndarray  # (P, 3) float32, metres
    offsets: np.ndarray  # (P, 300, 12, 4, 3) float32: in-plane angle (rad), depth (m), width (m)
    scores: np.ndarray  # (P, 300, 12, 4) float32: minimum friction coefficient mu, -1 = invalid

    @property
    def nbytes(self) -> int:
        return self.points.nbytes + self.offsets.nbytes + self.scores.nbytes


def _require(path: str, what: str) -> str:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} ({what}) is missing — is the dataset root right?")
    return path


def read_png(path: str, what: str, *, channels: int, dtype: type, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a PNG with cv2 (unchanged bit depth), checking channels, dtype and (H, W)."""
    _require(path, what)
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise GraspNetFormatError(f"{path} ({what}) is not a readable PNG")
    got_channels = 1 if img.ndim == 2 else img.shape[2]
    if got_channels != channels:
        raise GraspNetFormatError(f"{path} ({what}) has {got_channels} channels, expected {channels}")
    if channels == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if dtype is np.uint8 and img.dtype != np.uint8:
        raise GraspNetFormatError(f"{path} ({what}) is {img.dtype}, expected 8-bit")
    if dtype is np.uint16:
        if img.dtype not in (np.uint8, np.uint16):
            raise GraspNetFormatError(f"{path} ({what}) is {img.dtype}, expected unsigned 16-bit")
        img = img.astype(np.uint16)
    if shape is not None and img.shape[:2] != tuple(shape):
        raise GraspNetFormatError(f"{path} ({what}) is {img.shape[1]}x{img.shape[0]}, expected {shape[1]}x{shape[0]}")
    return img


def load_npy(path: str, what: str, shape: tuple | None = None) -> np.ndarray:
    """np.load without pickles; `shape` may use -1 for a free axis."""
    _require(path, what)
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise GraspNetFormatError(f"{path} ({what}) is not a readable .npy file: {err}") from err
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s == -1 or s == a for s, a in zip(shape, arr.shape))
        if not ok:
            raise GraspNetFormatError(f"{path} ({what}) has shape {arr.shape}, expected {shape} (-1 = any)")
    return arr


def _npz_members(path: str, what: str, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    _require(path, what)
    try:
        with np.load(path, allow_pickle=False) as data:
            names = list(data.files) if keys is None else list(keys)
            missing = [k for k in names if k not in data.files]
            if missing:
                raise GraspNetFormatError(f"{path} ({what}) lacks the arrays {missing} (has {data.files})")
            return {k: data[k] for k in names}
    except GraspNetFormatError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as err:
        raise GraspNetFormatError(f"{path} ({what}) is truncated or not a readable .npz: {err}") from err


# ----------------------------------------------------------------------------------------------------------
# Rotations as transforms3d computes them (graspnetAPI's XML path: quaternion -> Euler 'sxyz' degrees ->
# matrix). Written out here so the XML poses are the *same numbers* graspnetAPI gets, without the dependency.


def quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    """w, x, y, z quaternion (need not be unit) -> 3x3 rotation, float64."""
    w, x, y, z = (float(v) for v in q)
    nq = w * w + x * x + y * y + z * z
    if nq < np.finfo(np.float64).eps:
        return np.eye(3)
    s = 2.0 / nq
    X, Y, Z = x * s, y * s, z * s
    wX, wY, wZ = w * X, w * Y, w * Z
    xX, xY, xZ = x * X, x * Y, x * Z
    yY, yZ, zZ = y * Y, y * Z, z * Z
    return np.array(
        [[1.0 - (yY + zZ), xY - wZ, xZ + wY], [xY + wZ, 1.0 - (xX + zZ), yZ - wX], [xZ - wY, yZ + wX, 1.0 - (xX + yY)]]
    )


def matrix_to_euler_sxyz(m: np.ndarray) -> tuple[float, float, float]:
    """Static-frame x-y-z Euler angles of a rotation (transforms3d's 'sxyz' convention)."""
    eps4 = np.finfo(float).eps * 4.0
    cy = np.sqrt(m[0, 0] * m[0, 0] + m[1, 0] * m[1, 0])
    if cy > eps4:
        ax = np.arctan2(m[2, 1], m[2, 2])
        ay = np.arctan2(-m[2, 0], cy)
        az = np.arctan2(m[1, 0], m[0, 0])
    else:
        ax = np.arctan2(-m[1, 2], m[1, 1])
        ay = np.arctan2(-m[2, 0], cy)
        az = 0.0
    return float(ax), float(ay), float(az)


def euler_sxyz_to_matrix(ai: float, aj: float, ak: float) -> np.ndarray:
    """Inverse of `matrix_to_euler_sxyz`."""
    si, sj, sk = np.sin(ai), np.sin(aj), np.sin(ak)
    ci, cj, ck = np.cos(ai), np.cos(aj), np.cos(ak)
    cc, cs = ci * ck, ci * sk
    sc, ss = si * ck, si * sk
    return np.array(
        [[cj * ck, sj * sc - cs, sj * cc + ss], [cj * sk, sj * ss + cc, sj * cs - sc], [-sj, cj * si, cj * ci]]
    )


def pose_from_xml_entry(position: Sequence[float], quat_wxyz: Sequence[float]) -> np.ndarray:
    """4x4 float32 pose exactly as graspnetAPI's xmlReader + parse_posevector build it."""
    angles_deg = [a * (180.0 / np.pi) for a in matrix_to_euler_sxyz(quat_to_matrix(quat_wxyz))]
    alpha, beta, gamma = (a / 180.0 * np.pi for a in angles_deg)
    mat = np.zeros((4, 4), np.float32)
    mat[:3, :3] = euler_sxyz_to_matrix(alpha, beta, gamma)
    mat[:3, 3] = position
    mat[3, 3] = 1
    return mat


def parse_annotation_xml(path: str) -> list[tuple[int, np.ndarray]]:
    """[(object_id, 4x4 float32 pose in this frame's camera)] in file order; children read by position."""
    _require(path, "GraspNet annotation XML")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise GraspNetFormatError(f"{path} (GraspNet annotation XML) is not well-formed XML: {err}") from err
    out = []
    for k, obj in enumerate(list(root)):
        children = list(obj)
        if len(children) < 5:
            raise GraspNetFormatError(
                f"{path} (GraspNet annotation XML): object #{k} has {len(children)} children, expected 5 "
                "(obj_id, obj_name, obj_path, pos_in_world, ori_in_world)"
            )
        try:
            obj_id = int(children[0].text)
            pos = [float(v) for v in children[3].text.split()]
            quat = [float(v) for v in children[4].text.split()]
        except (TypeError, ValueError) as err:
            raise GraspNetFormatError(f"{path} (GraspNet annotation XML): object #{k} is malformed: {err}") from err
        if len(pos) != 3 or len(quat) != 4:
            raise GraspNetFormatError(
                f"{path} (GraspNet annotation XML): object #{k} needs 3 position and 4 quaternion values"
            )
        out.append((obj_id, pose_from_xml_entry(pos, quat)))
    return out


@dataclass(frozen=True)
class FrameMeta:
    """Contents of meta/%04d.mat."""

    poses: np.ndarray  # (N, 4, 4) float64 object poses in the camera frame
    object_ids: np.ndarray  # (N,) int64, 0-based (cls_indexes - 1), scene order
    intrinsics: np.ndarray  # (3, 3) float64
    factor_depth: float


class GraspNetRoot:
    """Typed access to one GraspNet-format root for one camera.

    >>> gn = GraspNetRoot('/data/graspnet', camera='kinect')
    >>> for scene in gn.scene_ids('test_novel'):
    ...     for ann in gn.ann_ids(scene):
    ...         depth_mm = gn.depth(scene, ann)
    """

    def __init__(self, root: str | os.PathLike, camera: str = "kinect", label_cache_size: int = 2):
        self.root = os.fspath(root)
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"{self.root} (GraspNet root) is not a directory")
        self.camera = camera
        self.label_cache_size = int(label_cache_size)
        self._labels: collections.OrderedDict[int, GraspLabels] = collections.OrderedDict()

    # ---- paths ----------------------------------------------------------------------------------------
    def scene_dir(self, scene_id: int) -> str:
        return os.path.join(self.root, "scenes", f"scene_{int(scene_id):04d}")

    def camera_dir(self, scene_id: int) -> str:
        return os.path.join(self.scene_dir(scene_id), self.camera)

    def frame_path(self, scene_id: int, kind: str, ann_id: int) -> str:
        ext = {"rgb": "png", "depth": "png", "label": "png", "meta": "mat", "annotations": "xml", "rect": "npy"}[kind]
        return os.path.join(self.camera_dir(scene_id), kind, f"{int(ann_id):04d}.{ext}")

    def grasp_label_path(self, obj_id: int) -> str:
        return os.path.join(self.root, "grasp_label", f"{int(obj_id):03d}_labels.npz")

    def collision_label_path(self, scene_id: int) -> str:
        return os.path.join(self.root, "collision_label", f"scene_{int(scene_id):04d}", "collision_labels.npz")

    def model_path(self, obj_id: int) -> str:
        return os.path.join(self.root, "models", f"{int(obj_id):03d}", "nontextured.ply")

    # ---- enumeration --------------------------------------------------------------------------------
    def available_scene_ids(self) -> list[int]:
        """Scene ids present on disk (with a folder for this camera), sorted."""
        scenes = os.path.join(self.root, "scenes")
        if not os.path.isdir(scenes):
            raise FileNotFoundError(f"{scenes} (GraspNet scenes folder) is missing — is the dataset root right?")
        out = []
        for name in os.listdir(scenes):
            if name.startswith("scene_") and name[6:].isdigit() and os.path.isdir(os.path.join(scenes, name, self.camera)):
                out.append(int(name[6:]))
        return sorted(out)

    def scene_ids(self, split: str | Sequence[int] = "all", only_present: bool = True) -> list[int]:
        """Scene ids of `split`; with `only_present` those missing on disk are skipped (synthetic roots)."""
        ids = split_scene_ids(split)
        if not only_present:
            return ids
        present = set(self.available_scene_ids())
        return [s for s in ids if s in present]

    def ann_ids(self, scene_id: int) -> list[int]:
        """Frame ids of a scene: 0..F-1 with F = len(camera_poses.npy) (256 for real GraspNet)."""
        return list(range(self.camera_poses(scene_id).shape[0]))

    # ---- per-scene files ----------------------------------------------------------------------------
    def object_ids(self, scene_id: int) -> list[int]:
        """object_id_list.txt: 0-based object ids in scene order."""
        path = _require(os.path.join(self.scene_dir(scene_id), "object_id_list.txt"), "GraspNet object id list")
        try:
            with open(path) as f:
                return [int(line) for line in f if line.strip()]
        except ValueError as err:
            raise GraspNetFormatError(f"{path} (GraspNet object id list) has a non-integer line: {err}") from err

    def camK(self, scene_id: int) -> np.ndarray:
        return load_npy(os.path.join(self.camera_dir(scene_id), "camK.npy"), "camera intrinsics camK", (3, 3))

    def camera_poses(self, scene_id: int) -> np.ndarray:
        """(F, 4, 4): pose of frame k's camera w.r.t. frame 0's camera (T_cam0<-camk)."""
        return load_npy(os.path.join(self.camera_dir(scene_id), "camera_poses.npy"), "camera poses", (-1, 4, 4))

    def cam0_wrt_table(self, scene_id: int) -> np.ndarray:
        """(4, 4): pose of frame 0's camera in the table frame (T_table<-cam0)."""
        return load_npy(os.path.join(self.camera_dir(scene_id), "cam0_wrt_table.npy"), "cam0-to-table pose", (4, 4))

    def collision_labels(self, scene_id: int) -> list[np.ndarray]:
        """Scene collision masks, one (P_i, 300, 12, 4) bool array per object in scene order (arr_0..)."""
        path = self.collision_label_path(scene_id)
        members = _npz_members(path, "GraspNet collision labels")
        n = len(members)
        keys = [f"arr_{i}" for i in range(n)]
        if sorted(members) != sorted(keys):
            raise GraspNetFormatError(f"{path} (GraspNet collision labels) should hold arr_0..arr_{n - 1}, has {sorted(members)}")
        return [members[k].astype(bool) for k in keys]

    # ---- per-frame files ----------------------------------------------------------------------------
    def rgb(self, scene_id: int, ann_id: int, shape: tuple[int, int] | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return read_png(self.frame_path(scene_id, "rgb", ann_id), "RGB image", channels=3, dtype=np.uint8, shape=shape)

    def depth(self, scene_id: int, ann_id: int, shape: tuple[int, int] | None = None) -> np.ndarray:
        """(H, W) uint16 depth in millimetres, 0 = missing."""
        return read_png(self.frame_path(scene_id, "depth", ann_id), "depth image", channels=1, dtype=np.uint16, shape=shape)

    def label(self, scene_id: int, ann_id: int, shape: tuple[int, int] | None = None) -> np.ndarray:
        """(H, W) uint8 label: 0 = background, object id + 1 elsewhere."""
        lab = read_png(self.frame_path(scene_id, "label", ann_id), "label image", channels=1, dtype=np.uint16, shape=shape)
        if lab.max(initial=0) > 255:
            raise GraspNetFormatError(f"{self.frame_path(scene_id, 'label', ann_id)} (label image) has values > 255")
        return lab.astype(np.uint8)

    def meta(self, scene_id: int, ann_id: int) -> FrameMeta:
        path = _require(self.frame_path(scene_id, "meta", ann_id), "GraspNet meta file")
        try:
            mat = scipy.io.loadmat(path)
        except Exception as err:  # scipy raises several types for corrupt files
            raise GraspNetFormatError(f"{path} (GraspNet meta file) is not a readable .mat file: {err}") from err
        missing = [k for k in ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth") if k not in mat]
        if missing:
            raise GraspNetFormatError(f"{path} (GraspNet meta file) lacks the keys {missing}")
        poses = np.asarray(mat["poses"], np.float64)
        ids = np.asarray(mat["cls_indexes"]).reshape(-1).astype(np.int64) - 1
        if poses.ndim == 2 and ids.size == 1:
            poses = poses[:, :, None]
        if poses.shape[:2] != (3, 4) or poses.shape[2] != ids.size:
            raise GraspNetFormatError(f"{path} (GraspNet meta file): poses {poses.shape} do not match {ids.size} objects")
        full = np.tile(np.eye(4), (ids.size, 1, 1))
        full[:, :3, :] = np.transpose(poses, (2, 0, 1))
        return FrameMeta(full, ids, np.asarray(mat["intrinsic_matrix"], np.float64), float(np.asarray(mat["factor_depth"]).reshape(-1)[0]))

    def annotation_poses(self, scene_id: int, ann_id: int) -> list[tuple[int, np.ndarray]]:
        """[(object_id, 4x4 float32 pose in the camera frame of this frame)] from annotations/%04d.xml."""
        return parse_annotation_xml(self.frame_path(scene_id, "annotations", ann_id))

    def rect(self, scene_id: int, ann_id: int) -> np.ndarray:
        """Optional published rect labels rect/%04d.npy, (N, 7) float32."""
        return load_npy(self.frame_path(scene_id, "rect", ann_id), "GraspNet rect labels", (-1, 7))

    # ---- object files -------------------------------------------------------------------------------
    def grasp_labels(self, obj_id: int) -> GraspLabels:
        """Lazily loaded, LRU-cached grasp labels of one object (float32, like graspnetAPI)."""
        obj_id = int(obj_id)
        if obj_id in self._labels:
            self._labels.move_to_end(obj_id)
            return self._labels[obj_id]
        path = self.grasp_label_path(obj_id)
        m = _npz_members(path, f"grasp labels of object {obj_id}", ("points", "offsets", "scores"))
        points, offsets, scores = (m[k].astype(np.float32, copy=False) for k in ("points", "offsets", "scores"))
        p = points.shape[0]
        if points.ndim != 2 or points.shape[1] != 3 or offsets.shape[:1] + offsets.shape[4:] != (p, 3) \
                or offsets.ndim != 5 or scores.shape != offsets.shape[:4]:
            raise GraspNetFormatError(
                f"{path} (grasp labels of object {obj_id}): inconsistent shapes points {points.shape}, "
                f"offsets {offsets.shape}, scores {scores.shape}; expected (P,3), (P,V,A,D,3), (P,V,A,D)"
            )
        labels = GraspLabels(points, offsets, scores)
        if self.label_cache_size > 0:
            self._labels[obj_id] = labels
            while len(self._labels) > self.label_cache_size:
                self._labels.popitem(last=False)
        return labels

    def is_cached(self, obj_id: int) -> bool:
        return int(obj_id) in self._labels

    def evict(self, obj_id: int) -> None:
        self._labels.pop(int(obj_id), None)

    def clear_cache(self) -> None:
        self._labels.clear()
