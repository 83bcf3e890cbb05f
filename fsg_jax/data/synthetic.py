"""Synthetic GraspNet: writes physics-settled, rendered clutter scenes in the exact GraspNet-1Billion layout.

    fsg-jax synth --out DIR [--scenes N | --scene-ids 0,1,130,160] [--frames F] [--objects K] [--classes C]
                  [--points P] [--seed S] [--workers W] [--depth-noise] [--resolution 1280x720] [--force]

What it writes (see ``fsg_jax.data.graspnet`` for the reader and the reference notes for the format):

* ``models/%03d/``: ``nontextured.ply`` (metres, object frame: hull vertices + triangles, then dense surface
  samples as extra vertices), ``textured.obj`` + ``textured.mtl`` + ``texture_map.png``, ``textured.sdf``
  (a coarse dex-net-style signed-distance grid: dims, origin, spacing, values with x fastest).
* ``grasp_label/%03d_labels.npz``: ``points`` (P, 3), ``offsets`` (P, 300, 12, 4, 3), ``scores`` (P, 300, 12, 4),
  ``collision`` (P, 300, 12, 4) — antipodal force-closure labels, defined in ``fsg_jax.data.antipodal``.
* ``scenes/scene_%04d/``: ``object_id_list.txt``, ``rs_wrt_kn.npy`` (identity per frame: only a kinect is
  simulated) and ``kinect/{rgb,depth,label}/%04d.png``, ``meta/%04d.mat``, ``annotations/%04d.xml``,
  ``camK.npy``, ``camera_poses.npy`` (F, 4, 4) = T_cam0<-camk, ``cam0_wrt_table.npy`` = T_table<-cam0.
* ``collision_label/scene_%04d/collision_labels.npz``: ``np.savez``-style ``arr_i`` per scene object,
  gripper vs the object itself, the other objects and the table (True = collides).
* ``synthetic.json``: the generation parameters, the class split (seen / similar / novel ids), the
  few-shot folds and the scene ids per split.

Object library. pybullet_data ships 1000 procedurally generated meshes (``random_urdfs/NNN/NNN.obj``). Each
class id gets the convex hull of one of them (at most ``MAX_HULL_VERTICES`` vertices), a class-specific
anisotropic size (largest side 6-10 cm, the others >= 3 cm) and a class-specific two-colour texture (solid / stripes / checker / dots), so
classes differ in shape and in appearance. Models are convex so that contacts, collisions and physics are
exact (``fsg_jax.data.antipodal``).

Class split (GraspNet's logic). With C classes, ids ``0 .. n_seen-1`` are "seen" (n_seen = round(67 C / 88),
so C = 88 gives 0..66, which holds all four few-shot folds of the paper's Table I), the rest are split in
half into "similar" and "novel". Train (0-99) and test_seen (100-129) scenes use seen classes only;
test_similar (130-159) scenes use the similar classes — each is a seen class's mesh with a new size and
new texture — and test_novel (160-189) scenes use novel classes with meshes no seen class has. Train and
test_seen scenes visit the few-shot fold classes first (interleaved over the folds), then the other seen
classes, so a small dataset still covers every fold.

Scene ids. ``--scenes N`` writes the first ids of each split, N split as 50 % train, 10 % test_seen, 20 %
test_similar, 20 % test_novel (at least one each when N >= 4): N = 20 -> 0-9, 100-101, 130-133, 160-163.
``--scene-ids`` picks them explicitly. Scene k's content depends only on (seed, k, C, K, F, P), not on N or
on the number of workers; the same seed gives byte-identical files.

Default demo dataset (the CLI defaults): 20 scenes (train 0-9, test_seen 100-101, test_similar 130-133,
test_novel 160-163) x 8 frames = 160 frames, 6 objects per scene, 88 classes, 32 grasp points per model.
That gives the four training stages their data (every few-shot fold class appears in train scenes, 3 per
fold in test_seen for validation, non-fold seen classes for the Quality stage) and each test_similar /
test_novel class 16-24 frames for query + 5-shot support episodes. Measured: 91 CPU-seconds (so roughly
50 s on 2 idle cores), 2 min 43 s wall on 2 cores shared with other jobs (load ~7.5), 52 MB, ~220 MB RSS
per process. For denser grasp labels raise ``--points`` (cost grows linearly: 48 points took 127
CPU-seconds and 64 MB); ``--frames 256`` gives real GraspNet's frame count (graspnetAPI's
checkDataCompleteness loops over 256 frames and all 88 models).

Cameras. F views per scene on a hemisphere around the clutter, 0.32-0.40 m away, tilted 5-35 deg from the
table normal, azimuth stepping 360/F deg (like GraspNet's arcs); Azure Kinect intrinsics at 1280 x 720
(``--resolution`` scales them). The pybullet (TinyRenderer, CPU) projection matrix is built from camK so
that a camera-frame point (x, y, z) lands on pixel (fx x/z + cx, fy y/z + cy), pixel centres at integers.
"""

from __future__ import annotations

import argparse
import colorsys
import functools
import glob
import io
import json
import multiprocessing
import os
import shutil
import zipfile
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import scipy.io

from fsg_jax.data import antipodal
from fsg_jax.data.fixture import write_annotation_xml
from fsg_jax.data.graspnet import SPLITS

KINECT_K = np.array([[631.54864502, 0.0, 638.43517329], [0.0, 631.20751953, 366.49904066], [0.0, 0.0, 1.0]])
KINECT_SIZE = (1280, 720)  # (W, H)
CAMERA = "kinect"
FEW_SHOT_FOLDS = (
    (0, 2, 5, 7, 8, 9, 11),
    (14, 17, 18, 20, 21, 22, 26),
    (27, 29, 30, 38, 41, 48, 51),
    (52, 58, 60, 61, 62, 63, 66),
)
SPLIT_ORDER = ("train", "test_seen", "test_similar", "test_novel")
SPLIT_FRACTIONS = (0.5, 0.1, 0.2, 0.2)
MAX_HULL_VERTICES = 40
MIN_SIZE_M, MAX_SIZE_M = 0.06, 0.10  # largest bounding-box side of a class
CAMERA_DISTANCE_M = (0.32, 0.40)
PATTERNS = ("solid", "stripes", "checker", "dots")
SURFACE_SAMPLES = 600  # dense model points written to nontextured.ply and used by the tests
NEAR, FAR = 0.05, 3.0
FORMAT_VERSION = 1


# ---------------------------------------------------------------------------------------------------------
# classes


@dataclass(frozen=True)
class ClassSpec:
    """How one object class looks: its mesh, size and texture."""

    obj_id: int
    group: str  # 'seen' | 'similar' | 'novel'
    mesh: str  # pybullet_data-relative path of the source mesh
    extents_m: tuple[float, float, float]  # bounding-box size of the model along its x, y, z
    colour: tuple[float, float, float]  # RGB in [0, 1]
    colour2: tuple[float, float, float]
    pattern: str
    period: int  # pattern repetitions across the texture


def class_groups(num_classes: int) -> dict[str, list[int]]:
    """Seen / similar / novel class ids (GraspNet-like: 67 seen, 10 similar, 11 novel for 88 classes)."""
    if num_classes < 3:
        raise ValueError(f"--classes must be >= 3 (seen, similar and novel need one each), got {num_classes}")
    n_seen = min(num_classes - 2, max(1, round(67 * num_classes / 88)))
    n_similar = (num_classes - n_seen) // 2
    return {
        "seen": list(range(n_seen)),
        "similar": list(range(n_seen, n_seen + n_similar)),
        "novel": list(range(n_seen + n_similar, num_classes)),
    }


def library_meshes() -> list[str]:
    """pybullet_data's random meshes, as paths relative to pybullet_data, sorted."""
    import pybullet_data

    root = pybullet_data.getDataPath()
    paths = sorted(glob.glob(os.path.join(root, "random_urdfs", "*", "*.obj")))
    if not paths:
        raise FileNotFoundError(f"{root}/random_urdfs/*/*.obj (pybullet_data meshes) not found — is pybullet installed?")
    return [os.path.relpath(p, root) for p in paths]


def build_class_specs(num_classes: int, seed: int) -> list[ClassSpec]:
    """One ClassSpec per object id; depends only on (num_classes, seed)."""
    groups = class_groups(num_classes)
    meshes = library_meshes()
    distinct = len(groups["seen"]) + len(groups["novel"])
    if distinct > len(meshes):
        raise ValueError(f"--classes {num_classes} needs {distinct} distinct meshes, pybullet_data has {len(meshes)}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    order = rng.permutation(len(meshes))
    hue0 = rng.random()
    mesh_of: dict[int, str] = {}
    for k, c in enumerate(groups["seen"] + groups["novel"]):
        mesh_of[c] = meshes[order[k]]
    for k, c in enumerate(groups["similar"]):
        mesh_of[c] = mesh_of[groups["seen"][k % len(groups["seen"])]]  # a seen shape, resized and repainted
    specs = []
    group_of = {c: g for g, ids in groups.items() for c in ids}
    for c in range(num_classes):
        aspect = rng.uniform(0.55, 1.0, 3)
        extents = aspect / aspect.max() * rng.uniform(MIN_SIZE_M, MAX_SIZE_M)
        extents = np.maximum(extents, 0.03)
        hue = (hue0 + 0.6180339887 * c) % 1.0
        colour = colorsys.hsv_to_rgb(hue, rng.uniform(0.45, 0.9), rng.uniform(0.55, 0.95))
        colour2 = colorsys.hsv_to_rgb((hue + rng.uniform(0.25, 0.75)) % 1.0, rng.uniform(0.2, 0.9), rng.uniform(0.25, 0.95))
        specs.append(ClassSpec(
            obj_id=c, group=group_of[c], mesh=mesh_of[c],
            extents_m=tuple(round(float(e), 5) for e in extents),
            colour=tuple(round(float(v), 4) for v in colour), colour2=tuple(round(float(v), 4) for v in colour2),
            pattern=PATTERNS[int(rng.integers(len(PATTERNS)))], period=int(rng.integers(2, 6)),
        ))
    return specs


def read_obj_vertices(path: str) -> np.ndarray:
    with open(path) as f:
        verts = [[float(v) for v in line.split()[1:4]] for line in f if line.startswith("v ")]
    if len(verts) < 4:
        raise ValueError(f"{path} (library mesh) has fewer than 4 vertices")
    return np.asarray(verts, np.float64)


def polytope_volume_centroid(poly: antipodal.ConvexPolytope) -> np.ndarray:
    apex = poly.vertices.mean(axis=0)
    tri = poly.vertices[poly.faces]
    vol = np.einsum("ij,ij->i", tri[:, 0] - apex, np.cross(tri[:, 1] - apex, tri[:, 2] - apex)) / 6.0
    centres = (tri.sum(axis=1) + apex) / 4.0
    return (vol[:, None] * centres).sum(axis=0) / vol.sum()


def class_polytope(spec: ClassSpec) -> antipodal.ConvexPolytope:
    """The class's convex model in metres, origin at its centre of mass."""
    import pybullet_data

    verts = read_obj_vertices(os.path.join(pybullet_data.getDataPath(), spec.mesh))
    verts = verts - (verts.min(0) + verts.max(0)) / 2
    verts = verts / np.ptp(verts, axis=0) * np.asarray(spec.extents_m)
    poly = antipodal.ConvexPolytope.from_points(verts)
    if len(poly.vertices) > MAX_HULL_VERTICES:
        poly = antipodal.ConvexPolytope.from_points(poly.vertices[antipodal.farthest_point_subset(poly.vertices, MAX_HULL_VERTICES)])
    return antipodal.ConvexPolytope.from_points(poly.vertices - polytope_volume_centroid(poly))


def texture_image(spec: ClassSpec, size: int = 64) -> np.ndarray:
    """(size, size, 3) uint8 RGB texture of a class."""
    a = np.array(spec.colour) * 255
    b = np.array(spec.colour2) * 255
    u, v = np.meshgrid(np.arange(size) / size, np.arange(size) / size)
    k = spec.period
    if spec.pattern == "stripes":
        mask = (np.floor(u * 2 * k) % 2) == 1
    elif spec.pattern == "checker":
        mask = ((np.floor(u * k) + np.floor(v * k)) % 2) == 1
    elif spec.pattern == "dots":
        mask = ((u * k % 1 - 0.5) ** 2 + (v * k % 1 - 0.5) ** 2) < 0.09
    else:
        mask = np.zeros_like(u, bool)
    return np.where(mask[..., None], b, a).round().astype(np.uint8)


def face_uvs(poly: antipodal.ConvexPolytope) -> np.ndarray:
    """(T, 3, 2) texture coordinates: box projection along each face's dominant normal axis, in [0, 1]."""
    tri = poly.vertices[poly.faces]
    lo, span = poly.vertices.min(0), np.ptp(poly.vertices, axis=0)
    norm = (tri - lo) / span
    axis = np.abs(poly.normals).argmax(axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # (T, 2) coordinates kept per face
    return np.take_along_axis(norm, keep[:, None, :], axis=2)


# ---------------------------------------------------------------------------------------------------------
# deterministic writers


def savez_deterministic(path: str, arrays: dict[str, np.ndarray], compress: bool = True) -> None:
    """np.savez(_compressed) layout with fixed zip timestamps, so equal arrays give equal bytes."""
    tmp = path + ".partial"
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=6 if compress else None)
    os.replace(tmp, path)


def write_meta_mat(path: str, objects: list[tuple[int, np.ndarray]], camk: np.ndarray) -> None:
    """meta/%04d.mat as graspnet-baseline reads it, with scipy's creation-time header text made constant."""
    buf = io.BytesIO()
    scipy.io.savemat(buf, {
        "poses": np.stack([pose[:3, :] for _, pose in objects], axis=2).astype(np.float32),
        "cls_indexes": np.array([[oid + 1 for oid, _ in objects]], np.int64),
        "intrinsic_matrix": camk.astype(np.float64),
        "factor_depth": np.array([[1000.0]]),
    })
    data = bytearray(buf.getvalue())
    header = b"MATLAB 5.0 MAT-file, written by fsg_jax.data.synthetic"
    data[:116] = header.ljust(116, b" ")
    with open(path, "wb") as f:
        f.write(bytes(data))


def write_png(path: str, img: np.ndarray) -> None:
    if not cv2.imwrite(path, img, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise OSError(f"could not write {path}")


def write_model(model_dir: str, spec: ClassSpec, poly: antipodal.ConvexPolytope, surface: np.ndarray) -> None:
    """models/%03d: nontextured.ply, textured.obj/.mtl + texture_map.png, textured.sdf."""
    os.makedirs(model_dir, exist_ok=True)
    verts = np.concatenate([poly.vertices, surface]).astype(np.float32)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment fsg_jax synthetic model %03d (metres, object frame)\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(poly.faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ) % spec.obj_id
    faces = np.zeros(len(poly.faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"], faces["idx"] = 3, poly.faces
    with open(os.path.join(model_dir, "nontextured.ply"), "wb") as f:
        f.write(header.encode("ascii"))
        f.write(verts.astype("<f4").tobytes())
        f.write(faces.tobytes())
    write_png(os.path.join(model_dir, "texture_map.png"), cv2.cvtColor(texture_image(spec), cv2.COLOR_RGB2BGR))
    with open(os.path.join(model_dir, "textured.mtl"), "w") as f:
        f.write("newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd texture_map.png\n")
    uvs = face_uvs(poly).reshape(-1, 2)
    lines = ["mtllib textured.mtl"]
    lines += ["v %.6f %.6f %.6f" % tuple(v) for v in poly.vertices]
    lines += ["vt %.6f %.6f" % tuple(t) for t in uvs]
    lines += ["vn %.6f %.6f %.6f" % tuple(n) for n in poly.normals]
    lines.append("usemtl material_0")
    for t, face in enumerate(poly.faces):
        lines.append("f " + " ".join(f"{face[j] + 1}/{3 * t + j + 1}/{t + 1}" for j in range(3)))
    with open(os.path.join(model_dir, "textured.obj"), "w") as f:
        f.write("\n".join(lines) + "\n")
    write_sdf(os.path.join(model_dir, "textured.sdf"), poly)


def write_sdf(path: str, poly: antipodal.ConvexPolytope, dims: int = 20) -> None:
    """A dex-net-style .sdf text grid: 'nx ny nz', 'ox oy oz', spacing, then values, x fastest."""
    lo = poly.vertices.min(0) - 0.01
    spacing = float(np.ptp(poly.vertices, axis=0).max() + 0.02) / (dims - 1)
    idx = np.arange(dims)
    zz, yy, xx = np.meshgrid(idx, idx, idx, indexing="ij")
    pts = lo + spacing * np.stack([xx, yy, zz], -1).reshape(-1, 3)
    sdf = poly.signed_distance_bound(pts)
    with open(path, "w") as f:
        f.write(f"{dims} {dims} {dims}\n{lo[0]:.6f} {lo[1]:.6f} {lo[2]:.6f}\n{spacing:.6f}\n")
        f.write("\n".join(f"{v:.6f}" for v in sdf) + "\n")


# ---------------------------------------------------------------------------------------------------------
# scenes: object lists, physics, cameras, rendering


def default_scene_ids(num_scenes: int) -> list[int]:
    """The first ids of each split, N split 50/10/20/20 % (>= 1 each for N >= 4), sorted."""
    if num_scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {num_scenes}")
    counts = [int(np.floor(num_scenes * f)) for f in SPLIT_FRACTIONS]
    if num_scenes >= 4:
        counts = [max(1, c) for c in counts]
    while sum(counts) > num_scenes:  # the minimums may overshoot: take back from train
        counts[0] -= 1
    k = 0
    while sum(counts) < num_scenes:  # rounding leftovers: train first, then the test splits
        counts[[0, 2, 3, 1][k % 4]] += 1
        k += 1
    out = []
    for split, n in zip(SPLIT_ORDER, counts):
        rng_ = SPLITS[split]
        if n > len(rng_):
            raise ValueError(f"--scenes {num_scenes} asks for {n} {split} scenes, GraspNet has {len(rng_)}")
        out += list(rng_)[:n]
    return sorted(out)


def split_of(scene_id: int) -> str:
    for name in SPLIT_ORDER:
        if scene_id in SPLITS[name]:
            return name
    raise ValueError(f"scene id {scene_id} is outside GraspNet's 0..189")


def class_visit_order(groups: dict[str, list[int]], split: str, seed: int) -> list[int]:
    """The cyclic order in which a split's scenes take their classes."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2, SPLIT_ORDER.index(split)]))
    if split in ("train", "test_seen"):
        seen = set(groups["seen"])
        folds = [[c for c in fold if c in seen] for fold in FEW_SHOT_FOLDS]
        folds = [list(rng.permutation(f)) for f in folds]
        interleaved = [f[i] for i in range(max(map(len, folds), default=0)) for f in folds if i < len(f)]
        rest = [c for c in rng.permutation(groups["seen"]) if c not in set(interleaved)]
        return [int(c) for c in interleaved + rest]
    pool = groups["similar" if split == "test_similar" else "novel"]
    return [int(c) for c in rng.permutation(pool)]


def scene_object_ids(scene_id: int, num_objects: int, groups: dict[str, list[int]], seed: int) -> list[int]:
    """Classes of one scene: the split's visit order, K at a time, distinct within the scene."""
    split = split_of(scene_id)
    order = class_visit_order(groups, split, seed)
    k = min(num_objects, len(order))
    index = scene_id - SPLITS[split].start
    start = (index * k) % len(order)
    return [order[(start + j) % len(order)] for j in range(k)]


def look_at_cameras(rng: np.random.Generator, frames: int, target: np.ndarray) -> np.ndarray:
    """(F, 4, 4) T_table<-camk (OpenCV camera axes) on a hemisphere arc around `target`."""
    poses = np.zeros((frames, 4, 4))
    az0, u0 = rng.uniform(0, 2 * np.pi), rng.random()
    for k in range(frames):
        tilt = np.deg2rad(5 + 30 * ((u0 + 0.6180339887 * k) % 1.0))
        az = az0 + 2 * np.pi * k / frames
        dist = rng.uniform(*CAMERA_DISTANCE_M)
        pos = target + dist * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        z = (target - pos) / np.linalg.norm(target - pos)
        x = np.array([-np.sin(az), np.cos(az), 0.0])
        x -= z * (x @ z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        poses[k, :3, :3] = np.stack([x, y, z], axis=1)
        poses[k, :3, 3] = pos
        poses[k, 3, 3] = 1
    return poses


def gl_projection(camk: np.ndarray, width: int, height: int, near: float = NEAR, far: float = FAR) -> list[float]:
    """Column-major OpenGL projection reproducing the pinhole camK (pixel centres at integers).

    TinyRenderer samples a pixel at integer window coordinates and flips rows (row = H - 1 - y_window), so
    OpenCV pixel (u, v) is sampled at window (u, H - 1 - v): hence cx as is and cy + 1 (checked to
    +-0.05 px by rendering a box edge-on, see tests/data/test_synthetic.py)."""
    fx, fy, cx, cy = camk[0, 0], camk[1, 1], camk[0, 2], camk[1, 2] + 1.0
    proj = np.array([
        [2 * fx / width, 0, 1 - 2 * cx / width, 0],
        [0, 2 * fy / height, 2 * cy / height - 1, 0],
        [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, -1, 0],
    ])
    return proj.T.reshape(-1).tolist()


def gl_view(table_from_cam: np.ndarray) -> list[float]:
    """Column-major OpenGL view matrix of an OpenCV-axes camera pose T_table<-cam."""
    gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    return np.linalg.inv(table_from_cam @ gl_from_cv).T.reshape(-1).tolist()


def zbuffer_to_metres(zbuf: np.ndarray, near: float = NEAR, far: float = FAR) -> np.ndarray:
    return far * near / (far - (far - near) * zbuf)


def kinect_noise(depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Azure-Kinect-like corruption: depth-dependent Gaussian noise, dropout at depth edges and at random."""
    sigma = 0.0012 + 0.0019 * (depth_m - 0.4) ** 2
    noisy = depth_m + rng.standard_normal(depth_m.shape) * sigma
    edges = np.abs(cv2.Laplacian(depth_m.astype(np.float32), cv2.CV_32F, ksize=3)) > 0.01
    drop = (edges & (rng.random(depth_m.shape) < 0.6)) | (rng.random(depth_m.shape) < 0.002)
    return np.where(drop, 0.0, noisy)


@dataclass(frozen=True)
class Settings:
    out: str
    num_classes: int
    frames: int
    objects: int
    points: int
    seed: int
    depth_noise: bool
    width: int
    height: int

    @property
    def camk(self) -> np.ndarray:
        k = KINECT_K.copy()
        k[0] *= self.width / KINECT_SIZE[0]
        k[1] *= self.height / KINECT_SIZE[1]
        return k


def create_object_body(pb, client: int, poly: antipodal.ConvexPolytope, texture: str, position, orientation,
                       mass_kg: float = 0.1, lateral_friction: float = 0.7) -> int:
    """One textured convex object as a pybullet body (collision = the exact hull, visual = its triangles)."""
    tri = poly.vertices[poly.faces].reshape(-1, 3)
    uvs = face_uvs(poly).reshape(-1, 2)
    normals = np.repeat(poly.normals, 3, axis=0)
    vis = pb.createVisualShape(pb.GEOM_MESH, vertices=tri.tolist(), indices=list(range(len(tri))), normals=normals.tolist(),
                               uvs=uvs.tolist(), rgbaColor=[1, 1, 1, 1], physicsClientId=client)
    col = pb.createCollisionShape(pb.GEOM_MESH, vertices=poly.vertices.tolist(), physicsClientId=client)
    body = pb.createMultiBody(mass_kg, col, vis, basePosition=list(position), baseOrientation=list(orientation),
                              physicsClientId=client)
    pb.changeDynamics(body, -1, lateralFriction=lateral_friction, rollingFriction=0.001, spinningFriction=0.001,
                      physicsClientId=client)
    pb.changeVisualShape(body, -1, textureUniqueId=pb.loadTexture(texture, physicsClientId=client), physicsClientId=client)
    return body


def body_poses(pb, client: int, bodies: list[int]) -> np.ndarray:
    """(K, 4, 4) world poses of pybullet bodies."""
    poses = np.zeros((len(bodies), 4, 4))
    for k, b in enumerate(bodies):
        pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=client)
        poses[k, :3, :3] = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        poses[k, :3, 3] = pos
        poses[k, 3, 3] = 1
    return poses


def settle_objects(pb, client: int, polys: list[antipodal.ConvexPolytope], textures: list[str], rng: np.random.Generator,
                   spread_m: float = 0.08, keep_table: bool = False, mass_kg: float = 0.1,
                   lateral_friction: float = 0.7, table_friction: float = 0.8,
                   solver_iterations: int = 50) -> tuple[np.ndarray, list[int]]:
    """Drop the objects on a table (top face z = 0) and let them come to rest. Returns (K, 4, 4) T_table<-obj
    and the pybullet body ids.

    Objects fall from staggered heights onto a disc of radius `spread_m` around the origin. With
    `keep_table` the table body stays (for later physics, e.g. `fsg_jax.sim`); it is the first body created."""
    pb.resetSimulation(physicsClientId=client)
    pb.setGravity(0, 0, -9.81, physicsClientId=client)
    pb.setPhysicsEngineParameter(fixedTimeStep=1 / 240, numSolverIterations=solver_iterations, deterministicOverlappingPairs=1,
                                 physicsClientId=client)
    half = [1.0, 1.0, 0.025]
    table_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
    table = pb.createMultiBody(0, table_col, -1, basePosition=[0, 0, -0.025], physicsClientId=client)
    pb.changeDynamics(table, -1, lateralFriction=table_friction, physicsClientId=client)
    bodies = []
    for i, (poly, tex) in enumerate(zip(polys, textures)):
        radius = np.sqrt(rng.random()) * spread_m
        phi = rng.uniform(0, 2 * np.pi)
        quat = rng.standard_normal(4)
        quat /= np.linalg.norm(quat)
        bodies.append(create_object_body(pb, client, poly, tex, [radius * np.cos(phi), radius * np.sin(phi), 0.06 + 0.07 * i],
                                         quat, mass_kg, lateral_friction))
    for step in range(2400):
        pb.stepSimulation(physicsClientId=client)
        if step >= 240 and step % 60 == 0:
            speed = max(np.linalg.norm(pb.getBaseVelocity(b, physicsClientId=client)[0]) for b in bodies)
            if speed < 2e-3:
                break
    if not keep_table:
        # the table leaves once the objects rest (nothing is simulated afterwards): `render` paints it
        # analytically, TinyRenderer would spend ~3/4 of each frame shading this one screen-filling box
        pb.removeBody(table, physicsClientId=client)
    return body_poses(pb, client, bodies), bodies


LIGHT_DIRECTION = np.array([0.4, -0.3, 1.0])
AMBIENT, DIFFUSE = 0.55, 0.45
TABLE_HALF_SIZE_M = 1.0


def table_colour(rng: np.random.Generator) -> np.ndarray:
    """A scene's table colour (RGB in [0, 1]): light wood / grey tones."""
    shade = rng.uniform(0.55, 0.8)
    return np.array([shade, shade * rng.uniform(0.85, 0.95), shade * rng.uniform(0.7, 0.85)])


@functools.lru_cache(maxsize=4)
def _pixel_rays(width: int, height: int, camk_key: tuple) -> np.ndarray:
    """(H, W, 3) float32 camera rays with unit z through every pixel centre."""
    fx, fy, cx, cy = camk_key
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)


def paint_table(rgb: np.ndarray, depth: np.ndarray, background: np.ndarray, table_from_cam: np.ndarray,
                camk: np.ndarray, colour: np.ndarray) -> None:
    """Fill `background` pixels with the table top (z = 0 of the table frame, |x|, |y| <= 1 m): exact metric
    depth by ray-plane intersection, flat Lambert shading under the renderer's light. In place; pixels off
    the table stay depth 0 (missing)."""
    h, w = background.shape
    rays = _pixel_rays(w, h, (float(camk[0, 0]), float(camk[1, 1]), float(camk[0, 2]), float(camk[1, 2])))
    rot, origin = table_from_cam[:3, :3].astype(np.float32), table_from_cam[:3, 3].astype(np.float32)
    dirs = rays @ rot.T  # (H, W, 3) in the table frame
    with np.errstate(divide="ignore", invalid="ignore"):
        z = -origin[2] / dirs[..., 2]  # camera z of the hit (the rays have unit camera z)
    hx = origin[0] + z * dirs[..., 0]
    hy = origin[1] + z * dirs[..., 1]
    paint = background & (dirs[..., 2] < 0) & (np.abs(hx) <= TABLE_HALF_SIZE_M) & (np.abs(hy) <= TABLE_HALF_SIZE_M)
    light = LIGHT_DIRECTION / np.linalg.norm(LIGHT_DIRECTION)
    shade = AMBIENT + DIFFUSE * max(float(light[2]), 0.0)  # a flat top under a directional light
    table = np.clip(colour * shade * 255, 0, 255).round().astype(np.uint8)
    rgb[paint] = table
    np.copyto(depth, z.astype(depth.dtype), where=paint)


def render(pb, client: int, table_from_cam: np.ndarray, s: Settings, table_rgb: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB (H, W, 3) uint8, metric depth (H, W) float64 (0 where nothing), segmentation body ids (-1 = none).

    With `table_rgb` the table top is painted where no object is (see `paint_table`)."""
    _, _, rgba, zbuf, seg = pb.getCameraImage(
        s.width, s.height, gl_view(table_from_cam), gl_projection(s.camk, s.width, s.height),
        renderer=pb.ER_TINY_RENDERER, lightDirection=LIGHT_DIRECTION.tolist(), lightColor=[1, 1, 1], lightDistance=2.0,
        shadow=0, lightAmbientCoeff=AMBIENT, lightDiffuseCoeff=DIFFUSE, lightSpecularCoeff=0.05, physicsClientId=client,
    )
    rgb = np.array(np.asarray(rgba, np.uint8).reshape(s.height, s.width, 4)[..., :3])
    seg = np.asarray(seg).reshape(s.height, s.width)
    depth = zbuffer_to_metres(np.asarray(zbuf, np.float64).reshape(s.height, s.width))
    background = seg < 0
    depth[background] = 0.0
    if table_rgb is not None:
        paint_table(rgb, depth, background, table_from_cam, s.camk, table_rgb)
    return rgb, depth, seg


# ---------------------------------------------------------------------------------------------------------
# workers


def _replace_dir(tmp: str, final: str) -> None:
    if os.path.isdir(final):
        shutil.rmtree(final)
    os.rename(tmp, final)


def generate_class(spec: ClassSpec, s: Settings) -> int:
    """Write models/%03d and grasp_label/%03d_labels.npz of one class."""
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 3, spec.obj_id]))
    poly = class_polytope(spec)
    surface, _ = poly.sample_surface(SURFACE_SAMPLES, rng)
    final = os.path.join(s.out, "models", f"{spec.obj_id:03d}")
    tmp = os.path.join(s.out, "models", f".{spec.obj_id:03d}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    write_model(tmp, spec, poly, surface)
    labels = antipodal.object_labels(poly, s.points, rng)
    savez_deterministic(os.path.join(s.out, "grasp_label", f"{spec.obj_id:03d}_labels.npz"), {
        "points": labels.points, "offsets": labels.offsets, "scores": labels.scores, "collision": labels.collision,
    })
    _replace_dir(tmp, final)
    return spec.obj_id


def load_object_labels(out: str, obj_id: int) -> antipodal.ObjectLabels:
    with np.load(os.path.join(out, "grasp_label", f"{obj_id:03d}_labels.npz"), allow_pickle=False) as z:
        return antipodal.ObjectLabels(z["points"], z["offsets"], z["scores"], z["collision"])


def generate_scene(scene_id: int, object_ids: list[int], specs: list[ClassSpec], s: Settings) -> int:
    """Simulate, render and label one scene into a temporary folder, then move it in place."""
    import pybullet as pb

    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 4, scene_id]))
    polys = [class_polytope(specs[c]) for c in object_ids]
    textures = [os.path.join(s.out, "models", f"{c:03d}", "texture_map.png") for c in object_ids]
    name = f"scene_{scene_id:04d}"
    tmp = os.path.join(s.out, "scenes", f".{name}.partial")
    tmp_coll = os.path.join(s.out, "collision_label", f".{name}.partial")
    for d in (tmp, tmp_coll):
        shutil.rmtree(d, ignore_errors=True)
    cam_dir = os.path.join(tmp, CAMERA)
    for sub in ("rgb", "depth", "label", "meta", "annotations"):
        os.makedirs(os.path.join(cam_dir, sub))
    os.makedirs(tmp_coll)

    client = pb.connect(pb.DIRECT)
    try:
        table_rgb = table_colour(rng)
        obj_poses, bodies = settle_objects(pb, client, polys, textures, rng)
        target = np.array([*obj_poses[:, :2, 3].mean(axis=0), 0.0])
        cams = look_at_cameras(rng, s.frames, target)
        label_of_body = {b: c + 1 for b, c in zip(bodies, object_ids)}
        lut = np.zeros(max(bodies) + 2, np.uint8)  # index seg + 1: -1 (nothing) and the table map to 0
        for b, v in label_of_body.items():
            lut[b + 1] = v
        for k in range(s.frames):
            rgb, depth, seg = render(pb, client, cams[k], s, table_rgb)
            if s.depth_noise:
                depth = kinect_noise(depth, rng)
            frame_objects = [(c, np.linalg.inv(cams[k]) @ obj_poses[i]) for i, c in enumerate(object_ids)]
            write_png(os.path.join(cam_dir, "rgb", f"{k:04d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            write_png(os.path.join(cam_dir, "depth", f"{k:04d}.png"), np.clip(np.round(depth * 1000), 0, 65535).astype(np.uint16))
            write_png(os.path.join(cam_dir, "label", f"{k:04d}.png"), lut[seg + 1])
            write_meta_mat(os.path.join(cam_dir, "meta", f"{k:04d}.mat"), frame_objects, s.camk)
            write_annotation_xml(os.path.join(cam_dir, "annotations", f"{k:04d}.xml"), frame_objects)
    finally:
        pb.disconnect(client)

    np.save(os.path.join(cam_dir, "camK.npy"), s.camk)
    np.save(os.path.join(cam_dir, "cam0_wrt_table.npy"), cams[0])
    np.save(os.path.join(cam_dir, "camera_poses.npy"), np.linalg.inv(cams[0])[None] @ cams)
    np.save(os.path.join(tmp, "rs_wrt_kn.npy"), np.tile(np.eye(4), (s.frames, 1, 1)))
    with open(os.path.join(tmp, "object_id_list.txt"), "w") as f:
        f.write("".join(f"{c}\n" for c in object_ids))

    collisions = {}
    for i, c in enumerate(object_ids):
        others = [(polys[j], obj_poses[j]) for j in range(len(object_ids)) if j != i]
        collisions[f"arr_{i}"] = antipodal.scene_collisions(load_object_labels(s.out, c), obj_poses[i], others)
    savez_deterministic(os.path.join(tmp_coll, "collision_labels.npz"), collisions)
    _replace_dir(tmp_coll, os.path.join(s.out, "collision_label", name))
    _replace_dir(tmp, os.path.join(s.out, "scenes", name))
    return scene_id


def _run_task(task):
    kind, payload, specs, settings = task
    if kind == "class":
        return kind, generate_class(specs[payload], settings)
    return kind, generate_scene(payload[0], payload[1], specs, settings)


# ---------------------------------------------------------------------------------------------------------
# driver and CLI


def generate(
    out: str,
    scene_ids: list[int],
    frames: int = 8,
    objects: int = 6,
    num_classes: int = 88,
    points: int = 32,
    seed: int = 0,
    workers: int = 1,
    depth_noise: bool = False,
    resolution: tuple[int, int] = KINECT_SIZE,
    force: bool = False,
    progress: bool = True,
) -> dict:
    """Write a synthetic GraspNet root at `out`; returns the synthetic.json contents."""
    validate(scene_ids, frames, objects, num_classes, points, workers, resolution)
    if os.path.isdir(out) and os.listdir(out) and not force:
        raise ValueError(f"--out {out} exists and is not empty; pass --force to write into it (replacing what it rewrites)")
    for sub in ("models", "grasp_label", "scenes", "collision_label"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    settings = Settings(os.fspath(out), num_classes, frames, objects, points, seed, depth_noise, *resolution)
    specs = build_class_specs(num_classes, seed)
    groups = class_groups(num_classes)
    scene_objects = {sid: scene_object_ids(sid, objects, groups, seed) for sid in scene_ids}

    from tqdm import tqdm

    bar = tqdm(total=num_classes + len(scene_ids), desc="synth", unit="item", disable=not progress)
    phases = [[("class", c, specs, settings) for c in range(num_classes)],
              [("scene", (sid, scene_objects[sid]), specs, settings) for sid in scene_ids]]
    if workers > 1:
        with multiprocessing.get_context("fork").Pool(workers) as pool:
            for tasks in phases:  # every grasp label exists before any scene's collision labels need it
                for kind, ident in pool.imap_unordered(_run_task, tasks):
                    bar.update(1)
                    bar.set_postfix_str(f"{kind} {ident}")
    else:
        for tasks in phases:
            for task in tasks:
                kind, ident = _run_task(task)
                bar.update(1)
                bar.set_postfix_str(f"{kind} {ident}")
    bar.close()

    info = {
        "format_version": FORMAT_VERSION,
        "generator": "fsg_jax.data.synthetic",
        "camera": CAMERA,
        "seed": seed, "frames": frames, "objects": objects, "classes": num_classes, "points": points,
        "depth_noise": depth_noise, "resolution": list(resolution),
        "class_groups": groups,
        "few_shot_folds": [[c for c in fold if c < num_classes] for fold in FEW_SHOT_FOLDS],
        "scenes": {split: [s for s in scene_ids if split_of(s) == split] for split in SPLIT_ORDER},
        "scene_objects": {f"{sid:04d}": scene_objects[sid] for sid in scene_ids},
        "class_specs": [asdict(sp) for sp in specs],
    }
    with open(os.path.join(out, "synthetic.json"), "w") as f:
        json.dump(info, f, indent=1, sort_keys=True)
    return info


def validate(scene_ids, frames, objects, num_classes, points, workers, resolution) -> None:
    if not scene_ids:
        raise ValueError("--scenes / --scene-ids selects no scene")
    bad = [s for s in scene_ids if not 0 <= s < 190]
    if bad:
        raise ValueError(f"--scene-ids must lie in GraspNet's 0..189, got {bad}")
    if len(set(scene_ids)) != len(scene_ids):
        raise ValueError(f"--scene-ids has duplicates: {scene_ids}")
    if not 1 <= frames <= 256:
        raise ValueError(f"--frames must be in 1..256 (GraspNet has 256 per scene), got {frames}")
    if not 1 <= objects <= 30:
        raise ValueError(f"--objects must be in 1..30, got {objects}")
    class_groups(num_classes)
    if points < 1:
        raise ValueError(f"--points must be >= 1, got {points}")
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    w, h = resolution
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise ValueError(f"--resolution must be WxH with 16 <= W, H <= 4096, got {w}x{h}")


def _parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution expects WxH such as 1280x720, got {text!r}") from None
    return w, h


def _parse_ids(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--scene-ids expects comma-separated integers such as 0,1,130,160, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="dataset root to write (GraspNet layout)")
    parser.add_argument("--scenes", type=int, default=20,
                        help="number of scenes, spread 50/10/20/20%% over train/test_seen/test_similar/test_novel (default 20)")
    parser.add_argument("--scene-ids", type=_parse_ids, default=None, help="explicit comma-separated scene ids (overrides --scenes)")
    parser.add_argument("--frames", type=int, default=8, help="camera views per scene (default 8)")
    parser.add_argument("--objects", type=int, default=6,
                        help="objects per scene (default 6; fewer where a split has fewer classes, e.g. small --classes)")
    parser.add_argument("--classes", type=int, default=88, help="object classes / models (default 88, like GraspNet)")
    parser.add_argument("--points", type=int, default=32, help="grasp points per object model (default 32)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; the same seed writes the same bytes (default 0)")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel processes (default min(2, CPUs))")
    parser.add_argument("--depth-noise", action="store_true", help="add Azure-Kinect-like depth noise and dropout")
    parser.add_argument("--resolution", type=_parse_resolution, default=KINECT_SIZE,
                        help="image size WxH (default 1280x720); camK is scaled with it")
    parser.add_argument("--force", action="store_true", help="write into a non-empty --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    scene_ids = args.scene_ids if args.scene_ids is not None else default_scene_ids(args.scenes)
    info = generate(args.out, scene_ids, frames=args.frames, objects=args.objects, num_classes=args.classes,
                    points=args.points, seed=args.seed, workers=args.workers, depth_noise=args.depth_noise,
                    resolution=args.resolution, force=args.force, progress=not args.no_progress)
    counts = ", ".join(f"{k} {len(v)}" for k, v in info["scenes"].items())
    print(f"wrote {args.out}: {len(scene_ids)} scenes ({counts}), {args.frames} frames each, {args.classes} models")
    return 0
