"""A tiny, fully known GraspNet-format dataset, written by the tests (and the demo before synthetic data).

Two objects on a table seen by a camera 0.5 m above it, a few label points each, hand-placed poses, a
second frame whose camera is tilted so the approach filter keeps different grasps, random valid / invalid
(mu = -1) / colliding entries. Everything is generated from a seed, so the expected values can be
recomputed; images are simple discs so the label and depth images agree with the poses.
"""

from __future__ import annotations

import os
import xml.dom.minidom

import cv2
import numpy as np
import scipy.io

from fsg_jax.data.antipodal import MU_GRID
from fsg_jax.data.grasps import NUM_ANGLES, NUM_DEPTHS, NUM_VIEWS
from fsg_jax.data.graspnet import IMAGE_SHAPE, KINECT_K



def rotation_x(deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])


def rotation_z(deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    return np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])


def matrix_to_quat_wxyz(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    return np.array([w, x, y, z])


def write_annotation_xml(path: str, objects: list[tuple[int, np.ndarray]]) -> None:
    """GraspNet's annotation XML: positional children, '%.4f' position and w-x-y-z quaternion."""
    doc = xml.dom.minidom.Document()
    scene = doc.createElement("scene")
    doc.appendChild(scene)
    for obj_id, pose in objects:
        node = doc.createElement("obj")
        quat = matrix_to_quat_wxyz(pose[:3, :3])
        for tag, text in (
            ("obj_id", str(obj_id)),
            ("obj_name", f"{obj_id:03d}.ply"),
            ("obj_path", f"models/{obj_id:03d}/nontextured.ply"),
            ("pos_in_world", " ".join(f"{v:.4f}" for v in pose[:3, 3])),
            ("ori_in_world", " ".join(f"{v:.4f}" for v in quat)),
        ):
            child = doc.createElement(tag)
            child.appendChild(doc.createTextNode(text))
            node.appendChild(child)
        scene.appendChild(node)
    with open(path, "w") as f:
        f.write(doc.toprettyxml(indent="    "))


def write_meta(path: str, objects: list[tuple[int, np.ndarray]], camk: np.ndarray) -> None:
    poses = np.stack([p[:3, :] for _, p in objects], axis=2).astype(np.float32)
    scipy.io.savemat(path, {
        "poses": poses,
        "cls_indexes": np.array([[oid + 1 for oid, _ in objects]], np.int64),
        "intrinsic_matrix": camk.astype(np.float64),
        "factor_depth": np.array([[1000.0]]),
    })


def random_labels(rng: np.random.Generator, num_points: int, radius: float, invalid_frac: float = 0.3) -> dict[str, np.ndarray]:
    """Label arrays with GraspNet's shapes: angles a*pi/12, depths (d+1)*0.01, random widths and mu."""
    points = rng.uniform(-radius, radius, (num_points, 3)).astype(np.float32)
    offsets = np.zeros((num_points, NUM_VIEWS, NUM_ANGLES, NUM_DEPTHS, 3), np.float32)
    offsets[..., 0] = (np.arange(NUM_ANGLES) * np.pi / NUM_ANGLES)[None, None, :, None]
    offsets[..., 1] = ((np.arange(NUM_DEPTHS) + 1) * 0.01)[None, None, None, :]
    # widths mostly per (point, view, angle), sometimes different per depth (so not all depth copies dedupe)
    base = rng.uniform(0.01, 0.14, (num_points, NUM_VIEWS, NUM_ANGLES, 1))
    per_depth = rng.uniform(0.01, 0.14, (num_points, NUM_VIEWS, NUM_ANGLES, NUM_DEPTHS))
    offsets[..., 2] = np.where(rng.random((num_points, NUM_VIEWS, NUM_ANGLES, NUM_DEPTHS)) < 0.2, per_depth, base)
    scores = rng.choice(MU_GRID, size=(num_points, NUM_VIEWS, NUM_ANGLES, NUM_DEPTHS))
    scores[rng.random(scores.shape) < invalid_frac] = -1.0
    collision = rng.random(scores.shape) < 0.1
    return {"points": points, "offsets": offsets, "scores": scores.astype(np.float32), "collision": collision}


def write_frame(cdir: str, ann: int, objects: list[tuple[int, np.ndarray]], camk: np.ndarray,
                shape: tuple[int, int], rng: np.random.Generator, noisy: bool = False) -> None:
    """Frame `ann` of a camera folder: its annotation XML, meta .mat and RGB / depth / label PNGs, each object
    (id, pose in camera coordinates) a 3 cm disc on a flat background 0.52 m away (`noisy`: a speckled one, which
    compresses like a real frame)."""
    h, w = shape
    write_annotation_xml(os.path.join(cdir, "annotations", f"{ann:04d}.xml"), objects)
    write_meta(os.path.join(cdir, "meta", f"{ann:04d}.mat"), objects, camk)
    if noisy:
        rgb = (rng.integers(70, 110, (h, w, 3))).astype(np.uint8)
        depth = (520 + rng.integers(-3, 4, (h, w))).astype(np.uint16)
    else:
        rgb, depth = np.full((h, w, 3), 90, np.uint8), np.full((h, w), 520, np.uint16)
    label = np.zeros((h, w), np.uint8)
    for oid, pose in objects:
        x, y, z = pose[:3, 3]
        centre = (int(round(camk[0, 0] * x / z + camk[0, 2])), int(round(camk[1, 1] * y / z + camk[1, 2])))
        r = int(round(0.03 * camk[0, 0] / z))
        colour = tuple(int(c) for c in rng.integers(40, 255, 3))
        cv2.circle(rgb, centre, r, colour, -1)
        cv2.circle(depth, centre, r, int(round(z * 1000)), -1)
        cv2.circle(label, centre, r, oid + 1, -1)
    cv2.imwrite(os.path.join(cdir, "rgb", f"{ann:04d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(os.path.join(cdir, "depth", f"{ann:04d}.png"), depth)
    cv2.imwrite(os.path.join(cdir, "label", f"{ann:04d}.png"), label)


def write_fixture(root: str, seed: int = 0, num_points: int = 6, scene_ids=(0, 130), image_shape=IMAGE_SHAPE) -> dict:
    """Write the fixture under `root`; returns what was written (poses, ids) for the tests."""
    rng = np.random.default_rng(seed)
    h, w = image_shape
    camk = KINECT_K.copy()
    camk[0, 2] *= w / IMAGE_SHAPE[1]
    camk[1, 2] *= h / IMAGE_SHAPE[0]
    info: dict = {"scenes": {}, "camK": camk}
    object_sets = {0: [3, 7], 130: [7, 12]}
    all_ids = sorted({o for s in scene_ids for o in object_sets.get(s, [3, 7])})
    for oid in all_ids:
        lab = random_labels(rng, num_points, 0.02)
        os.makedirs(os.path.join(root, "grasp_label"), exist_ok=True)
        np.savez(os.path.join(root, "grasp_label", f"{oid:03d}_labels.npz"), **lab)
        os.makedirs(os.path.join(root, "models", f"{oid:03d}"), exist_ok=True)
        with open(os.path.join(root, "models", f"{oid:03d}", "nontextured.ply"), "w") as f:
            f.write("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n")
    for scene in scene_ids:
        ids = object_sets.get(scene, [3, 7])
        sdir = os.path.join(root, "scenes", f"scene_{scene:04d}")
        cdir = os.path.join(sdir, "kinect")
        for sub in ("rgb", "depth", "label", "meta", "annotations"):
            os.makedirs(os.path.join(cdir, sub), exist_ok=True)
        with open(os.path.join(sdir, "object_id_list.txt"), "w") as f:
            f.write("".join(f"{o}\n" for o in ids))
        # objects in frame-0 camera coordinates: 0.5 m away, spread left/right, turned about the optical axis
        poses0 = []
        for k, oid in enumerate(ids):
            t = np.eye(4)
            t[:3, :3] = rotation_z(25.0 + 40 * k) @ rotation_x(180.0 * (k % 2))
            t[:3, 3] = [-0.08 + 0.16 * k, 0.02 * k, 0.5]
            poses0.append(t)
        cam_poses = np.stack([np.eye(4), np.eye(4)])
        cam_poses[1, :3, :3] = rotation_x(6.0)  # frame 1: camera tilted by 6 degrees
        cam_poses[1, :3, 3] = [0.0, -0.05, 0.005]
        np.save(os.path.join(cdir, "camK.npy"), camk)
        np.save(os.path.join(cdir, "camera_poses.npy"), cam_poses)
        table = np.eye(4)
        table[:3, :3] = rotation_x(180.0)
        table[2, 3] = 0.52
        np.save(os.path.join(cdir, "cam0_wrt_table.npy"), table)
        np.save(os.path.join(sdir, "rs_wrt_kn.npy"), np.tile(np.eye(4), (2, 1, 1)))
        coll = [random_labels(rng, num_points, 0.02)["collision"] for _ in ids]
        os.makedirs(os.path.join(root, "collision_label", f"scene_{scene:04d}"), exist_ok=True)
        np.savez(os.path.join(root, "collision_label", f"scene_{scene:04d}", "collision_labels.npz"), *coll)
        frames = []
        for ann in range(cam_poses.shape[0]):
            inv = np.linalg.inv(cam_poses[ann])
            objs = [(oid, inv @ p) for oid, p in zip(ids, poses0)]
            write_frame(cdir, ann, objs, camk, (h, w), rng)
            frames.append(objs)
        info["scenes"][scene] = {"object_ids": ids, "camera_poses": cam_poses, "frames": frames}
    return info
