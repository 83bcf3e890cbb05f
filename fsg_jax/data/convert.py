"""`fsg-jax convert`: a GraspNet-format root -> the offline array_record dataset.

Two phases, so that a kill at any point loses at most one scene and never leaves a corrupt split:

1. **Per scene** (parallel over scenes with ``--workers``): every frame's images are checked, its rects
   computed (`grasps.scene_rects`, object-major so memory is one object's labels) and drawn
   (`heatmaps.grasp_maps`), and the scene is written to ``<out>/_scenes/scene_%04d.npz`` through a
   temporary file and an atomic rename. Scenes whose shard exists are skipped: re-running the same command
   resumes. The conversion parameters are pinned in ``<out>/_scenes/params.json``; resuming with other
   parameters is refused.
2. **Splits**: the tfds builder (`fsg_jax.data.dataset`) copies the shards into array_record files. tfds
   writes into an ``incomplete.*`` folder and renames it when every split is done.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import sys
import tempfile
from dataclasses import asdict, dataclass
from typing import Iterator, Sequence

import numpy as np

SHARD_DIR = "_scenes"
MIN_CLASS_PIXELS = 2048


@dataclass(frozen=True)
class ConvertParams:
    camera: str = "kinect"
    fric_coef_thresh: float = 1.0
    max_approach_angle: float = 0.1
    approach_cos_min: float | None = None
    min_class_pixels: int = MIN_CLASS_PIXELS


def _shard_path(out: str, scene_id: int) -> str:
    return os.path.join(out, SHARD_DIR, f"scene_{scene_id:04d}.npz")


def _bytes_array(data: bytes) -> np.ndarray:
    return np.frombuffer(data, np.uint8)


def convert_frame(gn, scene_id: int, ann_id: int, frame_rects, object_ids: Sequence[int], camk: np.ndarray, image_shape) -> dict:
    """Arrays of one frame (PNG fields as bytes), after checking its images against each other."""
    from fsg_jax.data.dataset import encode_png
    from fsg_jax.data.graspnet import GraspNetFormatError
    from fsg_jax.data.heatmaps import grasp_maps

    rgb = gn.rgb(scene_id, ann_id, shape=image_shape)
    depth = gn.depth(scene_id, ann_id, shape=image_shape)
    label = gn.label(scene_id, ann_id, shape=image_shape)
    present = np.unique(label)
    present = present[present > 0].astype(np.int64) - 1
    unknown = sorted(set(present.tolist()) - set(object_ids))
    if unknown:
        raise GraspNetFormatError(
            f"{gn.frame_path(scene_id, 'label', ann_id)} (label image) has object ids {unknown} (pixel value - 1) "
            f"that are not in the scene's object_id_list.txt {list(object_ids)}"
        )
    maps = grasp_maps(frame_rects.rects, frame_rects.widths_m, image_shape)
    ids = np.asarray(sorted(object_ids), np.int32)
    counts = np.bincount(label.reshape(-1), minlength=256)[ids + 1].astype(np.int32)
    out = {name: _bytes_array(encode_png(img, name)) for name, img in
           (("rgb", rgb), ("depth", depth), ("label", label), ("owner", maps["owner"]), ("angle", maps["angle"]), ("width", maps["width"]))}
    out.update(rects=frame_rects.rects, rect_widths_m=frame_rects.widths_m, object_ids=ids, object_pixels=counts)
    return out


def convert_scene(root: str, out: str, scene_id: int, params: ConvertParams) -> str:
    """Write one scene's shard (atomically) and return its path."""
    from fsg_jax.data.grasps import scene_rects
    from fsg_jax.data.graspnet import GraspNetRoot

    gn = GraspNetRoot(root, params.camera, label_cache_size=1)
    camk = np.asarray(gn.camK(scene_id), np.float64)
    ann_ids = gn.ann_ids(scene_id)
    object_ids = gn.object_ids(scene_id)
    image_shape = gn.rgb(scene_id, ann_ids[0]).shape[:2]
    arrays: dict[str, np.ndarray] = {"ann_ids": np.asarray(ann_ids, np.int32), "camK": camk}
    rects = scene_rects(gn, scene_id, ann_ids, params.fric_coef_thresh, params.max_approach_angle, params.approach_cos_min, intrinsics="camK")
    for ann, fr in rects:
        for key, value in convert_frame(gn, scene_id, ann, fr, object_ids, camk, image_shape).items():
            arrays[f"{ann:04d}.{key}"] = value
    path = _shard_path(out, scene_id)
    fd, tmp = tempfile.mkstemp(prefix=f".scene_{scene_id:04d}.", suffix=".npz.tmp", dir=os.path.dirname(path))
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def iter_shard_examples(path: str) -> Iterator[tuple[str, dict]]:
    """(key, example) of every frame of a scene shard, in frame order."""
    from fsg_jax.data.dataset import PNG_FIELDS

    scene_id = int(os.path.basename(path)[6:10])
    with np.load(path, allow_pickle=False) as z:
        camk = z["camK"]
        for ann in z["ann_ids"].tolist():
            p = f"{ann:04d}."
            ex = {f"{n}_png": z[p + n].tobytes() for n in PNG_FIELDS}
            ex.update(
                rects=z[p + "rects"], rect_widths_m=z[p + "rect_widths_m"], object_ids=z[p + "object_ids"],
                object_pixels=z[p + "object_pixels"], camK=camk, scene_id=scene_id, ann_id=ann,
            )
            yield f"{scene_id:04d}_{ann:04d}", ex


def _shard_index(path: str, min_pixels: int) -> tuple[list[list[int]], list[dict[int, bool]]]:
    scene_id = int(os.path.basename(path)[6:10])
    frames, classes = [], []
    with np.load(path, allow_pickle=False) as z:
        for ann in z["ann_ids"].tolist():
            ids, px = z[f"{ann:04d}.object_ids"], z[f"{ann:04d}.object_pixels"]
            frames.append([scene_id, ann])
            classes.append({int(i): bool(n >= min_pixels) for i, n in zip(ids, px)})
    return frames, classes


def _check_params(out: str, params: ConvertParams) -> None:
    path = os.path.join(out, SHARD_DIR, "params.json")
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if old != asdict(params):
            raise ValueError(
                f"{out} was converted with other parameters {old}; use another --out or delete {path} and the shards"
            )
    else:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            json.dump(asdict(params), f, indent=1)


def _worker(job):
    root, out, scene_id, params = job
    return scene_id, convert_scene(root, out, scene_id, params)


def convert(root: str, out: str, splits: Sequence[str] | None = None, scenes: Sequence[int] | None = None,
            params: ConvertParams = ConvertParams(), workers: int = 1, progress: bool = True) -> str:
    """Convert `root` into `out`; returns the dataset folder. Resumable (see the module docstring)."""
    from tqdm import tqdm

    from fsg_jax.data.dataset import SPLIT_ORDER, dataset_dir, make_builder
    from fsg_jax.data.graspnet import GraspNetRoot, scene_split

    gn = GraspNetRoot(root, params.camera)
    present = gn.available_scene_ids()
    if scenes is not None:
        missing = sorted(set(scenes) - set(present))
        if missing:
            raise FileNotFoundError(f"scenes {missing} are not under {os.path.join(root, 'scenes')} for camera {params.camera}")
        wanted = sorted(set(int(s) for s in scenes))
    else:
        splits = list(splits or SPLIT_ORDER)
        for s in splits:
            if s not in SPLIT_ORDER:
                raise ValueError(f"--splits: unknown split {s!r}; expected some of {list(SPLIT_ORDER)}")
        wanted = [s for s in present if scene_split(s) in splits]
    if not wanted:
        raise ValueError(f"no scenes to convert under {root} (camera {params.camera}, splits {splits}, scenes {scenes})")
    os.makedirs(os.path.join(out, SHARD_DIR), exist_ok=True)
    _check_params(out, params)
    todo = [s for s in wanted if not os.path.exists(_shard_path(out, s))]
    jobs = [(root, out, s, params) for s in todo]
    bar = tqdm(total=len(wanted), initial=len(wanted) - len(todo), desc="scenes", unit="scene", disable=not progress)
    if workers > 1 and len(jobs) > 1:
        ctx = multiprocessing.get_context("spawn")  # no fork: safe with threads (tfds, OpenCV) in the parent
        with ctx.Pool(min(workers, len(jobs))) as pool:
            for _ in pool.imap_unordered(_worker, jobs):
                bar.update(1)
    else:
        for job in jobs:
            _worker(job)
            bar.update(1)
    bar.close()

    # Phase 2: splits and index, always rebuilt from the shards (cheap: bytes are copied, not re-encoded).
    by_split: dict[str, list[str]] = {}
    for s in wanted:
        by_split.setdefault(scene_split(s), []).append(_shard_path(out, s))
    metadata = {"params": asdict(params), "root": os.path.abspath(root), "frames": {}, "class_frames": {}}
    for split, paths in by_split.items():
        frames, flags = [], []
        for p in paths:
            f, c = _shard_index(p, params.min_class_pixels)
            frames += f
            flags += c
        index: dict[str, list[int]] = {}
        for i, cls in enumerate(flags):
            for obj_id, big in cls.items():
                if big:
                    index.setdefault(str(obj_id), []).append(i)
        metadata["frames"][split] = frames
        metadata["class_frames"][split] = dict(sorted(index.items(), key=lambda kv: int(kv[0])))
    final = os.path.join(out, "graspnet_planar")
    if os.path.isdir(final):  # a complete earlier build; rebuild it from the (possibly larger) set of shards
        shutil.rmtree(final)
    builder = make_builder(out, by_split, metadata)
    builder.download_and_prepare()
    _remove_empty_dirs(os.path.join(out, "downloads"))  # tfds' download area; we download nothing
    return dataset_dir(out)


def _remove_empty_dirs(path: str) -> None:
    for dirpath, _, _ in sorted(os.walk(path), key=lambda t: -len(t[0])):
        try:
            os.rmdir(dirpath)
        except OSError:
            pass


# ---- CLI ---------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", required=True, help="GraspNet-format root (holds scenes/, grasp_label/, collision_label/)")
    p.add_argument("--out", required=True, help="output folder of the offline dataset")
    p.add_argument("--camera", default="kinect", choices=("kinect", "realsense"))
    p.add_argument("--splits", nargs="+", default=None, help="splits to convert (default: all four)")
    p.add_argument("--scenes", nargs="+", type=int, default=None, help="explicit scene ids instead of --splits")
    p.add_argument("--workers", type=int, default=1, help="scenes converted in parallel")
    p.add_argument("--fric-coef-thresh", type=float, default=1.0, help="keep grasps with 0 < mu <= this")
    p.add_argument("--max-approach-angle", type=float, default=0.1, help="approach cone around camera +z, radians")
    p.add_argument("--approach-cos-min", type=float, default=None, help="graspnetAPI-style strict cos filter instead")


def run(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    params = ConvertParams(args.camera, args.fric_coef_thresh, args.max_approach_angle, args.approach_cos_min)
    path = convert(args.root, args.out, args.splits, args.scenes, params, args.workers)
    print(f"wrote {path}", file=sys.stderr)
    return 0
