"""Few-shot episodes over the offline dataset (host side, numpy): deterministic, resumable, fixed shapes.

An episode = a query frame + a target class present in it with >= `min_class_pixels` (2048 at full
resolution, the dataset's class index) + `shots` (5) distinct support frames of that class, never the query
frame (they may be other views of the query's scene, as upstream). Supports are RGB + binary mask.

Class rules (the paper's class splits) are config values, because the tiny fixture and synthetic datasets have
their own ids: `EpisodeSpec.classes` (the target classes a stage may draw; None = every indexed class of the
split) minus `exclude_classes`. `few_shot_classes`, `grasp_target_classes` and `any_class` derive them from
the Table I folds:

  fss fold f    train: the folds' classes except fold f          val (test_seen): fold f
  quality, joint  train: every class except folds 0-2 (those the fold-3 FSS fine-tune trained on); with
                  ``data.quality_classes='all'`` every class (the demo: its folds hold every train class)
  backbone / angle / width: class-agnostic (any frame; targets are all grasp patches)

Determinism and resumption. The epoch's query order is a permutation drawn from (seed, epoch); item i of
the epoch draws its target, supports and augmentation from its own generator seeded with
(seed, epoch, i). A batch is therefore a pure function of (seed, epoch, step): a run resumed at any global
step rebuilds exactly the batches an uninterrupted run would have seen, with no iterator state to save.
Epochs drop the last partial batch, so every batch has the same shape.

Workers. `BatchLoader` decodes and augments the items of upcoming batches on a thread pool (PNG decoding,
OpenCV and scipy release the GIL) and keeps `prefetch` batches in flight. We do not use grain: with batches
that are pure functions of (seed, epoch, step) the loader needs no sampler state, checkpointing or
sharding machinery, and threads avoid pickling frames between processes; the result is independent of the
number of workers (tested).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
from typing import Sequence

import numpy as np

from fsg_jax.data import augment, frame_lists
from fsg_jax.data.heatmaps import continuous_grasp_maps, quality_target, sigma_for_size
from fsg_jax.data.seeds import feature_grid_size, place_seed_points

# The paper's Table I few-shot folds (GraspNet object ids, 0-based).
TABLE_I_FOLDS: tuple[tuple[int, ...], ...] = (
    (0, 2, 5, 7, 8, 9, 11),
    (14, 17, 18, 20, 21, 22, 26),
    (27, 29, 30, 38, 41, 48, 51),
    (52, 58, 60, 61, 62, 63, 66),
)
QUALITY_CLASS_RULES = ("unused", "all")

# Class rules: (folds, fold, quality_classes) -> {'train': (classes, exclude), 'val': (classes, exclude)}, classes
# None = any class. Each training stage names its rule (`fsg_jax.train.stages`).


def few_shot_classes(folds: Sequence[Sequence[int]] = TABLE_I_FOLDS, fold: int = 0,
                     quality_classes: str = "unused") -> dict:
    """The fss stage's: train on every fold's classes but fold `fold`, validate on fold `fold`."""
    folds = [list(map(int, f)) for f in folds]
    if not 0 <= fold < len(folds):
        raise ValueError(f"fold must be in 0..{len(folds) - 1}, got {fold}")
    held = folds[fold]
    every = sorted({c for f in folds for c in f})
    return {"train": ([c for c in every if c not in held], held), "val": (held, [])}


def grasp_target_classes(folds: Sequence[Sequence[int]] = TABLE_I_FOLDS, fold: int = 0,
                         quality_classes: str = "unused") -> dict:
    """The quality / joint stages' targets: 'unused' = every class but folds 0-2 (those the fold-3 few-shot
    fine-tune trained on; the paper's rule); 'all' = every class."""
    if quality_classes not in QUALITY_CLASS_RULES:
        raise ValueError(f"data.quality_classes must be one of {QUALITY_CLASS_RULES}, got {quality_classes!r}")
    used = sorted({int(c) for f in folds[:3] for c in f}) if quality_classes == "unused" else []
    return {"train": (None, used), "val": (None, used)}


def any_class(folds: Sequence[Sequence[int]] = TABLE_I_FOLDS, fold: int = 0, quality_classes: str = "unused") -> dict:
    """Class-agnostic stages (backbone / angle / width, the GG-CNN / GR-ConvNet baselines): any frame."""
    return {"train": (None, []), "val": (None, [])}


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    split: str
    batch_size: int
    image_size: int  # model input side (square)
    crop_size: int | None = None  # query crop side before the resize; None = min(H, W) of the frame
    shots: int = 5
    classes: tuple[int, ...] | None = None  # target classes; None = every class of the split's index
    exclude_classes: tuple[int, ...] = ()
    class_agnostic: bool = False  # backbone / angle / width: any frame, no supports
    with_supports: bool = True
    seeds: bool = True  # ASGNet seeds on the host
    max_sp: int = 5
    augment: bool = True  # False = deterministic evaluation views
    depth_span_mm: int = 400
    seed: int = 0
    min_support_frames: int | None = None  # None = shots (distinct); fewer allows repeats (tiny datasets)
    scenes: tuple[int, ...] | None = None  # only frames of these scene ids (queries and supports); None = all
    frame_list: str | None = None  # an upstream-format list file: only its frames (`fsg_jax.data.frame_lists`)
    views_per_scene: int | None = None  # without a list: a fixed subset of this many frames per scene
    continuous_grasp: bool = False  # items also hold 'angle_rad' / 'width_mm' (GG-CNN / GR-ConvNet targets)
    query_scale_rotate: bool = False  # ASGNet's query scale / rotation (few-shot training, `augment_query`)


def _num_records(ds, split: str) -> int:
    return len(ds.frames(split))


class EpisodeSampler:
    """Episodes of one split; `batch(epoch, step)` is a dict of fixed-shape numpy arrays (see `ITEM_KEYS`)."""

    def __init__(self, ds, spec: EpisodeSpec):
        self.ds, self.spec = ds, spec
        index = {int(c): sorted(map(int, v)) for c, v in ds.class_frames(spec.split).items()}
        frame_ids = range(_num_records(ds, spec.split))
        if spec.frame_list is not None or spec.views_per_scene is not None or spec.scenes is not None:
            frame_ids = self._frames_used(ds, spec)
            inside = set(frame_ids)
            index = {c: [f for f in v if f in inside] for c, v in index.items()}
        allowed = set(index) if spec.classes is None else set(map(int, spec.classes))
        allowed -= set(map(int, spec.exclude_classes))
        need = spec.shots if spec.min_support_frames is None else spec.min_support_frames
        # a class can be a target only if enough *other* frames show it
        self.class_index = {c: v for c, v in index.items() if c in allowed and len(v) - 1 >= max(1, need)}
        if spec.class_agnostic:
            self.queries = [(i, ()) for i in frame_ids]
        else:
            per_frame = collections.defaultdict(list)
            for c, frames in sorted(self.class_index.items()):
                for f in frames:
                    per_frame[f].append(c)
            self.queries = sorted((f, tuple(cs)) for f, cs in per_frame.items())
        if len(self.queries) < spec.batch_size:
            raise ValueError(
                f"split {spec.split!r} has {len(self.queries)} eligible query frames (classes {sorted(self.class_index)}"
                f" of {sorted(index)} after the class rules, >= {need} other frames each) - fewer than one batch of "
                f"{spec.batch_size}; check data.classes / data.exclude_classes / the dataset")
        self.steps_per_epoch = len(self.queries) // spec.batch_size
        self.frames_used = len(frame_ids)

    @staticmethod
    def _frames_used(ds, spec: EpisodeSpec) -> list[int]:
        """Record indices the episodes may use: the frame list's (else the per-scene subset, else all),
        then only those of `spec.scenes`."""
        frames = ds.frames(spec.split)
        if spec.frame_list is not None:
            camera = (getattr(ds, "metadata", None) or {}).get("params", {}).get("camera")
            listed = frame_lists.read_frame_list(spec.frame_list, "frame list", camera)
            ids = frame_lists.listed_indices(frames, listed, spec.frame_list, "frame list", spec.split)
        elif spec.views_per_scene is not None:
            ids = frame_lists.per_scene_subset(frames, spec.views_per_scene)
        else:
            ids = list(range(len(frames)))
        if spec.scenes is not None:
            keep = set(map(int, spec.scenes))
            ids = [i for i in ids if int(frames[i][0]) in keep]
            if not ids:
                raise ValueError(f"split {spec.split!r} has no frame of scenes {sorted(keep)} (data.train_scenes)")
        return ids

    @property
    def target_classes(self) -> list[int]:
        return sorted(self.class_index)

    def order(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.spec.seed, epoch, 0]).permutation(len(self.queries))

    def item(self, epoch: int, index: int, order: np.ndarray | None = None) -> dict:
        """Item `index` of `epoch` (a pure function of seed, epoch and index)."""
        order = self.order(epoch) if order is None else order
        frame, classes = self.queries[int(order[index])]
        rng = np.random.default_rng([self.spec.seed, epoch, 1, index])
        return self.make_item(frame, classes, rng)

    def make_item(self, frame: int, classes: Sequence[int], rng: np.random.Generator) -> dict:
        spec = self.spec
        ex = self.ds.example(spec.split, frame)
        target = int(classes[rng.integers(len(classes))]) if classes else -1
        aug_rng = rng if spec.augment else None
        label = ex["label"]
        fss_label = (label == target + 1).astype(np.uint8) if target >= 0 else np.zeros_like(label)
        sample = {"rgb": ex["rgb"], "depth": ex["depth"], "owner": ex["owner"], "angle": ex["angle"],
                  "width": ex["width"], "fss_label": fss_label}
        if spec.continuous_grasp:
            sample.update(continuous_grasp_maps(ex))
        crop = spec.crop_size or min(label.shape)
        q = augment.augment_query(sample, fss_label > 0 if target >= 0 else None, crop, spec.image_size, aug_rng,
                                  spec.depth_span_mm, spec.query_scale_rotate)
        out = {
            "query_rgb": q["rgb"].astype(np.uint8),
            "query_depth_mm": q["depth"].astype(np.float32),
            "fss_label": q["fss_label"].astype(np.uint8),
            "grasp": (q["owner"] > 0).astype(np.uint8),
            "angle": q["angle"].astype(np.uint8),
            "width": q["width"].astype(np.uint8),
            "quality": quality_target(q["owner"], target, sigma_for_size(spec.image_size)) if target >= 0
            else np.zeros(q["owner"].shape, np.float32),
            "target_id": np.int32(target),
            "frame": np.int32(frame),
        }
        if spec.continuous_grasp:
            out["angle_rad"], out["width_mm"] = q["angle_rad"].astype(np.float32), q["width_mm"].astype(np.float32)
        if spec.with_supports and not spec.class_agnostic:
            out.update(self.supports(frame, target, rng))
        return out

    def supports(self, frame: int, target: int, rng: np.random.Generator) -> dict:
        spec = self.spec
        others = [f for f in self.class_index[target] if f != frame]
        replace = len(others) < spec.shots  # only when min_support_frames allows it (tiny datasets)
        picks = rng.choice(len(others), spec.shots, replace=replace)
        rgbs, masks = [], []
        for p in picks:
            ex = self.ds.example(spec.split, others[int(p)])
            rgb, mask = augment.augment_support(ex["rgb"], (ex["label"] == target + 1).astype(np.uint8),
                                                spec.image_size, rng if spec.augment else None)
            rgbs.append(rgb)
            masks.append(mask)
        masks = np.stack(masks)
        if spec.seeds:
            grid = feature_grid_size(spec.image_size)
            seeds = np.stack([place_seed_points(m, grid, spec.max_sp) for m in masks])
        else:
            seeds = np.zeros((spec.shots, spec.max_sp, 2), np.int32)
        return {"supports": np.stack(rgbs), "support_masks": masks, "seeds": seeds.astype(np.int32),
                "support_frames": np.array([others[int(p)] for p in picks], np.int32)}

    def batch(self, epoch: int, step: int, pool: concurrent.futures.Executor | None = None) -> dict:
        """Batch `step` of `epoch`: every item key stacked on a leading batch axis."""
        if not 0 <= step < self.steps_per_epoch:
            raise ValueError(f"step {step} outside 0..{self.steps_per_epoch - 1} of an epoch")
        order = self.order(epoch)
        idx = range(step * self.spec.batch_size, (step + 1) * self.spec.batch_size)
        items = list(pool.map(lambda i: self.item(epoch, i, order), idx)) if pool else [self.item(epoch, i, order) for i in idx]
        return {k: np.stack([it[k] for it in items]) for k in items[0]}

    def position(self, global_step: int) -> tuple[int, int]:
        """(epoch, step within the epoch) of a global step."""
        return divmod(int(global_step), self.steps_per_epoch)


class BatchLoader:
    """Batches for global steps start, start+1, ... with `workers` threads and `prefetch` batches in flight."""

    def __init__(self, sampler: EpisodeSampler, start_step: int = 0, workers: int = 2, prefetch: int = 2):
        self.sampler, self.next_step = sampler, int(start_step)
        self.pool = concurrent.futures.ThreadPoolExecutor(max(1, workers)) if workers > 0 else None
        self.prefetch = max(1, prefetch)
        self.outer = concurrent.futures.ThreadPoolExecutor(1) if workers > 0 else None
        self.pending: collections.deque = collections.deque()

    def _submit(self):
        e, s = self.sampler.position(self.next_step)
        self.next_step += 1
        if self.outer is None:
            self.pending.append(self.sampler.batch(e, s))
        else:
            self.pending.append(self.outer.submit(self.sampler.batch, e, s, self.pool))

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        while len(self.pending) < self.prefetch:
            self._submit()
        head = self.pending.popleft()
        return head if isinstance(head, dict) else head.result()

    def close(self):
        for ex in (self.outer, self.pool):
            if ex is not None:
                ex.shutdown(wait=False, cancel_futures=True)


class InMemoryDataset:
    """The `OfflineDataset` read interface over decoded examples held in memory (tests, benchmarks)."""

    def __init__(self, splits: dict[str, list[dict]], min_class_pixels: int = 2048):
        self._splits = splits
        self._index = {}
        for split, examples in splits.items():
            idx = collections.defaultdict(list)
            for i, ex in enumerate(examples):
                for c, n in zip(ex["object_ids"], ex["object_pixels"]):
                    if n >= min_class_pixels:
                        idx[int(c)].append(i)
            self._index[split] = dict(idx)

    @property
    def splits(self) -> list[str]:
        return list(self._splits)

    def example(self, split: str, index: int) -> dict:
        return self._splits[split][index]

    def frames(self, split: str) -> list[tuple[int, int]]:
        return [(int(e.get("scene_id", 0)), int(e.get("ann_id", i))) for i, e in enumerate(self._splits[split])]

    def class_frames(self, split: str) -> dict[int, list[int]]:
        return self._index.get(split, {})


def toy_example(rng: np.random.Generator, shape: tuple[int, int], classes: Sequence[int], scene_id: int = 0,
                ann_id: int = 0) -> dict:
    """A decoded example with one rectangle blob per class, grasp patches on each blob (tests, benchmarks).

    Depth is 600 mm on the table and 560 mm on objects; each class has its own colour; a blob's grasp
    patch carries a class-dependent angle and width bin, so the heads have something learnable.
    """
    h, w = shape
    rgb = np.full((h, w, 3), 90, np.uint8)
    depth = np.full((h, w), 600, np.uint16)
    label = np.zeros((h, w), np.uint8)
    owner, angle, width = (np.zeros((h, w), np.uint8) for _ in range(3))
    pixels = []
    for c in classes:
        bh, bw = int(rng.integers(h // 5, h // 3)), int(rng.integers(w // 5, w // 3))
        r, col = int(rng.integers(0, h - bh)), int(rng.integers(0, w - bw))
        colour = np.array([(37 * c) % 200 + 40, (91 * c) % 200 + 40, (53 * c) % 200 + 40], np.uint8)
        rgb[r:r + bh, col:col + bw] = colour
        depth[r:r + bh, col:col + bw] = 560
        label[r:r + bh, col:col + bw] = c + 1
        pr, pc = r + bh // 3, col + bw // 3
        owner[pr:pr + bh // 3, pc:pc + bw // 3] = c + 1
        angle[pr:pr + bh // 3, pc:pc + bw // 3] = (3 * c + 2) % 18
        width[pr:pr + bh // 3, pc:pc + bw // 3] = (2 * c + 1) % 15
    for c in classes:
        pixels.append(int((label == c + 1).sum()))
    return {"rgb": rgb, "depth": depth, "label": label, "owner": owner, "angle": angle, "width": width,
            "object_ids": np.array(list(classes), np.int32), "object_pixels": np.array(pixels, np.int32),
            "scene_id": scene_id, "ann_id": ann_id, "rects": np.zeros((0, 7), np.float32)}


def toy_dataset(seed: int = 0, shape: tuple[int, int] = (48, 64), classes: Sequence[int] = (0, 1, 2, 3, 4, 5),
                frames: dict[str, int] | None = None, per_frame: int = 3, min_class_pixels: int = 64) -> InMemoryDataset:
    """An in-memory dataset of `toy_example` frames: each frame shows `per_frame` of `classes`."""
    frames = frames or {"train": 16, "test_seen": 8}
    rng = np.random.default_rng(seed)
    splits = {}
    for split, n in frames.items():
        exs = []
        for i in range(n):
            cs = [int(c) for c in rng.choice(list(classes), per_frame, replace=False)]
            exs.append(toy_example(rng, shape, cs, scene_id=i // 2, ann_id=i % 2))
        splits[split] = exs
    return InMemoryDataset(splits, min_class_pixels)
