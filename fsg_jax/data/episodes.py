"""Few-shot episodes over the offline dataset (host side, numpy): deterministic, resumable, fixed shapes.

An episode = a query frame + a target class present in it with >= `min_class_pixels` (2048 at full
resolution, the dataset's class index) + `shots` (5) distinct support frames of that class, never the query
frame (they may be other views of the query's scene, as upstream). Supports are RGB + binary mask.

Class rules (the paper's class splits) are config values, because the tiny fixture and synthetic datasets have
their own ids: `EpisodeSpec.classes` (the target classes a stage may draw; None = every indexed class of the
split) minus `exclude_classes`. `few_shot_classes`, `grasp_target_classes` and `any_class` derive them from
the Table I folds:

  fss fold f    train: the folds' classes except fold f          val (test_seen): fold f
  quality, joint  train: every class except folds 0-2 (those the fold-3 FSS fine-tune trained on;
                  ``data.quality_classes='paper'``); 'upstream': the classes upstream's lists select
                  (`UPSTREAM_QUALITY_CLASSES`); 'all': every class (the demo: its folds hold every train class)
  backbone / angle / width: class-agnostic (any frame; targets are all grasp patches)

Determinism and resumption. The epoch's query order is a permutation drawn from (seed, epoch); item i of
the epoch draws its target, supports and augmentation from its own generator seeded with
(seed, epoch, i). A batch is therefore a pure function of (seed, epoch, step): a run resumed at any global
step rebuilds exactly the batches an uninterrupted run would have seen, with no iterator state to save.
Epochs drop the last partial batch, so every batch has the same shape.

The batches' loader (threads or worker processes) is `fsg_jax.data.loader`.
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
QUALITY_CLASS_RULES = ("paper", "upstream", "all")
# Upstream's Quality stage keeps the frames' label values listed in lists/train_cls.npy / val_cls.npy; a label
# value is object id + 1, the lists were written as object ids (docs/fidelity.md). train_cls.npy's 23 values
# select these 7 objects of GraspNet's training scenes; val_cls.npy's 11 values, as object ids:
UPSTREAM_QUALITY_CLASSES = (0, 5, 18, 34, 38, 56, 62)
UPSTREAM_QUALITY_VAL_CLASSES = (2, 14, 27, 35, 43, 51, 57, 63, 69, 75, 81)

# Class rules: (folds, fold, quality_classes) -> {'train': (classes, exclude), 'val': (classes, exclude)}, classes
# None = any class. Each training stage names its rule (`fsg_jax.train.stages`).


def few_shot_classes(folds: Sequence[Sequence[int]] = TABLE_I_FOLDS, fold: int = 0,
                     quality_classes: str = "paper") -> dict:
    """The fss stage's: train on every fold's classes but fold `fold`, validate on fold `fold`."""
    folds = [list(map(int, f)) for f in folds]
    if not 0 <= fold < len(folds):
        raise ValueError(f"fold must be in 0..{len(folds) - 1}, got {fold}")
    held = folds[fold]
    every = sorted({c for f in folds for c in f})
    return {"train": ([c for c in every if c not in held], held), "val": (held, [])}


def grasp_target_classes(folds: Sequence[Sequence[int]] = TABLE_I_FOLDS, fold: int = 0,
                         quality_classes: str = "paper") -> dict:
    """The quality / joint stages' targets: 'paper' = every class but folds 0-2 (those the fold-3 few-shot
    fine-tune trained on; the paper's rule); 'upstream' = `UPSTREAM_QUALITY_CLASSES` (validation:
    `UPSTREAM_QUALITY_VAL_CLASSES`); 'all' = every class."""
    if quality_classes not in QUALITY_CLASS_RULES:
        raise ValueError(f"data.quality_classes must be one of {QUALITY_CLASS_RULES}, got {quality_classes!r}")
    if quality_classes == "upstream":
        return {"train": (UPSTREAM_QUALITY_CLASSES, []), "val": (UPSTREAM_QUALITY_VAL_CLASSES, [])}
    used = sorted({int(c) for f in folds[:3] for c in f}) if quality_classes == "paper" else []
    return {"train": (None, used), "val": (None, used)}


def any_class(folds: Sequence[Sequence[int]] = TABLE_I_FOLDS, fold: int = 0, quality_classes: str = "paper") -> dict:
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
    view: str = "crop"  # the deterministic view (augment False) of query and supports: `augment.VIEWS`
    grasp_maps: bool = True  # the query's depth and grasp maps; False: its RGB and target mask only (few-shot)


# The decoded fields an item uses: the query's images and maps (RGB and label without `grasp_maps`); a
# support's RGB and label (its mask) only.
QUERY_FIELDS = ("rgb", "depth", "label", "owner", "angle", "width")
SUPPORT_FIELDS = MASK_QUERY_FIELDS = ("rgb", "label")


def _num_records(ds, split: str) -> int:
    return len(ds.frames(split))


class EpisodeSampler:
    """Episodes of one split; `batch(epoch, step)` is a dict of fixed-shape numpy arrays (see `ITEM_KEYS`)."""

    def __init__(self, ds, spec: EpisodeSpec):
        self.ds, self.spec = ds, spec
        if spec.view not in augment.VIEWS:
            raise ValueError(f"EpisodeSpec.view must be one of {augment.VIEWS}, got {spec.view!r}")
        if spec.continuous_grasp and not spec.grasp_maps:
            raise ValueError("EpisodeSpec.continuous_grasp needs grasp_maps: its targets are grasp maps")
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
        ex = self.ds.example(spec.split, frame, QUERY_FIELDS if spec.grasp_maps else MASK_QUERY_FIELDS)
        target = int(classes[rng.integers(len(classes))]) if classes else -1
        aug_rng = rng if spec.augment else None
        label = ex["label"]
        fss_label = (label == target + 1).view(np.uint8) if target >= 0 else np.zeros_like(label)
        sample = {"rgb": ex["rgb"], "fss_label": fss_label}
        if spec.grasp_maps:
            sample.update(depth=ex["depth"], owner=ex["owner"], angle=ex["angle"], width=ex["width"])
        if spec.continuous_grasp:
            sample.update(continuous_grasp_maps(ex))
        crop = spec.crop_size or min(label.shape)
        q = augment.augment_query(sample, fss_label > 0 if target >= 0 else None, crop, spec.image_size, aug_rng,
                                  spec.depth_span_mm, spec.query_scale_rotate, spec.view)
        out = {  # astype(copy=False): the augmented maps already have these types
            "query_rgb": q["rgb"].astype(np.uint8, copy=False),
            "fss_label": q["fss_label"].astype(np.uint8, copy=False),
        }
        if spec.grasp_maps:
            out.update({
                "query_depth_mm": q["depth"].astype(np.float32, copy=False),
                "grasp": (q["owner"] > 0).view(np.uint8),
                "angle": q["angle"].astype(np.uint8, copy=False),
                "width": q["width"].astype(np.uint8, copy=False),
                "quality": quality_target(q["owner"], target, sigma_for_size(spec.image_size)) if target >= 0
                else np.zeros(q["owner"].shape, np.float32),
            })
        out.update(target_id=np.int32(target), frame=np.int32(frame))
        if spec.continuous_grasp:
            out["angle_rad"] = q["angle_rad"].astype(np.float32, copy=False)
            out["width_mm"] = q["width_mm"].astype(np.float32, copy=False)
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
            ex = self.ds.example(spec.split, others[int(p)], SUPPORT_FIELDS)
            side = (spec.crop_size or min(ex["label"].shape)) if spec.view == "letterbox" else None
            rgb, mask = augment.augment_support(ex["rgb"], (ex["label"] == target + 1).view(np.uint8),
                                                spec.image_size, rng if spec.augment else None, letterbox_side=side)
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

    def batch_items(self, epoch: int, step: int, pool: concurrent.futures.Executor | None = None,
                    rows: tuple[int, int] | None = None) -> list[dict]:
        """The items of batch `step` of `epoch` (only its rows [lo, hi) with `rows`), made on `pool` if given."""
        if not 0 <= step < self.steps_per_epoch:
            raise ValueError(f"step {step} outside 0..{self.steps_per_epoch - 1} of an epoch")
        order = self.order(epoch)
        lo, hi = rows if rows is not None else (0, self.spec.batch_size)
        idx = range(step * self.spec.batch_size + lo, step * self.spec.batch_size + hi)
        make = lambda i: self.item(epoch, i, order)  # noqa: E731
        return list(pool.map(make, idx)) if pool else [make(i) for i in idx]

    def batch(self, epoch: int, step: int, pool: concurrent.futures.Executor | None = None) -> dict:
        """Batch `step` of `epoch`: every item key stacked on a leading batch axis."""
        return stack_items(self.batch_items(epoch, step, pool))

    def position(self, global_step: int) -> tuple[int, int]:
        """(epoch, step within the epoch) of a global step."""
        return divmod(int(global_step), self.steps_per_epoch)


def stack_layout(items: list[dict]) -> list[tuple[str, np.dtype, tuple[int, ...]]]:
    """(key, dtype, shape) of each array of the stacked batch of `items`, in item key order."""
    return [(k, np.result_type(*[it[k] for it in items]), (len(items),) + np.shape(items[0][k])) for k in items[0]]


def stack_items(items: list[dict], out: dict | None = None) -> dict:
    """Every item key stacked on a leading batch axis (into the arrays of `out`, laid out by `stack_layout`)."""
    if out is None:
        return {k: np.stack([it[k] for it in items]) for k in items[0]}
    for k in items[0]:
        np.stack([it[k] for it in items], out=out[k])
    return out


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

    def example(self, split: str, index: int, fields: tuple[str, ...] | None = None) -> dict:
        """The held example (`fields` is accepted for the `OfflineDataset` interface; every field is held)."""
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
