"""The synthetic GraspNet generator: read back with the real reader, geometry checks, hand-known labels."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from fsg_jax.data import antipodal as ap
from fsg_jax.data import synth_library as lib
from fsg_jax.data import synth_render as rend
from fsg_jax.data import synthetic as syn
from fsg_jax.data.graspnet import KINECT_K, KINECT_SIZE, GraspNetRoot, scene_split
from fsg_jax.data.grasps import load_rects, viewpoint_params_to_matrix

TINY = dict(frames=2, objects=3, num_classes=10, points=6, seed=0, workers=1, progress=False)
TINY_SCENES = [0, 100, 130, 160]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("synthetic") / "root")
    info = syn.generate(root, TINY_SCENES, **TINY)
    return root, info, GraspNetRoot(root)


def read_ply_vertices(path: str) -> np.ndarray:
    data = open(path, "rb").read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    return np.frombuffer(data[end:end + 12 * n], "<f4").reshape(n, 3)


def model_surface(root: str, obj_id: int) -> np.ndarray:
    """The dense surface samples of a model (written after the hull vertices)."""
    pts = read_ply_vertices(os.path.join(root, "models", f"{obj_id:03d}", "nontextured.ply"))
    return pts[-syn.SURFACE_SAMPLES:]


def model_polytope(root: str, obj_id: int) -> ap.ConvexPolytope:
    """The convex model: the PLY's first vertices are the hull's (those its faces use)."""
    path = os.path.join(root, "models", f"{obj_id:03d}", "nontextured.ply")
    header = open(path, "rb").read(600).split(b"end_header")[0].decode("ascii").splitlines()
    n_faces = int(next(line for line in header if line.startswith("element face")).split()[-1])
    n_hull = len(read_ply_vertices(path)) - syn.SURFACE_SAMPLES
    assert n_faces > 0
    return ap.ConvexPolytope.from_points(read_ply_vertices(path)[:n_hull])


def project(points_cam: np.ndarray, camk: np.ndarray) -> np.ndarray:
    return points_cam[:, :2] / points_cam[:, 2:] * camk[[0, 1], [0, 1]] + camk[:2, 2]


# ---- the files ------------------------------------------------------------------------------------------


def test_reader_loads_every_file(tiny):
    root, info, gn = tiny
    assert gn.scene_ids("all") == TINY_SCENES
    groups = info["class_groups"]
    for obj_id in range(TINY["num_classes"]):
        labels = gn.grasp_labels(obj_id)
        p = TINY["points"]
        assert labels.points.shape == (p, 3) and labels.offsets.shape == (p, 300, 12, 4, 3) and labels.scores.shape == (p, 300, 12, 4)
        with np.load(gn.grasp_label_path(obj_id), allow_pickle=False) as z:
            assert z["collision"].dtype == bool and z["collision"].shape == (p, 300, 12, 4)
        for name in ("nontextured.ply", "textured.obj", "textured.sdf", "textured.mtl", "texture_map.png"):
            assert os.path.getsize(os.path.join(root, "models", f"{obj_id:03d}", name)) > 0
    for scene in TINY_SCENES:
        ids = gn.object_ids(scene)
        assert 1 <= len(ids) <= TINY["objects"] and len(set(ids)) == len(ids)
        group = {"train": "seen", "test_seen": "seen", "test_similar": "similar", "test_novel": "novel"}[scene_split(scene)]
        assert set(ids) <= set(groups[group])
        np.testing.assert_allclose(gn.camK(scene), KINECT_K)
        poses = gn.camera_poses(scene)
        assert poses.shape == (TINY["frames"], 4, 4)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
        assert gn.cam0_wrt_table(scene).shape == (4, 4)
        assert np.load(os.path.join(gn.scene_dir(scene), "rs_wrt_kn.npy")).shape == (TINY["frames"], 4, 4)
        coll = gn.collision_labels(scene)
        assert len(coll) == len(ids)
        for arr, obj_id in zip(coll, ids):
            assert arr.shape == (TINY["points"], 300, 12, 4)
        for ann in gn.ann_ids(scene):
            assert gn.rgb(scene, ann, shape=(720, 1280)).dtype == np.uint8
            assert gn.depth(scene, ann, shape=(720, 1280)).max() > 0
            label = gn.label(scene, ann, shape=(720, 1280))
            assert set(np.unique(label)) <= {0} | {i + 1 for i in ids}
            meta = gn.meta(scene, ann)
            assert list(meta.object_ids) == ids and meta.factor_depth == 1000.0
            np.testing.assert_allclose(meta.intrinsics, KINECT_K)
            xml = gn.annotation_poses(scene, ann)
            assert [oid for oid, _ in xml] == ids
            for (_, pose_xml), pose_meta in zip(xml, meta.poses):
                np.testing.assert_allclose(pose_xml, pose_meta, atol=2e-4)  # 4-decimal XML
    assert not [n for d, _, files in os.walk(root) for n in files + [d] if ".partial" in n]


def test_meta_mat_keys_and_dtypes(tiny):
    import scipy.io

    root, _, gn = tiny
    mat = scipy.io.loadmat(gn.frame_path(0, "meta", 0))
    n = len(gn.object_ids(0))
    assert mat["poses"].dtype == np.float32 and mat["poses"].shape == (3, 4, n)
    assert mat["cls_indexes"].shape == (1, n) and mat["cls_indexes"].dtype == np.int64
    assert mat["intrinsic_matrix"].dtype == np.float64 and mat["factor_depth"].tolist() == [[1000.0]]
    xml = open(gn.frame_path(0, "annotations", 0)).read().splitlines()
    assert xml[0] == '<?xml version="1.0" ?>' and xml[1] == "<scene>" and xml[2] == "    <obj>"
    assert xml[3].startswith("        <obj_id>") and xml[6].strip().startswith("<pos_in_world>")
    assert all(len(v.split(".")[1]) == 4 for v in xml[6].strip()[len("<pos_in_world>"):-len("</pos_in_world>")].split())


def test_frame_relations(tiny):
    """Objects are static: camera_poses[k] @ pose_k is the same for every k, and they rest on the table."""
    _, _, gn = tiny
    for scene in TINY_SCENES:
        cams = gn.camera_poses(scene)
        table = gn.cam0_wrt_table(scene)
        world = [cams[k] @ gn.meta(scene, k).poses for k in gn.ann_ids(scene)]
        np.testing.assert_allclose(world[0], world[-1], atol=1e-5)
        in_table = table[None] @ world[0]
        z = in_table[:, 2, 3]
        assert (z > 0.005).all() and (z < 0.1).all()
        # cameras look down at the table from 0.3-0.45 m
        assert ((table @ cams)[:, 2, 2] < -0.8).all()


def test_projected_models_land_on_their_labels_and_depths(tiny):
    root, _, gn = tiny
    for scene in TINY_SCENES:
        camk = gn.camK(scene)
        for ann in gn.ann_ids(scene):
            label, depth_m = gn.label(scene, ann), gn.depth(scene, ann) / 1000.0
            meta = gn.meta(scene, ann)
            for obj_id, pose in zip(meta.object_ids, meta.poses):
                cam = model_surface(root, int(obj_id)) @ pose[:3, :3].T + pose[:3, 3]
                uv = np.round(project(cam, camk)).astype(int)
                inside = (uv[:, 0] >= 0) & (uv[:, 0] < 1280) & (uv[:, 1] >= 0) & (uv[:, 1] < 720)
                u, v, z = uv[inside, 0], uv[inside, 1], cam[inside, 2]
                visible = np.abs(depth_m[v, u] - z) < 0.004  # the depth image sees this point
                if inside.mean() < 0.5:
                    continue  # an object at the image border
                assert visible.mean() > 0.2, (scene, ann, obj_id)
                assert (label[v[visible], u[visible]] == obj_id + 1).mean() >= 0.9, (scene, ann, obj_id)


def test_depth_never_sees_through_an_object(tiny):
    """Front-facing model points: the depth image is never farther than them (nothing shows through), and
    where it is at their depth the label is theirs."""
    root, _, gn = tiny
    for scene in TINY_SCENES:
        camk = gn.camK(scene)
        for ann in gn.ann_ids(scene):
            label, depth_m = gn.label(scene, ann), gn.depth(scene, ann) / 1000.0
            meta = gn.meta(scene, ann)
            for obj_id, pose in zip(meta.object_ids, meta.poses):
                poly = model_polytope(root, int(obj_id))
                pts = model_surface(root, int(obj_id)).astype(np.float64)
                normals = poly.normals[(pts @ poly.normals.T - poly.offsets).argmax(axis=1)]
                cam = pts @ pose[:3, :3].T + pose[:3, 3]
                facing = np.einsum("ij,ij->i", normals @ pose[:3, :3].T, -cam) > 0.3 * np.linalg.norm(cam, axis=1)
                uv = np.round(project(cam, camk)).astype(int)
                ok = facing & (uv[:, 0] >= 0) & (uv[:, 0] < 1280) & (uv[:, 1] >= 0) & (uv[:, 1] < 720)
                if ok.sum() < 20:
                    continue
                d, z = depth_m[uv[ok, 1], uv[ok, 0]], cam[ok, 2]
                assert (d <= z + 0.004).mean() >= 0.95, (scene, ann, obj_id)
                seen = np.abs(d - z) < 0.004
                assert (label[uv[ok, 1], uv[ok, 0]][seen] == obj_id + 1).mean() >= 0.9


def test_reduced_resolution_scales_camk(tmp_path):
    root = str(tmp_path / "small")
    syn.generate(root, [0], frames=1, objects=2, num_classes=4, points=2, resolution=(320, 180), progress=False)
    gn = GraspNetRoot(root)
    camk = gn.camK(0)
    np.testing.assert_allclose(camk[0], KINECT_K[0] / 4)
    np.testing.assert_allclose(camk[1], KINECT_K[1] / 4)
    label, depth_m = gn.label(0, 0, shape=(180, 320)), gn.depth(0, 0, shape=(180, 320)) / 1000.0
    for obj_id, pose in zip(gn.meta(0, 0).object_ids, gn.meta(0, 0).poses):
        cam = model_surface(root, int(obj_id)) @ pose[:3, :3].T + pose[:3, 3]
        uv = np.round(project(cam, camk)).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 180)
        seen = ok.copy()
        seen[ok] = np.abs(depth_m[uv[ok, 1], uv[ok, 0]] - cam[ok, 2]) < 0.006
        assert seen.sum() > 20 and (label[uv[seen, 1], uv[seen, 0]] == obj_id + 1).mean() >= 0.85


def test_kinect_noise_is_small_and_drops_edges():
    rng = np.random.default_rng(0)
    depth = np.full((60, 80), 0.45)
    depth[20:40, 30:50] = 0.40  # a box in front of the table
    noisy = rend.kinect_noise(depth, rng)
    kept = noisy > 0
    assert 0.9 < kept.mean() < 1.0
    assert np.abs(noisy[kept] - depth[kept]).max() < 0.02 and np.abs(noisy[kept] - depth[kept]).std() < 0.004
    edge = np.zeros_like(kept)
    edge[19:21, 30:50] = True
    assert (~kept[edge]).mean() > 0.3  # dropout concentrates on depth edges


def test_rects_are_centred_on_their_objects(tiny):
    root, _, gn = tiny
    total = 0
    for scene in TINY_SCENES:
        camk = gn.camK(scene)
        for ann in gn.ann_ids(scene):
            rects = load_rects(root, scene, ann)
            meta = gn.meta(scene, ann)
            silhouettes = {}
            for obj_id, pose in zip(meta.object_ids, meta.poses):
                cam = model_surface(root, int(obj_id)) @ pose[:3, :3].T + pose[:3, 3]
                mask = np.zeros((720, 1280), np.uint8)
                cv2.fillConvexPoly(mask, cv2.convexHull(np.round(project(cam, camk)).astype(np.int32)), 1)
                silhouettes[int(obj_id)] = cv2.distanceTransform(1 - mask, cv2.DIST_L2, 5)
            c = np.round(rects[:, :2]).astype(int)
            inside = (c[:, 0] >= 0) & (c[:, 0] < 1280) & (c[:, 1] >= 0) & (c[:, 1] < 720)
            dist = np.array([silhouettes[int(r[6])][y, x] for r, (x, y) in zip(rects[inside], c[inside])])
            total += len(dist)
            if len(dist):
                assert (dist <= 10).mean() >= 0.9, (scene, ann)
    assert total > 0


def test_split_logic_and_default_scene_ids():
    assert syn.default_scene_ids(20) == list(range(10)) + [100, 101] + list(range(130, 134)) + list(range(160, 164))
    assert syn.default_scene_ids(1) == [0]
    assert syn.default_scene_ids(4) == [0, 100, 130, 160]
    groups = lib.class_groups(88)
    assert groups["seen"] == list(range(67)) and len(groups["similar"]) == 10 and len(groups["novel"]) == 11
    # the default demo dataset puts every few-shot fold class into train scenes
    train = [c for s in syn.default_scene_ids(20) if s < 100 for c in syn.scene_object_ids(s, 6, groups, 0)]
    assert {c for fold in lib.FEW_SHOT_FOLDS for c in fold} <= set(train)
    assert set(train) <= set(groups["seen"])
    similar = {c for s in range(130, 134) for c in syn.scene_object_ids(s, 6, groups, 0)}
    novel = {c for s in range(160, 164) for c in syn.scene_object_ids(s, 6, groups, 0)}
    assert similar <= set(groups["similar"]) and novel <= set(groups["novel"])
    # similar classes reuse a seen shape, novel ones never do
    specs = lib.build_class_specs(88, 0)
    seen_meshes = {specs[c].mesh for c in groups["seen"]}
    assert all(specs[c].mesh in seen_meshes for c in groups["similar"])
    assert not any(specs[c].mesh in seen_meshes for c in groups["novel"])
    assert len({(sp.mesh, sp.extents_m) for sp in specs}) == 88


# ---- hand-known force closure and collisions --------------------------------------------------------------


def box(sx, sy, sz):
    return ap.ConvexPolytope.from_points(np.array([[x, y, z] for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2) for z in (-sz / 2, sz / 2)]))


def sphere(radius, n=400):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z**2)
    t = np.pi * (1 + 5**0.5) * i
    return ap.ConvexPolytope.from_points(radius * np.stack([r * np.cos(t), r * np.sin(t), z], 1))


def frames_for(approach, angles=ap.ANGLES):
    a = np.tile(np.asarray(approach, np.float32), (len(angles), 1))
    return viewpoint_params_to_matrix(a, np.asarray(angles, np.float32))[None]  # (1, A, 3, 3)


def test_box_grasped_across_its_faces_is_valid_with_low_mu():
    poly = box(0.06, 0.04, 0.03)
    top = np.array([0.0, 0.0, 0.015])
    frames = frames_for([0, 0, -1], [0.0, np.pi / 12, np.pi / 2])  # closing y = (0,1,0), 15 deg off it, (1,0,0)
    mu, width = ap.point_labels(poly, top, frames)
    # angle 0: closing along y across the 4 cm faces, normals parallel to the closing axis
    np.testing.assert_allclose(mu[0, 0], 0.1)
    np.testing.assert_allclose(width[0, 0], 0.04 + 2 * ap.JAW_CLEARANCE_M, atol=1e-6)
    # 15 deg off the face normal: needs tan(15 deg) = 0.27 -> 0.3
    np.testing.assert_allclose(mu[0, 1], 0.3)
    # approach along the box's long axis from its end face: closing across the 4 cm faces again
    mu_side, _ = ap.point_labels(poly, np.array([0.03, 0.0, 0.0]), frames_for([-1, 0, 0], [0.0]))
    np.testing.assert_allclose(mu_side[0, 0], 0.1)


def test_sphere_grasp_through_the_centre_is_valid_and_a_shallow_one_is_not():
    poly = sphere(0.02)
    top = np.array([0.0, 0.0, poly.vertices[:, 2].max()])
    mu, width = ap.point_labels(poly, top, frames_for([0, 0, -1]))
    # depth 0.04: the contact line (at depth/2 = 2 cm) runs through the centre -> antipodal, mu 0.1
    # (0.2 where a facet of the 400-point hull tilts more than atan 0.1 = 5.7 deg)
    through = mu[0, :, 3]
    assert ((through > 0) & (through <= np.float32(0.2))).all() and (through == np.float32(0.1)).sum() >= 10
    np.testing.assert_allclose(width[0, :, 3], 0.04 + 2 * ap.JAW_CLEARANCE_M, atol=1e-3)
    # depth 0.01: the line cuts the cap 5 mm down, contacts 49 deg off the closing axis -> no mu <= 1 works
    assert (mu[0, :, 0] == -1).all()


def test_grasps_that_miss_or_are_too_wide_are_invalid():
    poly = box(0.06, 0.04, 0.03)
    top = np.array([0.0, 0.0, 0.015])
    # approach pointing away from the object: the fingers close on air
    mu, _ = ap.point_labels(poly, top, frames_for([0, 0, 1]))
    assert (mu == -1).all()
    # a point beside the object: the closing axis misses it
    mu, _ = ap.point_labels(poly, np.array([0.0, 0.08, 0.0]), frames_for([0, 0, -1]))
    assert (mu == -1).all()
    # 12 cm across: wider than the 10 cm gripper
    long = box(0.12, 0.12, 0.03)
    mu, _ = ap.point_labels(long, np.array([0.0, 0.0, 0.015]), frames_for([0, 0, -1], [0.0]))
    assert (mu == -1).all()


def test_collision_labels_flag_a_gripper_entering_the_table():
    pose = np.eye(4)
    pose[2, 3] = 0.0125  # a 2.5 cm tall box resting on the table
    top = np.array([0.0, 0.0, 0.0125])
    rot = frames_for([0, 0, -1], [0.0])[0]
    widths = np.full((1, 4), 0.05, np.float32)
    plane_n, plane_b = np.array([0.0, 0.0, 1.0]), -0.0125
    # fingertips reach 1..4 cm below the top face of a 2.5 cm box: the 3 and 4 cm grasps enter the table
    assert ap.gripper_below_plane(top, rot, widths, plane_n, plane_b).tolist() == [[False, False, True, True]]
    # and scene_collisions marks exactly those in the label arrays
    frames = ap.grasp_frames()
    labels = ap.ObjectLabels(top[None].astype(np.float32), np.zeros((1, 300, 12, 4, 3), np.float32),
                             np.full((1, 300, 12, 4), -1.0, np.float32), np.zeros((1, 300, 12, 4), bool))
    v = int(np.argmax(-frames[:, 0, 2, 0]))  # the most top-down view
    labels.scores[0, v, 0] = 0.1
    labels.offsets[0, v, 0, :, 2] = 0.05
    coll = ap.scene_collisions(labels, pose, [], frames)
    assert coll[0, v, 0].tolist() == [False, False, True, True]
    assert coll.sum() == 2  # invalid entries stay False


def test_collision_labels_flag_a_neighbour_in_the_fingers():
    poly = box(0.06, 0.04, 0.03)
    top = np.array([0.0, 0.0, 0.015])
    rot = frames_for([0, 0, -1], [0.0])[0]  # closing along y, fingers at |y| in [w/2, w/2 + 1 cm]
    widths = np.full((1, 4), 0.05, np.float32)
    assert not ap.gripper_hits_polytope(poly, top, rot, widths).any()  # own body stays between the fingers
    neighbour = box(0.02, 0.02, 0.02)
    touching = neighbour.transformed(np.array([[1, 0, 0, 0], [0, 1, 0, 0.035], [0, 0, 1, 0.01], [0, 0, 0, 1.0]]))
    far = neighbour.transformed(np.array([[1, 0, 0, 0], [0, 1, 0, 0.2], [0, 0, 1, 0.01], [0, 0, 0, 1.0]]))
    assert ap.gripper_hits_polytope(touching, top, rot, widths).all()
    assert not ap.gripper_hits_polytope(far, top, rot, widths).any()


def test_labels_of_a_generated_model_are_plausible(tiny):
    _, _, gn = tiny
    labels = gn.grasp_labels(0)
    valid = labels.scores > 0
    assert valid.any()
    assert set(np.unique(labels.scores[valid]).round(1)) <= set(ap.MU_GRID.round(1).tolist())
    w = labels.offsets[..., 2][valid]
    assert (w > 0).all() and (w <= ap.MAX_WIDTH_M + 1e-6).all()
    np.testing.assert_allclose(labels.offsets[0, 0, :, 0, 0], np.arange(12) * np.pi / 12, atol=1e-6)
    np.testing.assert_allclose(labels.offsets[0, 0, 0, :, 1], [0.01, 0.02, 0.03, 0.04], atol=1e-7)


# ---- determinism, CLI, layering --------------------------------------------------------------------------


def tree_digest(root: str) -> dict[str, str]:
    out = {}
    for d, _, files in os.walk(root):
        for name in files:
            path = os.path.join(d, name)
            out[os.path.relpath(path, root)] = hashlib.sha256(open(path, "rb").read()).hexdigest()
    return out


def test_same_seed_gives_identical_bytes(tmp_path):
    kw = dict(frames=1, objects=2, num_classes=4, points=3, seed=7, progress=False)
    syn.generate(str(tmp_path / "a"), [0, 160], workers=1, **kw)
    syn.generate(str(tmp_path / "b"), [0, 160], workers=2, **kw)  # worker count must not matter
    a, b = tree_digest(str(tmp_path / "a")), tree_digest(str(tmp_path / "b"))
    assert a.keys() == b.keys() and len(a) > 20
    assert [k for k in a if a[k] != b[k]] == []
    info = json.load(open(tmp_path / "a" / "synthetic.json"))
    assert info["scenes"]["train"] == [0] and info["scenes"]["test_novel"] == [160]


# ---- every seed generates: the class library skips broken meshes ------------------------------------------

BROKEN_MESH = "random_urdfs/168/168.obj"  # pybullet_data ships it with every vertex nan


def test_every_seed_builds_one_library_of_usable_meshes():
    """Seeds 0-99 at 88 and 32 classes (the NaN-mesh crash hit 7 of them at 88): a library of distinct
    usable meshes, the same every time, and unchanged for seeds that never met a broken mesh."""
    assert "nan" in lib.mesh_problem(BROKEN_MESH)
    meshes = lib.library_meshes()
    met_broken = 0
    for num_classes in (88, 32):
        groups = lib.class_groups(num_classes)
        distinct = len(groups["seen"]) + len(groups["novel"])
        for seed in range(100):
            specs = lib.build_class_specs(num_classes, seed)
            if seed < 10:
                assert specs == lib.build_class_specs(num_classes, seed)
            used = [specs[c].mesh for c in groups["seen"] + groups["novel"]]
            assert len(set(used)) == distinct and all(lib.mesh_problem(m) is None for m in used)
            order = np.random.default_rng(np.random.SeedSequence([seed, 1])).permutation(len(meshes))
            naive = [meshes[i] for i in order[:distinct]]
            if BROKEN_MESH in naive:  # the broken one is dropped and the next in the seed's order moves up
                met_broken += 1
                expected = [m for m in naive if m != BROKEN_MESH] + [meshes[order[distinct]]]
            else:
                expected = naive
            assert used == expected
    assert met_broken == 9  # seeds 5, 10, 41, 74, 76, 79, 92 at 88 classes; 10, 74 at 32
    for spec in lib.build_class_specs(88, 5):
        poly = lib.class_polytope(spec)
        assert np.isfinite(poly.vertices).all()
        np.testing.assert_allclose(np.ptp(poly.vertices, axis=0), spec.extents_m, rtol=0.15)


def test_broken_meshes_are_skipped_and_named(tmp_path, monkeypatch):
    """A library with unreadable, non-finite, flat and too-small meshes: they are skipped; a class given one
    anyway fails naming the class and the mesh."""
    cube = "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 2))
    files = {"good0": cube, "nan": "v nan nan nan\n" * 8, "flat": "".join(f"v {x} {y} 0\n" for x in (0, 1) for y in (0, 1, 2)),
             "three": "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "text": "v a b c\n", "good1": cube.replace("2", "3"),
             "good2": cube.replace("2", "5")}
    for name, text in files.items():
        (tmp_path / "random_urdfs" / name).mkdir(parents=True)
        (tmp_path / "random_urdfs" / name / f"{name}.obj").write_text(text)
    monkeypatch.setattr(lib, "pybullet_data_root", lambda: str(tmp_path))
    lib.library_meshes.cache_clear()
    lib.mesh_problem.cache_clear()
    try:
        problems = {m.split("/")[1]: lib.mesh_problem(m) for m in lib.library_meshes()}
        assert [k for k, v in problems.items() if v is None] == ["good0", "good1", "good2"]
        assert "nan" in problems["nan"] and "flat" in problems["flat"] and "at least 4" in problems["three"]
        assert "cannot be read" in problems["text"]
        for seed in range(5):  # 3 classes need 2 distinct meshes: always drawn from the good ones
            specs = lib.build_class_specs(3, seed)
            assert {sp.mesh.split("/")[1] for sp in specs} <= {"good0", "good1", "good2"}
        assert len({sp.mesh for sp in lib.build_class_specs(4, 0)}) == 3
        with pytest.raises(ValueError, match="--classes 5 needs 4 distinct usable meshes, pybullet_data has 3"):
            lib.build_class_specs(5, 0)
        bad = lib.ClassSpec(7, "seen", "random_urdfs/nan/nan.obj", (0.05, 0.05, 0.05), (1, 0, 0), (0, 1, 0), "solid", 2)
        with pytest.raises(ValueError, match=r"class 7: its library mesh .*random_urdfs/nan/nan\.obj has 8 of 8 vertices that are nan"):
            lib.class_polytope(bad)
    finally:
        lib.library_meshes.cache_clear()
        lib.mesh_problem.cache_clear()


# the smallest libraries in which these seeds draw the broken mesh (seed 5: at its 55th draw, 62 classes need 56)
@pytest.mark.parametrize("seed, classes", [(5, 62), (74, 8), (1356, 3)])
def test_seeds_that_drew_a_broken_mesh_generate_byte_identically(tmp_path, seed, classes):
    kw = dict(frames=1, objects=1, num_classes=classes, points=1, seed=seed, resolution=(16, 16), workers=2, progress=False)
    syn.generate(str(tmp_path / "a"), [0], **kw)
    syn.generate(str(tmp_path / "b"), [0], **kw)
    a, b = tree_digest(str(tmp_path / "a")), tree_digest(str(tmp_path / "b"))
    assert len(a) == 6 * classes + 12 and a == b
    assert sorted(os.listdir(tmp_path)) == ["a", "b"]  # no temporary sibling left


def test_a_few_seeds_generate_end_to_end(tmp_path):
    for seed in range(4):
        info = syn.generate(str(tmp_path / str(seed)), [0, 160], frames=1, objects=1, num_classes=3, points=1, seed=seed,
                            resolution=(16, 16), workers=1, progress=False)
        assert info["scenes"]["train"] == [0] and info["scenes"]["test_novel"] == [160]


@pytest.mark.parametrize("argv, needle", [
    (["--frames", "0"], "--frames"),
    (["--scene-ids", "0,200"], "--scene-ids"),
    (["--classes", "2"], "--classes"),
    (["--points", "0"], "--points"),
    (["--workers", "0"], "--workers"),
    (["--scenes", "0"], "--scenes"),
])
def test_cli_rejects_bad_arguments(tmp_path, capsys, argv, needle):
    from fsg_jax.cli import main

    assert main(["synth", "--out", str(tmp_path / "x"), "--no-progress"] + argv) == 2
    assert needle in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "x" / "scenes")


def test_cli_refuses_a_non_empty_out(tmp_path, capsys):
    from fsg_jax.cli import main

    (tmp_path / "keep.txt").write_text("mine")
    assert main(["synth", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "--force" in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["keep.txt"]


def test_data_layer_does_not_import_jax():
    code = "import sys, fsg_jax.data.synthetic, fsg_jax.data.antipodal, fsg_jax.data.convert; assert 'jax' not in sys.modules, 'jax imported'"
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONPATH": os.getcwd()})


def test_projection_matrix_reproduces_camk_to_the_pixel():
    """A box rendered straight down covers exactly the pixels whose centres its projected top face holds."""
    import pybullet as pb

    camk = KINECT_K
    client = pb.connect(pb.DIRECT)
    try:
        half = [0.05, 0.03, 0.01]
        body = pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client),
                                  pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client), physicsClientId=client)
        cam = np.eye(4)
        cam[:3, :3] = np.diag([1.0, -1.0, -1.0])
        cam[:3, 3] = [0.0, 0.0, 0.4]
        for shift in ([0.0, 0.0], [0.0003, 0.0002], [0.0123, -0.0071]):
            pb.resetBasePositionAndOrientation(body, [*shift, 0.0], [0, 0, 0, 1], physicsClientId=client)
            _, depth, seg = rend.render(pb, client, cam, camk, KINECT_SIZE)
            rows, cols = np.nonzero(seg == body)
            corners = np.array([[x, y, 0.01] for x in (-0.05, 0.05) for y in (-0.03, 0.03)]) + [*shift, 0.0]
            in_cam = corners @ cam[:3, :3] - cam[:3, :3].T @ cam[:3, 3]
            uv = project(in_cam, camk)
            assert (cols.min(), cols.max()) == (int(np.ceil(uv[:, 0].min())), int(np.floor(uv[:, 0].max())))
            assert (rows.min(), rows.max()) == (int(np.ceil(uv[:, 1].min())), int(np.floor(uv[:, 1].max())))
            np.testing.assert_allclose(depth[rows, cols], 0.39, atol=1e-4)  # metric z of the top face
    finally:
        pb.disconnect(client)


# graspnetAPI itself (opt-in: it needs numpy < 2, so it lives in another environment). Point
# FSG_GRASPNETAPI_PYTHON at a Python with `pip install --no-deps graspnetapi` + numpy<2, transforms3d, scipy,
# opencv-python-headless, tqdm, Pillow, trimesh. open3d and the dex-net evaluator are stubbed out: the loaders
# used here do not need them (only get_camera_intrinsic touches open3d, for a 3x3 matrix).
GRASPNETAPI_SCRIPT = r'''
import os, sys, types
import numpy as np
o3d = types.ModuleType("open3d")
class _Intr:
    def set_intrinsics(self, w, h, fx, fy, cx, cy):
        self.intrinsic_matrix = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
class _Params:
    def __init__(self):
        self.intrinsic = _Intr()
o3d.camera = types.SimpleNamespace(PinholeCameraParameters=_Params)
sys.modules["open3d"] = o3d
import importlib.util
spec = importlib.util.find_spec("graspnetAPI")
pkg = types.ModuleType("graspnetAPI"); pkg.__path__ = list(spec.submodule_search_locations)
sys.modules["graspnetAPI"] = pkg  # skip graspnetAPI/__init__ (it imports the dex-net evaluator)
from graspnetAPI.graspnet import GraspNet
root, out, scenes, frames = sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(",")], int(sys.argv[4])
g = GraspNet(root, camera="kinect", split="custom", sceneIds=scenes)
labels = g.loadGraspLabels()
for scene in scenes:
    coll = g.loadCollisionLabels(scene)
    for ann in range(frames):
        assert g.loadRGB(scene, "kinect", ann).shape == (720, 1280, 3)
        assert g.loadDepth(scene, "kinect", ann).dtype == np.uint16
        assert g.loadMask(scene, "kinect", ann).max() > 0
        g.loadWorkSpace(scene, "kinect", ann)
        gg = g.loadGrasp(scene, ann, format="6d", camera="kinect", grasp_labels=labels, collision_labels=coll, fric_coef_thresh=1.0)
        rg = gg.to_rect_grasp_group("kinect")
        np.save(os.path.join(out, f"{scene}_{ann}.npy"), np.zeros((0, 7)) if rg is None else rg.rect_grasp_group_array)
'''


@pytest.mark.skipif(not os.environ.get("FSG_GRASPNETAPI_PYTHON"), reason="set FSG_GRASPNETAPI_PYTHON to a Python with graspnetAPI")
def test_graspnetapi_loads_what_we_write_and_agrees_on_rects(tiny, tmp_path):
    root, _, _ = tiny
    script = tmp_path / "check.py"
    script.write_text(GRASPNETAPI_SCRIPT)
    subprocess.run([os.environ["FSG_GRASPNETAPI_PYTHON"], str(script), root, str(tmp_path),
                    ",".join(map(str, TINY_SCENES)), str(TINY["frames"])], check=True)
    for scene in TINY_SCENES:
        for ann in range(TINY["frames"]):
            api = np.load(tmp_path / f"{scene}_{ann}.npy")
            ours = load_rects(root, scene, ann, approach_cos_min=0.99)
            api_u = np.unique(api.astype(np.float32).round(3), axis=0)
            ours_u = np.unique(ours.round(3), axis=0)
            assert api_u.shape == ours_u.shape
            np.testing.assert_allclose(api_u, ours_u, atol=2e-3)
