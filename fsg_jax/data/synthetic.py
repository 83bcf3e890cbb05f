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

Object library and class split: ``fsg_jax.data.synth_library``. Cameras, physics and rendering:
``fsg_jax.data.synth_render``. File writers: ``fsg_jax.data.synth_writers``. This module is the driver:
which classes each scene holds, the per-class and per-scene workers, `generate` and the CLI.

Scene content. Train (0-99) and test_seen (100-129) scenes use seen classes only; test_similar (130-159)
scenes use the similar classes and test_novel (160-189) scenes the novel ones. Train and test_seen scenes
visit the few-shot fold classes first (interleaved over the folds), then the other seen classes, so a small
dataset still covers every fold.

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

Output. Everything is written into a hidden temporary folder (``.NAME.partial-*`` beside a new ``--out``,
``--out/.synthetic.partial-*`` inside an existing one) and moved into place when complete, so a failure
leaves ``--out`` as it was and a rerun needs no ``--force``. Into an existing ``--out`` (empty, or with
``--force``) each finished model, label file and scene replaces its namesake there (others stay).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
from dataclasses import asdict, dataclass

import cv2
import numpy as np
from tqdm import tqdm

from fsg_jax.data import antipodal
from fsg_jax.data.fixture import write_annotation_xml
from fsg_jax.data.graspnet import KINECT_SIZE, SPLIT_ORDER, SPLITS, kinect_camk
from fsg_jax.data.output_files import (check_replaceable, make_dirs, remove_created, remove_path, remove_stale_siblings,
                                       replace_path, savez_deterministic, temporary_sibling)
from fsg_jax.data.synth_library import FEW_SHOT_FOLDS, ClassSpec, build_class_specs, class_groups, class_polytope
from fsg_jax.data.synth_render import kinect_noise, look_at_cameras, render, settle_objects, table_colour
from fsg_jax.data.synth_writers import write_meta_mat, write_model, write_png

CAMERA = "kinect"
SPLIT_FRACTIONS = (0.5, 0.1, 0.2, 0.2)
SURFACE_SAMPLES = 600  # dense model points written to nontextured.ply and used by the tests
FORMAT_VERSION = 1
OUTPUT_DIRS = ("models", "grasp_label", "scenes", "collision_label")


# ---------------------------------------------------------------------------------------------------------
# which classes each scene holds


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



# ---------------------------------------------------------------------------------------------------------
# workers


@dataclass(frozen=True)
class Settings:
    out: str  # the folder being written (the temporary sibling of --out while `generate` runs)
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
        return kinect_camk((self.width, self.height))


def generate_class(spec: ClassSpec, s: Settings) -> int:
    """Write models/%03d and grasp_label/%03d_labels.npz of one class."""
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 3, spec.obj_id]))
    poly = class_polytope(spec)
    surface, _ = poly.sample_surface(SURFACE_SAMPLES, rng)
    write_model(os.path.join(s.out, "models", f"{spec.obj_id:03d}"), spec, poly, surface)
    labels = antipodal.object_labels(poly, s.points, rng)
    savez_deterministic(os.path.join(s.out, "grasp_label", f"{spec.obj_id:03d}_labels.npz"), {
        "points": labels.points, "offsets": labels.offsets, "scores": labels.scores, "collision": labels.collision,
    })
    return spec.obj_id


def load_object_labels(out: str, obj_id: int) -> antipodal.ObjectLabels:
    with np.load(os.path.join(out, "grasp_label", f"{obj_id:03d}_labels.npz"), allow_pickle=False) as z:
        return antipodal.ObjectLabels(z["points"], z["offsets"], z["scores"], z["collision"])


def generate_scene(scene_id: int, object_ids: list[int], specs: list[ClassSpec], s: Settings) -> int:
    """Simulate, render and label one scene (scenes/scene_%04d and collision_label/scene_%04d)."""
    import pybullet as pb

    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 4, scene_id]))
    polys = [class_polytope(specs[c]) for c in object_ids]
    textures = [os.path.join(s.out, "models", f"{c:03d}", "texture_map.png") for c in object_ids]
    name = f"scene_{scene_id:04d}"
    scene_dir = os.path.join(s.out, "scenes", name)
    coll_dir = os.path.join(s.out, "collision_label", name)
    cam_dir = os.path.join(scene_dir, CAMERA)
    for sub in ("rgb", "depth", "label", "meta", "annotations"):
        os.makedirs(os.path.join(cam_dir, sub))
    os.makedirs(coll_dir)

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
            rgb, depth, seg = render(pb, client, cams[k], s.camk, (s.width, s.height), table_rgb)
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
    np.save(os.path.join(scene_dir, "rs_wrt_kn.npy"), np.tile(np.eye(4), (s.frames, 1, 1)))
    with open(os.path.join(scene_dir, "object_id_list.txt"), "w") as f:
        f.write("".join(f"{c}\n" for c in object_ids))

    collisions = {}
    for i, c in enumerate(object_ids):
        others = [(polys[j], obj_poses[j]) for j in range(len(object_ids)) if j != i]
        collisions[f"arr_{i}"] = antipodal.scene_collisions(load_object_labels(s.out, c), obj_poses[i], others)
    savez_deterministic(os.path.join(coll_dir, "collision_labels.npz"), collisions)
    return scene_id


def _run_task(task):
    kind, payload, specs, settings = task
    if kind == "class":
        return kind, generate_class(specs[payload], settings)
    return kind, generate_scene(payload[0], payload[1], specs, settings)


# ---------------------------------------------------------------------------------------------------------
# driver and CLI


def write_dataset(s: Settings, specs: list[ClassSpec], scene_objects: dict[int, list[int]], workers: int,
                  progress: bool) -> None:
    """Every model, grasp label and scene of the dataset, into `s.out`."""
    for sub in OUTPUT_DIRS:
        os.makedirs(os.path.join(s.out, sub), exist_ok=True)
    bar = tqdm(total=len(specs) + len(scene_objects), desc="synth", unit="item", disable=not progress)
    phases = [[("class", c, specs, s) for c in range(len(specs))],
              [("scene", (sid, ids), specs, s) for sid, ids in scene_objects.items()]]
    try:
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
    finally:
        bar.close()


def staging_dir(out: str) -> str:
    """Where the dataset is written before it is published: a temporary sibling of a new `out`, a temporary
    folder inside an existing one (so that its parent need not be writable). What a killed run left there
    is removed first."""
    final = out if not os.path.exists(out) else os.path.join(out, "synthetic")
    remove_stale_siblings(final)
    return temporary_sibling(final, is_dir=True)


def publish(stage: str, out: str) -> None:
    """Move the finished dataset `stage` to `out`: a rename when `out` does not exist, else each model, label
    file and scene replaces its namesake in `out` (others stay, with --force)."""
    if not os.path.exists(out):
        os.rename(stage, out)
        return
    for sub in OUTPUT_DIRS:
        os.makedirs(os.path.join(out, sub), exist_ok=True)
        for name in sorted(os.listdir(os.path.join(stage, sub))):
            replace_path(os.path.join(stage, sub, name), os.path.join(out, sub, name))
    replace_path(os.path.join(stage, "synthetic.json"), os.path.join(out, "synthetic.json"))
    remove_path(stage)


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
    """Write a synthetic GraspNet root at `out`; returns the synthetic.json contents. Nothing appears at
    `out` unless the whole dataset was written (see the module docstring)."""
    validate(scene_ids, frames, objects, num_classes, points, workers, resolution)
    check_replaceable(out, "--out", ("synthetic.json",), force)  # only an earlier synth output, with --force
    specs = build_class_specs(num_classes, seed)
    groups = class_groups(num_classes)
    scene_objects = {sid: scene_object_ids(sid, objects, groups, seed) for sid in scene_ids}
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
    created = make_dirs(os.path.dirname(os.path.abspath(out)))
    stage = staging_dir(out)
    try:
        settings = Settings(stage, num_classes, frames, objects, points, seed, depth_noise, *resolution)
        write_dataset(settings, specs, scene_objects, workers, progress)
        with open(os.path.join(stage, "synthetic.json"), "w") as f:
            json.dump(info, f, indent=1, sort_keys=True)
        publish(stage, out)
    except BaseException:
        remove_path(stage)
        remove_created(created)
        raise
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
