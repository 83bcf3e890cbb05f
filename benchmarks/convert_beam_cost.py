"""Cost model of dataset-scale conversion (`fsg-jax convert`, locally or with `--beam`): seconds per frame on
one core at a realistic label size, and the projected wall time of all of GraspNet on 1, 16 and 256 workers.

    python benchmarks/convert_beam_cost.py [--points 3000] [--objects 10] [--frames 2 6] [--max-rects-per-object 300]
                                           [--out benchmarks/results/convert_cost.json]

A GraspNet-format root is written to a temp dir: two scenes with the same `--objects` objects (each object's
labels: `--points` x 300 views x 12 angles x 4 depths, the label generator of `fsg_jax.data.fixture`; one
label file hard-linked for every object id, posed differently in the scene), one with `--frames[0]` and
one with `--frames[1]` camera views, 1280x720 images with sensor-like noise (flat images would PNG-encode
unrealistically fast). Phase 1 of the converter (`convert.convert_scene`, what a Beam worker runs per
scene) is timed on each scene in this process pinned to one core with one thread, as CPU time (user +
system: the machine may be shared) and wall time. T(frames) = A + B * frames then gives the per-scene
fixed cost A (loading every object's labels and the collision labels, once per scene) and the per-frame
cost B (rects, maps, PNG encoding, the shard write). Phase 2 (the tfds build that copies the shards into
array_record, on the driver) is timed per frame on the same shards.

Projection: GraspNet has 190 scenes x 256 views x 2 cameras = 97,280 frames. One conversion per camera,
each a job per scene: 380 scene jobs of A + 256 B each (labels read once per scene and camera), spread over
W workers in ceil(380 / W) rounds (a scene is the unit of work, so 256 workers still take 2 rounds); then
phase 2 for all frames on one machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

os.environ.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fsg_jax.data import convert as convert_mod  # noqa: E402
from fsg_jax.data.dataset import write_dataset  # noqa: E402
from fsg_jax.data.fixture import random_labels, rotation_x, rotation_z, write_frame  # noqa: E402
from fsg_jax.data.graspnet import IMAGE_SHAPE, KINECT_K  # noqa: E402
from fsg_jax.data.shards import scene_source, shard_path  # noqa: E402

SCENES, VIEWS, CAMERAS = 190, 256, 2
WORKERS = (1, 16, 256)


def write_root(root: str, num_objects: int, num_points: int, frames: tuple[int, ...], seed: int = 0,
               invalid_frac: float = 0.8) -> None:
    """Scenes 0, 1, ... with `frames[i]` views each of the same objects (see the module docstring)."""
    rng = np.random.default_rng(seed)
    h, w = IMAGE_SHAPE
    ids = list(range(num_objects))
    os.makedirs(os.path.join(root, "grasp_label"))
    lab = random_labels(rng, num_points, 0.02, invalid_frac)
    collision = lab.pop("collision")
    first = os.path.join(root, "grasp_label", "000_labels.npz")
    np.savez(first, **lab)
    del lab
    for k in ids[1:]:
        os.link(first, os.path.join(root, "grasp_label", f"{k:03d}_labels.npz"))
    cols = int(math.ceil(math.sqrt(num_objects)))
    poses0 = []
    for k in ids:  # a grid of objects 0.5 m in front of the first camera, turned about the optical axis
        t = np.eye(4)
        t[:3, :3] = rotation_z(rng.uniform(0, 360)) @ rotation_x(180.0 * (k % 2))
        t[:3, 3] = [-0.18 + 0.36 * (k % cols) / max(cols - 1, 1), -0.1 + 0.2 * (k // cols) / max(cols - 1, 1), 0.5]
        poses0.append(t)
    coll_first = None
    for scene, num_frames in enumerate(frames):
        sdir = os.path.join(root, "scenes", f"scene_{scene:04d}")
        cdir = os.path.join(sdir, "kinect")
        for sub in ("rgb", "depth", "label", "meta", "annotations"):
            os.makedirs(os.path.join(cdir, sub))
        with open(os.path.join(sdir, "object_id_list.txt"), "w") as f:
            f.write("".join(f"{o}\n" for o in ids))
        cdir_coll = os.path.join(root, "collision_label", f"scene_{scene:04d}")
        os.makedirs(cdir_coll)
        if coll_first is None:
            coll_first = os.path.join(cdir_coll, "collision_labels.npz")
            np.savez(coll_first, *([collision] * num_objects))
        else:
            os.link(coll_first, os.path.join(cdir_coll, "collision_labels.npz"))
        cam_poses = np.stack([np.eye(4)] * num_frames)
        for a in range(num_frames):  # views on a small arc, like GraspNet's 256 views
            cam_poses[a, :3, :3] = rotation_x(12.0 * a / max(num_frames - 1, 1)) @ rotation_z(4.0 * a)
            cam_poses[a, :3, 3] = [0.01 * a, -0.01 * a, 0.0]
        np.save(os.path.join(cdir, "camK.npy"), KINECT_K)
        np.save(os.path.join(cdir, "camera_poses.npy"), cam_poses)
        table = np.eye(4)
        table[:3, :3] = rotation_x(180.0)
        table[2, 3] = 0.52
        np.save(os.path.join(cdir, "cam0_wrt_table.npy"), table)
        np.save(os.path.join(sdir, "rs_wrt_kn.npy"), np.tile(np.eye(4), (num_frames, 1, 1)))
        for ann in range(num_frames):
            inv = np.linalg.inv(cam_poses[ann])
            objs = [(oid, inv @ p) for oid, p in zip(ids, poses0)]
            write_frame(cdir, ann, objs, KINECT_K, (h, w), rng, noisy=True)


def timed(fn, *args):
    cpu, wall = time.process_time(), time.perf_counter()
    result = fn(*args)
    return result, time.process_time() - cpu, time.perf_counter() - wall


def projection(a_s: float, b_s: float, phase2_s: float) -> list[dict]:
    jobs = SCENES * CAMERAS
    scene_s = a_s + VIEWS * b_s
    rows = []
    for w in WORKERS:
        rounds = math.ceil(jobs / w)
        p1 = rounds * scene_s
        p2 = SCENES * VIEWS * CAMERAS * phase2_s
        rows.append({"workers": w, "rounds": rounds, "phase1_h": p1 / 3600, "phase2_h": p2 / 3600, "total_h": (p1 + p2) / 3600})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=3000, help="label points per object (GraspNet: ~3,000)")
    ap.add_argument("--objects", type=int, default=10, help="objects per scene (GraspNet: about 10)")
    ap.add_argument("--frames", type=int, nargs=2, default=(2, 6), help="views of the two timed scenes")
    ap.add_argument("--repeats", type=int, default=2, help="timings per scene (the minimum is kept)")
    ap.add_argument("--max-rects-per-object", type=int, default=300,
                    help="as `fsg-jax convert`'s option (its default: upstream's 300; 0 keeps every rect)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "convert_cost.json"))
    args = ap.parse_args()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cv2.setNumThreads(1)
    label_mib = args.points * 300 * 12 * 4 * (3 * 4 + 4) / 2**20
    with tempfile.TemporaryDirectory() as tmp:
        root, out = os.path.join(tmp, "root"), os.path.join(tmp, "out")
        print(f"writing {len(args.frames)} scenes of {args.objects} objects x {label_mib:.0f} MiB of labels, "
              f"{args.frames} views ...", flush=True)
        write_root(root, args.objects, args.points, tuple(args.frames))
        os.makedirs(os.path.join(out, "_scenes"))
        params = convert_mod.ConvertParams(max_rects_per_object=args.max_rects_per_object or None)
        rows = []
        for scene, frames in enumerate(args.frames):
            source = {**scene_source(root, scene, list(range(args.objects))), **params.subsample_record()}
            best = None
            for _ in range(args.repeats):
                _, cpu, wall = timed(convert_mod.convert_scene, root, out, scene, params, source)
                best = (cpu, wall) if best is None or cpu < best[0] else best
                print(f"  scene {scene} ({frames} views): {cpu:7.2f} s CPU, {wall:7.2f} s wall", flush=True)
            with np.load(shard_path(out, scene)) as z:
                rects = [z[f"{a:04d}.rects"].shape[0] for a in z["ann_ids"].tolist()]
            rows.append({"scene": scene, "frames": frames, "cpu_s": best[0], "wall_s": best[1],
                         "shard_mib": os.path.getsize(shard_path(out, scene)) / 2**20, "rects_per_frame": rects})
        (f0, c0, w0), (f1, c1, w1) = [(r["frames"], r["cpu_s"], r["wall_s"]) for r in rows]
        b_cpu, b_wall = (c1 - c0) / (f1 - f0), (w1 - w0) / (f1 - f0)
        a_cpu, a_wall = c0 - f0 * b_cpu, w0 - f0 * b_wall
        split = {"train": [shard_path(out, s) for s in range(len(args.frames))]}
        os.makedirs(os.path.join(tmp, "ds"))
        import tensorflow_datasets  # noqa: F401  (its import is not part of the per-frame cost)

        _, p2_cpu, p2_wall = timed(write_dataset, os.path.join(tmp, "ds"), split, {"frames": {}})
        p2_cpu, p2_wall = p2_cpu / sum(args.frames), p2_wall / sum(args.frames)
    frame_cpu = a_cpu / VIEWS + b_cpu
    proj = projection(a_cpu, b_cpu, p2_cpu)
    print(f"\none core, {args.objects} objects x {label_mib:.0f} MiB of labels per scene (CPU time; wall in brackets):")
    print(f"  per scene (labels loaded once): A = {a_cpu:.2f} s ({a_wall:.2f})")
    print(f"  per frame (rects, maps, PNGs, shard): B = {b_cpu:.3f} s ({b_wall:.3f})")
    print(f"  per frame of a {VIEWS}-view scene, A amortised: {frame_cpu:.3f} s")
    print(f"  rects per frame: {[r['rects_per_frame'] for r in rows]}, shard MiB per frame: "
          f"{sum(r['shard_mib'] for r in rows) / sum(args.frames):.1f}")
    print(f"  phase 2 (array_record build on the driver): {p2_cpu:.4f} s / frame ({p2_wall:.4f})")
    print(f"\nGraspNet, {SCENES} scenes x {VIEWS} views x {CAMERAS} cameras = {SCENES * VIEWS * CAMERAS} frames, "
          f"{SCENES * CAMERAS} scene jobs of {(a_cpu + VIEWS * b_cpu) / 60:.1f} min:")
    print("| workers | rounds | phase 1 (h) | phase 2 (h) | total (h) |")
    print("|---:|---:|---:|---:|---:|")
    for r in proj:
        print(f"| {r['workers']} | {r['rounds']} | {r['phase1_h']:.2f} | {r['phase2_h']:.2f} | {r['total_h']:.2f} |")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"points": args.points, "objects": args.objects, "max_rects_per_object": args.max_rects_per_object, "one_object_labels_mib": label_mib,
                   "scenes_timed": rows, "per_scene_cpu_s": a_cpu, "per_scene_wall_s": a_wall,
                   "per_frame_cpu_s": b_cpu, "per_frame_wall_s": b_wall, "per_frame_amortised_cpu_s": frame_cpu,
                   "phase2_per_frame_cpu_s": p2_cpu, "phase2_per_frame_wall_s": p2_wall,
                   "dataset": {"scenes": SCENES, "views": VIEWS, "cameras": CAMERAS}, "projection": proj}, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
