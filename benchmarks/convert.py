"""Conversion benchmark: our vectorised route vs a straightforward graspnetAPI-style baseline, one frame.

    python benchmarks/convert.py [--points 3000] [--objects 10] [--out benchmarks/results/convert.json]

Both routes get the same GraspNet-format frame (written to a temp dir with `fsg_jax.data.fixture`'s label
generator at realistic sizes: P points x 300 views x 12 angles x 4 depths per object) and must produce
identical rects and maps; the script checks that before it reports anything.

baseline = what graspnetAPI does: load every object's labels, enumerate every valid 6-DoF grasp of the
           frame (`loadGrasp('6d')`), filter by the approach cone, project (`to_rect_grasp_group`), then
           fill each rect's polygon one at a time (the per-rect drawing of upstream's heatmap generator).
ours     = `grasps.object_rects` per object (cone filter on the 300 views first, then expansion), then
           `heatmaps.grasp_maps` (all patches rasterised at once).
Timings are per frame; "compute" excludes reading the label files (which `scene_rects` amortises over a
scene's frames). Peak memory is measured with tracemalloc (numpy reports its buffers to it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import tracemalloc

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fsg_jax.data import grasps, heatmaps  # noqa: E402
from fsg_jax.data.fixture import random_labels, rotation_x, rotation_z, write_annotation_xml  # noqa: E402
from fsg_jax.data.graspnet import GraspNetRoot  # noqa: E402
from fsg_jax.data.rects import polygon_pixels  # noqa: E402

SHAPE = (720, 1280)


def write_frame(root: str, num_objects: int, num_points: int, seed: int = 0, invalid_frac: float = 0.8) -> None:
    rng = np.random.default_rng(seed)
    cdir = os.path.join(root, "scenes", "scene_0000", "kinect")
    os.makedirs(os.path.join(cdir, "annotations"), exist_ok=True)
    os.makedirs(os.path.join(root, "grasp_label"), exist_ok=True)
    os.makedirs(os.path.join(root, "collision_label", "scene_0000"), exist_ok=True)
    ids = list(range(num_objects))
    coll, objs = [], []
    for k in ids:
        lab = random_labels(rng, num_points, 0.04, invalid_frac)
        coll.append(lab.pop("collision"))
        np.savez(os.path.join(root, "grasp_label", f"{k:03d}_labels.npz"), **lab)
        pose = np.eye(4)
        pose[:3, :3] = rotation_z(rng.uniform(0, 360)) @ rotation_x(rng.choice([0.0, 180.0]) + rng.uniform(-20, 20))
        pose[:3, 3] = [rng.uniform(-0.2, 0.2), rng.uniform(-0.12, 0.12), rng.uniform(0.45, 0.6)]
        objs.append((k, pose))
    np.savez(os.path.join(root, "collision_label", "scene_0000", "collision_labels.npz"), *coll)
    with open(os.path.join(root, "scenes", "scene_0000", "object_id_list.txt"), "w") as f:
        f.write("".join(f"{k}\n" for k in ids))
    np.save(os.path.join(cdir, "camera_poses.npy"), np.eye(4)[None])
    np.save(os.path.join(cdir, "camK.npy"), grasps.GRASPNET_API_INTRINSICS["kinect"])
    write_annotation_xml(os.path.join(cdir, "annotations", "0000.xml"), objs)


def baseline(gn: GraspNetRoot, widths_by_key: bool = True):
    """graspnetAPI's route: all rows, then filter/project, then one polygon fill per rect."""
    g6 = grasps.load_grasps_6d(gn, 0, 0, fric_coef_thresh=1.0)
    rects = grasps.rects_from_grasps_6d(g6, grasps.GRASPNET_API_INTRINSICS["kinect"], cos_min=grasps.GRASPNET_API_COS_MIN)
    kept = g6[g6[:, 4:13].reshape(-1, 3, 3)[:, 2, 0].astype(np.float64) > grasps.GRASPNET_API_COS_MIN]
    widths = kept[:, 1]
    order = heatmaps.draw_order(rects)
    owner = np.zeros(SHAPE, np.uint8)
    angle = np.zeros(SHAPE, np.uint8)
    width = np.zeros(SHAPE, np.uint8)
    corners = heatmaps.compact_patch_corners(rects)
    from fsg_jax.data.rects import rect_angle

    abins, wbins = heatmaps.angle_to_bin(rect_angle(rects)), heatmaps.width_to_bin(widths)
    for i in order:  # one polygon at a time, later overwrites earlier
        rr, cc = polygon_pixels(corners[i, :, 1], corners[i, :, 0], SHAPE)
        owner[rr, cc] = rects[i, 6] + 1
        angle[rr, cc] = abins[i]
        width[rr, cc] = wbins[i]
    return rects, {"owner": owner, "angle": angle, "width": width}


def ours(gn: GraspNetRoot):
    fr = grasps.load_frame_rects(gn, 0, 0, approach_cos_min=grasps.GRASPNET_API_COS_MIN)
    return fr.rects, heatmaps.grasp_maps(fr.rects, fr.widths_m, SHAPE)


def measure(fn, gn, preload: bool):
    if preload:
        for k in gn.object_ids(0):
            gn.grasp_labels(k)
    tracemalloc.start()
    t = time.perf_counter()
    result = fn(gn)
    seconds = time.perf_counter() - t
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return result, seconds, peak


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=3000, help="label points per object (GraspNet: ~3,000)")
    ap.add_argument("--objects", type=int, default=10)
    ap.add_argument("--invalid-frac", type=float, default=0.8, help="fraction of label entries with mu = -1")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "convert.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as root:
        print(f"writing a frame: {args.objects} objects x {args.points} points x 300 x 12 x 4 ...", flush=True)
        write_frame(root, args.objects, args.points, invalid_frac=args.invalid_frac)
        rows = []
        results = {}
        for name, fn in (("ours", ours), ("baseline", baseline)):
            for preload in (False, True):
                gn = GraspNetRoot(root, label_cache_size=args.objects if (preload or name == "baseline") else 1)
                res, sec, peak = measure(fn, gn, preload)
                results[(name, preload)] = res
                rows.append({"route": name, "labels": "in memory" if preload else "read from disk", "seconds": sec, "peak_mib": peak / 2**20})
                print(f"  {name:8s} {'compute' if preload else 'with I/O'}: {sec:8.2f} s, peak {peak / 2**20:8.1f} MiB", flush=True)
                del gn
        r_ours, m_ours = results[("ours", True)]
        r_base, m_base = results[("baseline", True)]
        uniq_base = np.unique(r_base, axis=0)
        identical_rects = np.array_equal(np.unique(r_ours, axis=0), uniq_base)
        identical_maps = all(np.array_equal(m_ours[k], m_base[k]) for k in ("owner", "angle", "width"))
        label_mib = (args.points * 300 * 12 * 4 * (3 * 4 + 4)) / 2**20
    by = {(r["route"], r["labels"]): r for r in rows}
    speed_io = by[("baseline", "read from disk")]["seconds"] / by[("ours", "read from disk")]["seconds"]
    speed_c = by[("baseline", "in memory")]["seconds"] / by[("ours", "in memory")]["seconds"]
    print()
    print("| route | labels | s / frame | peak MiB |")
    print("|---|---|---:|---:|")
    for r in rows:
        print(f"| {r['route']} | {r['labels']} | {r['seconds']:.3f} | {r['peak_mib']:.0f} |")
    print(f"\nspeed-up: {speed_io:.1f}x with label I/O, {speed_c:.1f}x compute only; "
          f"one object's labels = {label_mib:.0f} MiB; rects identical: {identical_rects} "
          f"({len(r_ours)} ours vs {len(r_base)} baseline rows incl. depth copies), maps identical: {identical_maps}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"points": args.points, "objects": args.objects, "invalid_frac": args.invalid_frac, "rows": rows, "speedup_with_io": speed_io,
                   "speedup_compute": speed_c, "one_object_labels_mib": label_mib, "identical_rects": bool(identical_rects),
                   "identical_maps": bool(identical_maps), "rects_ours": int(len(r_ours)), "rects_baseline": int(len(r_base))}, f, indent=1)
    print(f"wrote {args.out}")
    return 0 if identical_rects and identical_maps else 1


if __name__ == "__main__":
    sys.exit(main())
