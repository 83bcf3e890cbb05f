"""`fsg-jax convert`: a GraspNet-format root -> the offline array_record dataset.

Two phases, so that a kill at any point loses at most one scene and never leaves a corrupt split:

1. **Per scene** (parallel over scenes with ``--workers``, or on Apache Beam with ``--beam``:
   `fsg_jax.data.convert_beam`): every frame's images are checked, its rects
   computed (`grasps.scene_rects`, object-major so memory is one object's labels) and drawn
   (`heatmaps.grasp_maps`), and the scene is written to ``<out>/_scenes/scene_%04d.npz``
   (`fsg_jax.data.shards`) through a temporary sibling and an atomic rename. A shard counts as finished
   only when it records the same source as the scene has now (root, scene id and a fingerprint of the
   scene's files): re-running the same command resumes, a regenerated root is reconverted, and a shard
   converted from another root is refused. The conversion parameters are pinned in
   ``<out>/_scenes/params.json``; resuming with other parameters is refused, except the rect subsampling
   (``--max-rects-per-object``, upstream's 300 by default, seeded by ``--subsample-seed``), which each shard
   records in its source: a changed setting reconverts the scenes.
2. **Splits**: the tfds builder (`fsg_jax.data.dataset`) copies the shards into array_record files, in a
   temporary sibling of ``<out>/graspnet_planar`` that replaces the earlier build only once complete.
   Nothing finished is dropped: splits of an earlier build that ``--splits`` does not name are kept, and
   ``--scenes`` adds or refreshes scenes next to the earlier ones; kept scenes are rebuilt from their
   shards (reconverted where their source changed).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np
from tqdm import tqdm

from fsg_jax.data.convert_beam import pipeline_args, run_scene_jobs
from fsg_jax.data.dataset import BUILDER_NAME, VERSION, encode_png, write_dataset
from fsg_jax.data.graspnet import SPLIT_ORDER, GraspNetFormatError, GraspNetRoot, scene_split
from fsg_jax.data.grasps import FrameRects, scene_rects
from fsg_jax.data.heatmaps import UPSTREAM_MAX_RECTS_PER_OBJECT, grasp_maps, subsample_per_object
from fsg_jax.data.output_files import check_replaceable, remove_stale_siblings
from fsg_jax.data.shards import SHARD_DIR, read_shard_source, scene_source, shard_index, shard_path, write_shard

MIN_CLASS_PIXELS = 2048


@dataclass(frozen=True)
class ConvertParams:
    camera: str = "kinect"
    fric_coef_thresh: float = 1.0
    max_approach_angle: float = 0.1
    approach_cos_min: float | None = None
    min_class_pixels: int = MIN_CLASS_PIXELS
    max_rects_per_object: int | None = None  # None / 0: every rect (the CLI's default is upstream's 300)
    subsample_seed: int = 0

    def pinned(self) -> dict:
        """The parameters pinned in params.json (the subsampling is recorded per shard, in its source)."""
        return {k: v for k, v in asdict(self).items() if k not in SUBSAMPLE_KEYS}

    def subsample_record(self) -> dict:
        """The subsampling setting as the shards' source records it ({} when every rect is kept)."""
        n = self.max_rects_per_object
        return {"max_rects_per_object": int(n), "subsample_seed": int(self.subsample_seed)} if n else {}


SUBSAMPLE_KEYS = ("max_rects_per_object", "subsample_seed")


def _bytes_array(data: bytes) -> np.ndarray:
    return np.frombuffer(data, np.uint8)


def convert_frame(gn, scene_id: int, ann_id: int, frame_rects, object_ids: Sequence[int], camk: np.ndarray, image_shape) -> dict:
    """Arrays of one frame (PNG fields as bytes), after checking its images against each other."""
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


def convert_scene(root: str, out: str, scene_id: int, params: ConvertParams, source: dict) -> str:
    """Write one scene's shard (atomically, recording `source`) and return its path."""
    gn = GraspNetRoot(root, params.camera, label_cache_size=1)
    camk = np.asarray(gn.camK(scene_id), np.float64)
    ann_ids = gn.ann_ids(scene_id)
    object_ids = gn.object_ids(scene_id)
    image_shape = gn.rgb(scene_id, ann_ids[0]).shape[:2]
    arrays: dict[str, np.ndarray] = {"ann_ids": np.asarray(ann_ids, np.int32), "camK": camk}
    rects = scene_rects(gn, scene_id, ann_ids, params.fric_coef_thresh, params.max_approach_angle, params.approach_cos_min, intrinsics="camK")
    for ann, fr in rects:
        if params.max_rects_per_object:  # at most N rects per object, seeded per (seed, scene, frame, object)
            k = subsample_per_object(fr.rects[:, 6], params.max_rects_per_object, params.subsample_seed,
                                     scene_id, ann)
            fr = FrameRects(fr.rects[k], fr.widths_m[k], fr.depths_m[k], fr.index[k])
        for key, value in convert_frame(gn, scene_id, ann, fr, object_ids, camk, image_shape).items():
            arrays[f"{ann:04d}.{key}"] = value
    path = shard_path(out, scene_id)
    write_shard(path, arrays, source)
    return path


def _check_params(out: str, params: ConvertParams) -> None:
    path = os.path.join(out, SHARD_DIR, "params.json")
    if os.path.exists(path):
        try:
            with open(path) as f:
                old = json.load(f)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path} (conversion parameters) cannot be read ({err}); delete it and the shards "
                             "beside it, or use another --out") from None
        if old != params.pinned():
            raise ValueError(
                f"{out} was converted with other parameters {old}; use another --out or delete {path} and the shards"
            )
    else:
        with open(path, "w") as f:
            json.dump(params.pinned(), f, indent=1)


def previous_splits(out: str) -> dict[str, list[int]]:
    """{split: scene ids} of the dataset an earlier `convert` built under `out` ({} when there is none)."""
    path = os.path.join(out, BUILDER_NAME, VERSION, "metadata.json")
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            frames = json.load(f)["frames"]
        return {split: sorted({int(s) for s, _ in rows}) for split, rows in frames.items()}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path} (the earlier conversion's metadata) cannot be read ({err}); delete "
                         f"{os.path.join(out, BUILDER_NAME)} to rebuild every split, or use another --out") from None


def shard_is_current(out: str, scene_id: int, source: dict) -> bool:
    """Whether the scene's shard exists and records `source`. ValueError when it was converted from another
    root (a shard without a record, or from changed files, is just not current: it is converted again)."""
    path = shard_path(out, scene_id)
    if not os.path.exists(path):
        return False
    old = read_shard_source(path)
    if old is not None and old.get("root") != source["root"]:
        raise ValueError(f"{path} was converted from {old.get('root')}, not {source['root']}: use another --out "
                         f"for another root (or delete {out})")
    return old == source


def select_scenes(gn: GraspNetRoot, root: str, splits: Sequence[str] | None, scenes: Sequence[int] | None,
                  camera: str) -> tuple[list[int], set[str]]:
    """(scene ids the command asks for, the splits it rebuilds from those alone: the ``--splits``)."""
    present = gn.available_scene_ids()
    if scenes is not None:
        missing = sorted(set(scenes) - set(present))
        if missing:
            raise FileNotFoundError(f"scenes {missing} are not under {os.path.join(root, 'scenes')} for camera {camera}")
        wanted = sorted(set(int(s) for s in scenes))
        if not wanted:
            raise ValueError("--scenes names no scene")
        return wanted, set()  # adds or refreshes these scenes; every split keeps its earlier ones
    splits = list(splits or SPLIT_ORDER)
    for s in splits:
        if s not in SPLIT_ORDER:
            raise ValueError(f"--splits: unknown split {s!r}; expected some of {list(SPLIT_ORDER)}")
    wanted = [s for s in present if scene_split(s) in splits]
    if not wanted:
        raise ValueError(f"no scenes to convert under {root} (camera {camera}, splits {splits})")
    return wanted, set(splits)


def _worker(job):
    root, out, scene_id, params, source = job
    return scene_id, convert_scene(root, out, scene_id, params, source)


def convert(root: str, out: str, splits: Sequence[str] | None = None, scenes: Sequence[int] | None = None,
            params: ConvertParams = ConvertParams(), workers: int = 1, progress: bool = True,
            beam: Sequence[str] | None = None) -> str:
    """Convert `root` into `out`; returns the dataset folder. Resumable (see the module docstring). `beam`:
    Beam pipeline flags (`convert_beam.pipeline_args`) to convert the scenes on a Beam runner instead."""
    check_replaceable(out, "--out", (SHARD_DIR, BUILDER_NAME), resumable=True)  # resumes only its own output
    gn = GraspNetRoot(root, params.camera)
    wanted, rebuilt = select_scenes(gn, root, splits, scenes, params.camera)
    kept = {split: ids for split, ids in previous_splits(out).items() if split not in rebuilt}
    present = set(gn.available_scene_ids())
    for split, ids in kept.items():
        gone = [s for s in ids if s not in present]
        if gone:
            raise FileNotFoundError(
                f"scenes {gone} of split {split}, which {out} holds and this command keeps, are not under "
                f"{os.path.join(root, 'scenes')}: name {split} in --splits to rebuild it, or use another --out")
    all_scenes = sorted(set(wanted).union(*kept.values()))
    os.makedirs(os.path.join(out, SHARD_DIR), exist_ok=True)
    _check_params(out, params)
    for path in [shard_path(out, s) for s in all_scenes] + [os.path.join(out, BUILDER_NAME)]:
        remove_stale_siblings(path)  # temporaries of a killed earlier run
    sources = {s: {**scene_source(root, s, gn.object_ids(s)), **params.subsample_record()} for s in all_scenes}
    todo = [s for s in all_scenes if not shard_is_current(out, s, sources[s])]
    jobs = [(root, out, s, params, sources[s]) for s in todo]
    bar = tqdm(total=len(all_scenes), initial=len(all_scenes) - len(todo), desc="scenes", unit="scene", disable=not progress)
    try:
        if beam is not None and jobs:
            run_scene_jobs(_worker, jobs, beam, os.path.join(out, SHARD_DIR))
            bar.update(len(jobs))
        elif workers > 1 and len(jobs) > 1:
            ctx = multiprocessing.get_context("spawn")  # no fork: safe with threads (tfds, OpenCV) in the parent
            with ctx.Pool(min(workers, len(jobs))) as pool:
                for _ in pool.imap_unordered(_worker, jobs):
                    bar.update(1)
        else:
            for job in jobs:
                _worker(job)
                bar.update(1)
    finally:
        bar.close()  # an error message then starts on its own line

    # Phase 2: splits and index, always rebuilt from the shards (cheap: bytes are copied, not re-encoded).
    by_split: dict[str, list[str]] = {}
    for s in all_scenes:
        by_split.setdefault(scene_split(s), []).append(shard_path(out, s))
    by_split = {split: by_split[split] for split in SPLIT_ORDER if split in by_split}
    metadata = {"params": asdict(params), "root": sources[all_scenes[0]]["root"], "frames": {}, "class_frames": {},
                "source": {f"{s:04d}": sources[s]["fingerprint"] for s in all_scenes}}
    for split, paths in by_split.items():
        frames, flags = [], []
        for p in paths:
            f, c = shard_index(p, params.min_class_pixels)
            frames += f
            flags += c
        index: dict[str, list[int]] = {}
        for i, cls in enumerate(flags):
            for obj_id, big in cls.items():
                if big:
                    index.setdefault(str(obj_id), []).append(i)
        metadata["frames"][split] = frames
        metadata["class_frames"][split] = dict(sorted(index.items(), key=lambda kv: int(kv[0])))
    return write_dataset(out, by_split, metadata)


# ---- CLI ---------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", required=True, help="GraspNet-format root (holds scenes/, grasp_label/, collision_label/)")
    p.add_argument("--out", required=True, help="output folder of the offline dataset")
    p.add_argument("--camera", default="kinect", choices=("kinect", "realsense"))
    p.add_argument("--splits", nargs="+", default=None, help="splits to convert (default: all four)")
    p.add_argument("--scenes", nargs="+", type=int, default=None, help="explicit scene ids instead of --splits")
    p.add_argument("--workers", type=int, default=1, help="scenes converted in parallel (with --beam on the "
                   "DirectRunner: its worker processes)")
    p.add_argument("--beam", action="store_true", help="convert the scenes as an Apache Beam pipeline (pip install "
                   "-e '.[beam]'); DirectRunner unless --beam-option runner=... names another")
    p.add_argument("--beam-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a Beam pipeline option (repeatable), e.g. runner=DataflowRunner, direct_num_workers=4")
    p.add_argument("--fric-coef-thresh", type=float, default=1.0, help="keep grasps with 0 < mu <= this")
    p.add_argument("--max-approach-angle", type=float, default=0.1, help="approach cone around camera +z, radians")
    p.add_argument("--approach-cos-min", type=float, default=None, help="graspnetAPI-style strict cos filter instead")
    p.add_argument("--max-rects-per-object", type=int, default=UPSTREAM_MAX_RECTS_PER_OBJECT,
                   help="keep a seeded random subset of at most this many rects per object and frame (upstream's "
                   "loader: 300); 0 keeps every rect")
    p.add_argument("--subsample-seed", type=int, default=0, help="seed of the --max-rects-per-object draw")


def run(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.beam_option and not args.beam:
        raise ValueError("--beam-option is only used with --beam")
    beam = pipeline_args(args.beam_option, args.workers) if args.beam else None
    if args.max_rects_per_object < 0:
        raise ValueError(f"--max-rects-per-object must be >= 0 (0 keeps every rect), got {args.max_rects_per_object}")
    params = ConvertParams(args.camera, args.fric_coef_thresh, args.max_approach_angle, args.approach_cos_min,
                           max_rects_per_object=args.max_rects_per_object or None, subsample_seed=args.subsample_seed)
    path = convert(args.root, args.out, args.splits, args.scenes, params, args.workers, beam=beam)
    print(f"wrote {path}", file=sys.stderr)
    return 0
