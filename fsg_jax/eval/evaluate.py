"""Evaluation of Table II rows over deterministic few-shot episodes of a split (paper §VI-B).

Episodes. `EpisodeSampler` (the training sampler) with augmentation off and a fixed seed: episode ``i`` is
item ``i mod Q`` of epoch ``i div Q`` (Q = eligible query frames), i.e. a query frame, a target class present
in it (>= the dataset's class-index pixel count) and `shots` supports of that class from other frames. The
query view is the deterministic one (`fsg_jax.data.augment.view_window`): the square of side ``crop``
(min(H, W) unless given; the paper configs' 721, as in training) nearest the centred one that holds the whole
target mask (larger than ``crop`` only when the mask is), resized to the model's ``image_size``; each support
is the same window around its own mask, so no support's mask is cut or empty.

A runner (`fsg_jax.eval.runners`: a `Predictor`'s maps for the model kinds fsgnet / backbone_fss /
ggcnn_fss / grconvnet_fss / fss, and the oracle) turns a batch of episode items into per-pixel maps; its
modules come from work dirs (`fsg_jax.eval.checkpoints`). The grasp is `fsg_jax.data.decode.decode_grasp`
of the maps, the decoder `fsg-jax predict` and the simulated trials use: the argmax of the 'score' map over
pixels with depth > 0 outside a border of the view (upstream's peak picking excludes 20 px of its 721 px
view; scaled, at least 1 px), mapped back to the frame (x = left + (u + 0.5) s - 0.5, s = crop /
image_size), with the frame's depth there (the model view's if 0), the opening in frame pixels and mm from
the width map in its head's unit (`bins.opening_px_mm`: width_m fx / z for our mm heads, upstream's px heads'
view pixels times s) and jaw = 0.02 m fx / z, all with the frame's camK.

Scoring. The
rect (`pred_rect`, in the crop window's pixels: x - left, y - top, at the frame's resolution, as upstream
scores its 721 px view) is scored with `grasp_outcomes` against the frame's GT rects (already filtered by the
converter with the training friction / approach thresholds) mapped into the same coordinates
(`ViewGeometry.rects_to_view(resize=False)`; rects whose centre lies outside the view are dropped: the
model never saw them). Few-shot IoU is accumulated at model
resolution against the episode's target label (255 = padding, ignored). An episode whose target keeps no
GT rect in the view is unscorable (`fsg_jax.eval.metrics`): ``EvalSpec.unscorable`` = 'fail' counts it as
a failure of A_Sem / A_Loc / A_SemGR, 'exclude' leaves it out of their denominators; the summary counts
them either way.

Random-object reference: for each episode, the chance that a uniformly random visible object of the query
frame is the target (1 / #objects); its mean is the A_Sem a "pick a random object" policy would reach with
perfect grasps.

Resumable: one JSON line per episode in ``<out>/<row>__<split>.jsonl``; episodes already there are skipped.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import sys
from typing import Sequence

import numpy as np
from tqdm import tqdm

from fsg_jax.data.episodes import EpisodeSampler, EpisodeSpec
from fsg_jax.eval.metrics import AccuracyTable, SegmentationIoU, grasp_outcomes, pred_rect
from fsg_jax.eval.runners import Runner
from fsg_jax.data.decode import ViewGeometry, decode_grasp, upstream_border_px


@dataclasses.dataclass(frozen=True)
class EvalSpec:
    split: str
    episodes: int = 100
    image_size: int = 65
    crop_size: int | None = None
    shots: int = 5
    max_sp: int = 5
    seed: int = 1234
    batch_size: int = 4
    asgnet_seeds: bool = True
    classes: tuple[int, ...] | None = None  # target classes (None = every indexed class of the split)
    min_support_frames: int | None = None
    border_px: int | None = None  # argmax excludes this many view pixels at each edge; None = upstream's rule
    unscorable: str = "fail"  # episodes without a GT rect of the target in the view: 'fail' | 'exclude'

    @property
    def border(self) -> int:
        return upstream_border_px(self.image_size) if self.border_px is None else int(self.border_px)


def eval_sampler(ds, spec: EvalSpec):
    es = EpisodeSpec(split=spec.split, batch_size=1, image_size=spec.image_size, crop_size=spec.crop_size,
                     shots=spec.shots, classes=spec.classes, class_agnostic=False, with_supports=True,
                     seeds=spec.asgnet_seeds, max_sp=spec.max_sp, augment=False, seed=spec.seed,
                     min_support_frames=spec.min_support_frames)
    return EpisodeSampler(ds, es)


def episode_item(sampler, i: int) -> dict:
    q = len(sampler.queries)
    return sampler.item(i // q, i % q)


def score_episode(grasp: dict, gt_rects: np.ndarray, target_id: int, geom: ViewGeometry | None = None) -> dict:
    """`grasp_outcomes` of the grasp's rect; with `geom`, in the view's crop window (frame resolution, as
    upstream scores its 721 px view) against the GT rects mapped into it (`rects_to_view(resize=False)`),
    else in frame pixels against `gt_rects` as they are."""
    x, y = grasp["x"], grasp["y"]
    if geom is not None:
        x, y = x - geom.left, y - geom.top
        gt_rects = geom.rects_to_view(gt_rects, resize=False)
    rect = pred_rect(x, y, grasp["theta"], grasp["width_px"], grasp["jaw_px"])
    out = grasp_outcomes(rect, gt_rects, target_id)
    return {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v)) for k, v in out.items()}


def fss_counts(pred_mask: np.ndarray, label: np.ndarray, ignore: int = 255) -> dict:
    valid = label != ignore
    p, g = (pred_mask != 0) & valid, (label == 1) & valid
    pb, gb = (pred_mask == 0) & valid, (label == 0) & valid
    return {"fg_inter": int((p & g).sum()), "fg_union": int((p | g).sum()),
            "bg_inter": int((pb & gb).sum()), "bg_union": int((pb | gb).sum())}


def seg_from_records(records: Sequence[dict]) -> SegmentationIoU:
    seg = SegmentationIoU()
    for r in records:
        if "fss" not in r:
            continue
        c, f = int(r["target_id"]), r["fss"]
        seg.class_inter[c] = seg.class_inter.get(c, 0) + f["fg_inter"]
        seg.class_union[c] = seg.class_union.get(c, 0) + f["fg_union"]
        seg.class_episodes[c] = seg.class_episodes.get(c, 0) + 1
        seg.fb_inter += np.array([f["bg_inter"], f["fg_inter"]], np.int64)
        seg.fb_union += np.array([f["bg_union"], f["fg_union"]], np.int64)
    return seg


# ------------------------------------------------------------------------------------------------------
# the loop


def _records_path(out_dir: str, row: str, split: str) -> str:
    return os.path.join(out_dir, f"{row}__{split}.jsonl")


def _part_path(path: str, index: int) -> str:
    """Process `index`'s records of a run over several processes (merged into `path` at the end)."""
    return f"{path[:-len('.jsonl')]}.process{index}.jsonl"


def _parts(path: str) -> list[str]:
    return sorted(glob.glob(glob.escape(path[:-len(".jsonl")]) + ".process*.jsonl"))


def _load_all(path: str) -> dict[int, dict]:
    """Records of the main file and of any process parts (an interrupted multi-process run's included)."""
    done = load_records(path)
    for part in _parts(path):
        done.update(load_records(part))
    return done


def _merge_parts(path: str) -> None:
    """Append the parts' records not in the main file to it, in episode order, and remove the parts."""
    parts = _parts(path)
    if not parts:
        return
    have = load_records(path)
    new = {}
    for part in parts:
        new.update({i: r for i, r in load_records(part).items() if i not in have})
    with open(path, "a") as f:
        f.writelines(json.dumps(new[i]) + "\n" for i in sorted(new))
    for part in parts:
        os.remove(part)


def load_records(path: str) -> dict[int, dict]:
    done = {}
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:  # a line cut by a kill: redone
                    continue
                done[int(r["episode"])] = r
    return done


def evaluate(ds, runner: Runner, spec: EvalSpec, out_dir: str | None = None, row: str = "model",
             progress: bool = True, keep_maps: Sequence[int] = (), maps_sink: dict | None = None,
             share: tuple[int, int] = (0, 1), sync=None) -> dict:
    """Run (or resume) `spec.episodes` episodes of `spec.split` with `runner`; returns the summary dict
    {'records', 'accuracy' (AccuracyTable cells), 'fss' (class IoU, mIoU, FB-IoU), 'random_object_A_Sem'}.

    ``keep_maps``: episode indices whose inputs and maps are stored in ``maps_sink[i]`` (for pictures).
    ``share=(i, n)``: process i of n runs every n-th batch of the episodes still to do (the batches of one
    process, so every episode sees the batch it would alone; a batch holding a `keep_maps` episode goes to
    process 0), writing ``<row>__<split>.process<i>.jsonl`` (needs `out_dir`, shared by the processes);
    ``sync(name)`` waits for every process. Every process returns the summary of all episodes; process 0
    then appends the parts to the main file in episode order and removes them.
    """
    index, count = share
    if count > 1 and not out_dir:
        raise ValueError("evaluating over several processes needs an out_dir (shared by them)")
    sync = sync or (lambda name: None)
    sampler = eval_sampler(ds, spec)
    path = _records_path(out_dir, row, spec.split) if out_dir else None
    sync(f"evaluate {row} {spec.split}: start")  # every process sees the same files
    done = _load_all(path) if path else {}
    done = {i: r for i, r in done.items() if "scorable" in r}  # records of an older version (no A_Loc): redone
    todo = [i for i in range(spec.episodes) if i not in done or i in keep_maps]
    batches = [todo[s:s + spec.batch_size] for s in range(0, len(todo), spec.batch_size)]
    owner = [0 if any(i in keep_maps for i in b) else k % count for k, b in enumerate(batches)]
    todo = [i for b, o in zip(batches, owner) if o == index for i in b]
    f = None
    if path:
        os.makedirs(out_dir, exist_ok=True)
        f = open(path if count == 1 else _part_path(path, index), "a")
    bar = tqdm(total=spec.episodes, initial=spec.episodes - len([i for i in todo if i not in done]),
               desc=f"{row} {spec.split}", disable=not progress, dynamic_ncols=True, file=sys.stderr)
    try:
        for start in range(0, len(todo), spec.batch_size):
            idx = todo[start:start + spec.batch_size]
            items = [episode_item(sampler, i) for i in idx]
            pad = spec.batch_size - len(items)
            batch = {k: np.stack([it[k] for it in items] + [items[-1][k]] * pad) for k in items[0]}
            maps = runner(batch)
            for j, (i, it) in enumerate(zip(idx, items)):
                m = {k: v[j] for k, v in maps.items()}
                if i in keep_maps and maps_sink is not None:
                    maps_sink[i] = {"item": it, "maps": m}
                if i in done:
                    continue
                ex = ds.example(spec.split, int(it["frame"]))
                rec = episode_record(i, it, m, ex, spec)
                done[i] = rec
                if f:
                    f.write(json.dumps(rec) + "\n")
                    f.flush()
                bar.update(1)
    finally:
        bar.close()
        if f:
            f.close()
    if count > 1:
        sync(f"evaluate {row} {spec.split}: written")
        done = _load_all(path)
        sync(f"evaluate {row} {spec.split}: read")
    if path and index == 0:
        _merge_parts(path)
    return summarize([done[i] for i in sorted(done) if i < spec.episodes], row, spec.split, spec.unscorable)


def episode_record(i: int, item: dict, maps: dict, ex: dict, spec: EvalSpec) -> dict:
    target = int(item["target_id"])
    mask = np.asarray(ex["label"]) == target + 1 if target >= 0 else None  # the sampler's window (augment_query)
    geom = ViewGeometry.of_frame(ex["depth"].shape, spec.image_size, spec.crop_size, mask)
    grasp = decode_grasp(maps, geom, ex["depth"], np.asarray(ex["camK"]), item["query_depth_mm"], spec.border)
    rec = {"episode": int(i), "frame": int(item["frame"]), "scene_id": int(ex.get("scene_id", -1)),
           "ann_id": int(ex.get("ann_id", -1)), "target_id": target, "grasp": grasp,
           "view": [geom.top, geom.left, geom.crop], **score_episode(grasp, np.asarray(ex["rects"]), target, geom)}
    objs = [int(o) for o, n in zip(ex["object_ids"], ex["object_pixels"]) if n > 0]
    rec["n_objects"] = len(objs)
    rec["random_object_hit"] = (1.0 / len(objs)) if target in objs else 0.0
    if "fss_mask" in maps:
        rec["fss"] = fss_counts(np.asarray(maps["fss_mask"]), np.asarray(item["fss_label"]))
    return rec


def summarize(records: Sequence[dict], row: str, split: str, unscorable: str = "fail") -> dict:
    table = AccuracyTable(unscorable=unscorable)
    table.add_many(row, split, records)
    seg = seg_from_records(records)
    ciou = seg.class_iou()
    return {
        "row": row, "split": split, "n": len(records), "records": list(records),
        "unscorable": sum(not r["scorable"] for r in records),
        "accuracy": table.results().get(row, {}).get(split, {}),
        "fss": {"class_iou": {str(c): v for c, v in ciou.items()},
                "miou": float(np.nanmean(list(ciou.values()))) if ciou else math.nan,
                "fb_iou": seg.fb_iou() if seg.n_episodes else math.nan, "n_episodes": seg.n_episodes},
        "random_object_A_Sem": float(np.mean([r["random_object_hit"] for r in records])) if records else math.nan,
    }
