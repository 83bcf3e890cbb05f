"""Check our GraspNet label conversion against the real graspnetAPI 1.2.11, row for row.

For every scene / frame / camera of a GraspNet-format root and every friction threshold it compares

* ``fsg_jax.data.grasps.load_grasps_6d(root, scene, ann, camera, thresh)`` with graspnetAPI's
  ``GraspNet(root, camera, split='custom', sceneIds=[...]).loadGrasp(scene, ann, '6d', camera,
  grasp_labels, collision_labels, thresh).grasp_group_array`` (N, 17);
* ``load_rects(root, scene, ann, camera, thresh, approach_cos_min=0.99)`` (and the object-major
  ``scene_rects`` route) with ``loadGrasp(...).to_rect_grasp_group(camera).rect_grasp_group_array``
  after removing graspnetAPI's duplicate depth copies (see `dedupe_depth_copies`).

"identical" means the same shape and every value equal (``==`` on the float32 values; graspnetAPI keeps
its float32 rows in a float64 array, which is exact). "bitwise" also distinguishes -0.0 from 0.0.

Environment (graspnetAPI's supported numpy is 1.x; with its declared deps it does not install on Python 3.11):

    python3.11 -m venv /tmp/gapi-venv
    /tmp/gapi-venv/bin/pip install "numpy<2" scipy opencv-python-headless transforms3d tqdm trimesh Pillow
    /tmp/gapi-venv/bin/pip install --no-deps graspnetapi==1.2.11

Runs (from the repo root; exit status 0 iff everything is identical):

    export PYTHONPATH=$PWD
    /tmp/gapi-venv/bin/python benchmarks/check_graspnetapi.py --out /tmp/gapi.json            # the fixture
    /tmp/gapi-venv/bin/python benchmarks/check_graspnetapi.py --variant hard --camera-poses-dtype float32 --time
    # our code under numpy 2 (the project's venv) against graspnetAPI under numpy 1:
    /tmp/gapi-venv/bin/python benchmarks/check_graspnetapi.py --variant hard --write-root /tmp/gapi-hard
    .venv/bin/python benchmarks/check_graspnetapi.py --root /tmp/gapi-hard --save-ours /tmp/ours-np2.npz
    /tmp/gapi-venv/bin/python benchmarks/check_graspnetapi.py --root /tmp/gapi-hard --ours-npz /tmp/ours-np2.npz

Only ``graspnetAPI.graspnet`` and ``graspnetAPI.grasp`` are exercised. Heavy imports that are not on that
path are stubbed (and the stubs reported in the JSON):

* ``open3d`` (400 MB, needs libusb, plotly and dash to import): if it does not import, a stub providing only
  ``camera.PinholeCameraParameters().intrinsic.set_intrinsics(w, h, fx, fy, cx, cy)`` /
  ``.intrinsic_matrix`` (all that ``utils.get_camera_intrinsic`` uses, and it is the only open3d call on
  the compared path) is put in ``sys.modules``. ``--open3d real`` insists on the real package.
* ``graspnetAPI.graspnet_eval`` (imported by ``graspnetAPI/__init__``; needs dex-net, cvxopt, autolab_core
  ...) is replaced by an empty module with a placeholder ``GraspNetEval`` when it does not import.

``GraspNet.__init__`` is used as is: with ``split='custom'`` it only builds path lists and reads
``object_id_list.txt``, which the fixture has.

The ``hard`` variant starts from ``write_fixture`` and rewrites, for both scenes: more label points,
random 3-D object rotations and positions, more frames with random camera rotations (frame 0 identity,
as in GraspNet), ``camera_poses.npy`` stored as ``--camera-poses-dtype`` (float32 or float64), and a
``realsense`` copy of the kinect folder so both intrinsics tables are exercised. Images / meta files of the
extra frames are not written: neither route reads them.

Findings this script pinned down (Python 3.11, graspnetAPI 1.2.11): with numpy 1.26 and the real open3d
0.20 or the stub, every 6-DoF row and every de-duplicated rect row is bit-identical to ours, for our code
run under numpy 1.26 and under numpy 2.4. Two numpy-2 traps:

* graspnetAPI itself under numpy 2 is not the reference: NEP 50 promotes its ``generate_views`` to float64
  (the float64 ``phi`` no longer defers to the float32 index array), which moves rotation entries by up to
  ~9e-5 and rect coordinates by up to ~0.01 px. We pin the numpy-1 (float32) values.
* a ``np.float64`` friction threshold under numpy 2 compares float32 mu in float64 and drops the entries
  with mu == float32(t) for t in {0.1, 0.2, 0.3, 0.4, 0.6, 0.8}; ``_valid_mask`` now compares in float32
  as numpy 1 does (tests/data/test_grasps.py::test_threshold_scalar_type_does_not_matter).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
import types

import numpy as np

THRESHOLDS = (0.4, 1.0)


# ------------------------------------------------------------------------------------------------------
# graspnetAPI import (with stubs for what is not on the compared path)


def _open3d_stub() -> types.ModuleType:
    o3d = types.ModuleType("open3d")
    o3d.__fsg_stub__ = True

    class PinholeCameraIntrinsic:
        def __init__(self):
            self.width, self.height = -1, -1
            self.intrinsic_matrix = np.eye(3, dtype=np.float64)

        def set_intrinsics(self, width, height, fx, fy, cx, cy):
            # open3d stores an Eigen Matrix3d; intrinsic_matrix returns it as a float64 array
            self.width, self.height = int(width), int(height)
            self.intrinsic_matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    class PinholeCameraParameters:
        def __init__(self):
            self.intrinsic = PinholeCameraIntrinsic()
            self.extrinsic = np.eye(4)

    def _unavailable(name):
        def f(*a, **k):
            raise RuntimeError(f"open3d stub: {name} is not available (not on the compared path)")
        return f

    o3d.camera = types.SimpleNamespace(PinholeCameraParameters=PinholeCameraParameters, PinholeCameraIntrinsic=PinholeCameraIntrinsic)
    o3d.geometry = types.SimpleNamespace(PointCloud=_unavailable("geometry.PointCloud"), TriangleMesh=_unavailable("geometry.TriangleMesh"))
    o3d.utility = types.SimpleNamespace(Vector3dVector=_unavailable("utility.Vector3dVector"))
    o3d.io = types.SimpleNamespace(read_point_cloud=_unavailable("io.read_point_cloud"))
    o3d.visualization = types.SimpleNamespace(draw_geometries=_unavailable("visualization.draw_geometries"))
    return o3d


def import_graspnetapi(open3d_mode: str = "auto") -> dict:
    """Import graspnetAPI (GraspNet, GraspGroup), stubbing open3d / graspnet_eval where needed."""
    stubs = []
    if open3d_mode == "stub":
        sys.modules["open3d"] = _open3d_stub()
        stubs.append("open3d")
    else:
        try:
            importlib.import_module("open3d")
        except Exception as err:  # ImportError, or OSError for a missing libusb
            if open3d_mode == "real":
                raise
            sys.modules.pop("open3d", None)
            sys.modules["open3d"] = _open3d_stub()
            stubs.append(f"open3d ({type(err).__name__}: {err})")
    try:
        import graspnetAPI  # noqa: F401  (runs __init__, which imports graspnet_eval)
    except Exception as err:
        for name in [m for m in sys.modules if m == "graspnetAPI" or m.startswith("graspnetAPI.")]:
            del sys.modules[name]
        ev = types.ModuleType("graspnetAPI.graspnet_eval")

        class GraspNetEval:  # placeholder: evaluation is not on the compared path
            def __init__(self, *a, **k):
                raise RuntimeError("graspnet_eval is stubbed in this check")

        ev.GraspNetEval = GraspNetEval
        sys.modules["graspnetAPI.graspnet_eval"] = ev
        stubs.append(f"graspnetAPI.graspnet_eval ({type(err).__name__}: {err})")
        import graspnetAPI  # noqa: F401
    from graspnetAPI.graspnet import GraspNet
    from graspnetAPI.grasp import GraspGroup

    import graspnetAPI as gapi

    return {"GraspNet": GraspNet, "GraspGroup": GraspGroup, "version": getattr(gapi, "__version__", "?"),
            "path": os.path.dirname(gapi.__file__), "stubs": stubs}


# ------------------------------------------------------------------------------------------------------
# Hard fixture variant


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation matrix (from a random unit quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    t = np.deg2rad(rng.uniform(-max_deg, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def write_hard_fixture(root: str, seed: int, num_points: int, num_frames: int, cam_dtype: str, cameras) -> None:
    from fsg_jax.data.fixture import write_annotation_xml, write_fixture

    write_fixture(root, seed=seed, num_points=num_points)
    rng = np.random.default_rng(seed + 1)
    for scene in (0, 130):
        sdir = os.path.join(root, "scenes", f"scene_{scene:04d}")
        with open(os.path.join(sdir, "object_id_list.txt")) as f:
            ids = [int(line) for line in f if line.strip()]
        poses0 = []
        for _ in ids:
            t = np.eye(4)
            t[:3, :3] = random_rotation(rng)
            t[:3, 3] = [rng.uniform(-0.2, 0.2), rng.uniform(-0.12, 0.12), rng.uniform(0.35, 0.9)]
            poses0.append(t)
        cam_poses = np.tile(np.eye(4), (num_frames, 1, 1))
        for k in range(1, num_frames):
            cam_poses[k, :3, :3] = small_rotation(rng, 40.0)
            cam_poses[k, :3, 3] = rng.uniform(-0.1, 0.1, 3)
        cam_poses = cam_poses.astype(cam_dtype)
        kdir = os.path.join(sdir, "kinect")
        for cam in cameras:
            cdir = os.path.join(sdir, cam)
            if cam != "kinect" and not os.path.isdir(cdir):
                shutil.copytree(kdir, cdir)
        for cam in cameras:
            cdir = os.path.join(sdir, cam)
            np.save(os.path.join(cdir, "camera_poses.npy"), cam_poses)
            for ann in range(num_frames):
                inv = np.linalg.inv(cam_poses[ann].astype(np.float64))
                write_annotation_xml(os.path.join(cdir, "annotations", f"{ann:04d}.xml"), [(o, inv @ p) for o, p in zip(ids, poses0)])


# ------------------------------------------------------------------------------------------------------
# Comparison


def mask_index(gn, scene: int, ann: int, camera: str, grasp_labels, collision_labels, thresh: float) -> np.ndarray:
    """(object position, point, view, angle, depth) of every row of loadGrasp(ann, '6d'), in its order.

    graspnetAPI builds each object's rows by boolean-mask indexing of (P, 300, 12, 4) arrays with
    ``mask1 = (mu <= thresh) & (mu > 0) & ~collision``, which enumerates the True entries in C order, i.e.
    ``np.nonzero(mask1)``; objects follow the annotation XML order. Computed here from graspnetAPI's own
    loaders, independently of our code.
    """
    from graspnetAPI.utils.utils import get_obj_pose_list
    from graspnetAPI.utils.xmlhandler import xmlReader

    xml = os.path.join(gn.root, "scenes", f"scene_{scene:04d}", camera, "annotations", f"{ann:04d}.xml")
    obj_list, _ = get_obj_pose_list(np.eye(4), xmlReader(xml).getposevectorlist())
    coll = collision_labels[f"scene_{scene:04d}"]
    parts = [np.zeros((0, 5), np.int64)]
    for i, obj in enumerate(obj_list):
        mu = grasp_labels[obj][2]
        nz = np.nonzero((mu <= thresh) & (mu > 0) & ~coll[i])
        parts.append(np.stack([np.full_like(nz[0], i), *nz], axis=1))
    return np.concatenate(parts)


def dedupe_depth_copies(rects: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Keep-mask: drop a rect row equal (all 7 values) to an earlier row of the same (object, point, view, angle).

    to_rect_grasp_group does not encode depth, so the up-to-4 depth entries of one (point, view, angle)
    project to the same rect whenever their widths agree. Plain dictionary pass, independent of our code.
    """
    seen: set = set()
    keep = np.zeros(rects.shape[0], bool)
    for k in range(rects.shape[0]):
        key = (tuple(index[k, :4].tolist()), tuple(rects[k].tolist()))
        if key not in seen:
            seen.add(key)
            keep[k] = True
    return keep


def compare(ours: np.ndarray, theirs: np.ndarray) -> dict:
    ours64 = np.asarray(ours, np.float64)
    theirs64 = np.asarray(theirs, np.float64)
    out = {"rows_ours": int(ours64.shape[0]), "rows_theirs": int(theirs64.shape[0])}
    if ours64.shape != theirs64.shape:
        out.update(identical=False, bitwise=False, max_abs_diff=None, note=f"shape {ours64.shape} vs {theirs64.shape}")
        return out
    diff = np.abs(ours64 - theirs64)
    out["identical"] = bool(np.array_equal(ours64, theirs64))
    out["bitwise"] = bool(np.array_equal(ours64.view(np.uint64), theirs64.view(np.uint64)))
    out["max_abs_diff"] = float(diff.max()) if diff.size else 0.0
    out["rows_differing"] = int((diff > 0).any(axis=1).sum()) if diff.size else 0
    if diff.size and out["max_abs_diff"] > 0:
        out["max_abs_diff_per_column"] = [float(v) for v in diff.max(axis=0)]
    return out


def _key(camera: str, scene: int, ann: int, thresh: float, what: str) -> str:
    return f"{camera}/{scene}/{ann}/{thresh!r}/{what}"


def ours_for_scene(ours_root, scene: int, anns, thresh: float, camera: str, timing: dict | None = None) -> dict:
    """Our arrays for every frame of a scene: 6d rows, rects (load_rects), rects via scene_rects, label index."""
    from fsg_jax.data import grasps as G

    out = {}
    via_scene = dict(G.scene_rects(ours_root, scene, anns, fric_coef_thresh=thresh, approach_cos_min=0.99))
    for ann in anns:
        t0 = time.perf_counter()
        g6 = G.load_grasps_6d(ours_root, scene, ann, camera, thresh)
        t1 = time.perf_counter()
        fr = G.load_frame_rects(ours_root, scene, ann, camera, thresh, approach_cos_min=0.99)
        t2 = time.perf_counter()
        rects = G.load_rects(ours_root, scene, ann, camera, thresh, approach_cos_min=0.99)
        if timing is not None:
            timing[ann] = {"ours_load_grasps_6d": t1 - t0, "ours_load_rects": t2 - t1}
        out[ann] = {"6d": g6, "rects": rects, "scene_rects": via_scene[ann].rects, "index": fr.index}
    return out


def cameras_in(root: str) -> list[str]:
    from fsg_jax.data.graspnet import CAMERAS, GraspNetRoot

    found = []
    for cam in CAMERAS:
        try:
            if GraspNetRoot(root, cam).available_scene_ids():
                found.append(cam)
        except FileNotFoundError:
            pass
    return found


def save_ours(root: str, cameras, thresholds, path: str) -> None:
    """Our arrays for the whole root, to compare under another numpy (graspnetAPI needs numpy 1.x)."""
    from fsg_jax.data.graspnet import GraspNetRoot

    arrays = {"numpy_version": np.array(np.__version__)}
    for camera in cameras:
        ours_root = GraspNetRoot(root, camera, label_cache_size=8)
        for scene in ours_root.available_scene_ids():
            for thresh in thresholds:
                res = ours_for_scene(ours_root, scene, ours_root.ann_ids(scene), thresh, camera)
                for ann, d in res.items():
                    for what, arr in d.items():
                        arrays[_key(camera, scene, ann, thresh, what)] = arr
    np.savez(path, **arrays)
    print(f"saved our arrays for {cameras} (numpy {np.__version__}) to {path}")


def run(root: str, cameras, thresholds, gapi: dict, timing: bool, ours_npz: str | None = None) -> list[dict]:
    from fsg_jax.data.graspnet import GraspNetRoot

    GraspNet = gapi["GraspNet"]
    loaded = None if ours_npz is None else np.load(ours_npz)
    records = []
    for camera in cameras:
        ours_root = GraspNetRoot(root, camera, label_cache_size=8)
        scenes = ours_root.available_scene_ids()
        gn = GraspNet(root, camera, split="custom", sceneIds=scenes)
        grasp_labels = gn.loadGraspLabels(gn.objIds)
        collision_labels = gn.loadCollisionLabels(scenes)
        for scene in scenes:
            anns = ours_root.ann_ids(scene)
            for thresh in thresholds:
                our_times: dict = {}
                if loaded is None:
                    ours = ours_for_scene(ours_root, scene, anns, thresh, camera, our_times)
                else:
                    ours = {ann: {w: loaded[_key(camera, scene, ann, thresh, w)] for w in ("6d", "rects", "scene_rects", "index")}
                            for ann in anns}
                for ann in anns:
                    t0 = time.perf_counter()
                    gg = gn.loadGrasp(scene, ann, "6d", camera, grasp_labels, collision_labels, fric_coef_thresh=thresh)
                    t1 = time.perf_counter()
                    rg = gg.to_rect_grasp_group(camera)
                    t2 = time.perf_counter()

                    theirs6 = gg.grasp_group_array
                    index = mask_index(gn, scene, ann, camera, grasp_labels, collision_labels, thresh)
                    assert index.shape[0] == theirs6.shape[0], (index.shape, theirs6.shape)
                    theirs_rect_raw = np.zeros((0, 7), np.float32) if rg is None else rg.rect_grasp_group_array
                    cone = gg.rotation_matrices[:, 2, 0] > 0.99  # to_rect_grasp_group's own mask
                    rect_index = index[cone]
                    assert rect_index.shape[0] == theirs_rect_raw.shape[0]
                    keep = dedupe_depth_copies(theirs_rect_raw, rect_index)
                    theirs_rect = theirs_rect_raw[keep]

                    o = ours[ann]
                    rec = {"camera": camera, "scene": scene, "ann": ann, "fric_coef_thresh": thresh,
                           "grasps_6d": compare(o["6d"], theirs6),
                           "rects": compare(o["rects"], theirs_rect),
                           "rects_scene_route": compare(o["scene_rects"], theirs_rect),
                           "rect_rows_theirs_with_depth_copies": int(theirs_rect_raw.shape[0]),
                           "theirs_dtypes": {"grasp_group_array": str(theirs6.dtype), "rect_grasp_group_array": str(theirs_rect_raw.dtype)},
                           "rect_label_index_match": bool(o["index"].shape == rect_index[keep].shape
                                                          and np.array_equal(o["index"], rect_index[keep]))}
                    if timing:
                        rec["seconds"] = {"theirs_loadGrasp": t1 - t0, "theirs_to_rect": t2 - t1, **our_times.get(ann, {})}
                    records.append(rec)
    return records


def _fmt(c: dict) -> str:
    tag = "yes" if c["identical"] else "NO"
    if c["identical"] and not c["bitwise"]:
        tag = "yes (not bitwise: signed zeros)"
    d = "-" if c["max_abs_diff"] is None else f"{c['max_abs_diff']:.3g}"
    return f"{c['rows_ours']:>8}/{c['rows_theirs']:<8} {tag:<4} {d:>8}"


def print_table(records: list[dict]) -> None:
    head = f"{'camera':<9} {'scene':>5} {'ann':>3} {'mu<=':>4} | {'6d ours/theirs':<17} {'same':<4} {'maxdiff':>8} | " \
           f"{'rects ours/theirs':<17} {'same':<4} {'maxdiff':>8} | scene_rects | idx"
    print(head)
    print("-" * len(head))
    for r in records:
        s = r["rects_scene_route"]
        print(f"{r['camera']:<9} {r['scene']:>5} {r['ann']:>3} {r['fric_coef_thresh']:>4} | {_fmt(r['grasps_6d'])} | {_fmt(r['rects'])} | "
              f"{'yes' if s['identical'] else 'NO':<11} | {'yes' if r['rect_label_index_match'] else 'NO'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", help="GraspNet-format root (default: write a fixture to a temp dir)")
    ap.add_argument("--variant", choices=("fixture", "hard"), default="fixture", help="which fixture to write when --root is not given")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--num-points", type=int, default=None, help="label points per object (fixture: 6, hard: 40)")
    ap.add_argument("--num-frames", type=int, default=6, help="frames per scene (hard variant)")
    ap.add_argument("--camera-poses-dtype", choices=("float32", "float64"), default="float64", help="hard variant")
    ap.add_argument("--cameras", nargs="+", default=None, help="default: kinect (fixture) / kinect realsense (hard)")
    ap.add_argument("--thresholds", nargs="+", type=float, default=list(THRESHOLDS))
    ap.add_argument("--open3d", choices=("auto", "stub", "real"), default="auto")
    ap.add_argument("--time", action="store_true", help="record per-frame timings of both routes")
    ap.add_argument("--out", help="write the records as JSON here")
    ap.add_argument("--write-root", help="write the --variant fixture to this folder and keep it (instead of a temp dir)")
    ap.add_argument("--save-ours", help="only compute our arrays (any numpy; graspnetAPI not needed) and save them to this .npz")
    ap.add_argument("--ours-npz", help="compare graspnetAPI with our arrays saved by --save-ours (e.g. under numpy 2)")
    args = ap.parse_args(argv)

    tmp = None
    root = args.root
    if root is None:
        root = args.write_root or tempfile.mkdtemp(prefix="gapi-check-")
        tmp = None if args.write_root else root
        if args.variant == "fixture":
            from fsg_jax.data.fixture import write_fixture

            write_fixture(root, seed=args.seed, num_points=args.num_points or 6)
        else:
            write_hard_fixture(root, args.seed, args.num_points or 40, args.num_frames, args.camera_poses_dtype,
                               args.cameras or ("kinect", "realsense"))
    cameras = args.cameras or cameras_in(root)
    try:
        if args.save_ours:
            save_ours(root, cameras, args.thresholds, args.save_ours)
            return 0
        gapi = import_graspnetapi(args.open3d)
        records = run(root, cameras, args.thresholds, gapi, args.time, args.ours_npz)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)

    print_table(records)
    keys = ("grasps_6d", "rects", "rects_scene_route")
    ok = all(r[k]["identical"] for r in records for k in keys) and all(r["rect_label_index_match"] for r in records)
    summary = {
        "all_identical": ok,
        "frames": len(records),
        "rows_compared": {k: sum(r[k]["rows_theirs"] for r in records) for k in keys},
        "max_abs_diff": {k: max((r[k]["max_abs_diff"] or 0.0) for r in records) for k in keys},
        "numpy": np.__version__,
        "ours_numpy": str(np.load(args.ours_npz)["numpy_version"]) if args.ours_npz else np.__version__,
        "graspnetAPI": {"version": gapi["version"], "path": gapi["path"], "stubs": gapi["stubs"]},
        "args": {k: v for k, v in vars(args).items()},
        "root": args.root or args.write_root or f"<temp {args.variant} fixture>",
    }
    if args.time and args.ours_npz is None:
        secs = {k: float(np.mean([r["seconds"][k] for r in records])) for k in records[0]["seconds"]}
        summary["mean_seconds_per_frame"] = secs
    print(json.dumps(summary, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"summary": summary, "records": records}, f, indent=1)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
