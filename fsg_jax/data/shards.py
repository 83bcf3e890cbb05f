"""Per-scene shards of `fsg-jax convert` (``<out>/_scenes/scene_%04d.npz``): what phase 1 writes and phase 2
(the tfds builder) reads.

A shard holds, per frame ``AAAA``, the PNG bytes ``AAAA.<field>`` of `PNG_FIELDS` and the arrays
``AAAA.rects``, ``.rect_widths_m``, ``.object_ids``, ``.object_pixels``; per scene ``ann_ids``, ``camK`` and
``_source``: JSON naming where the scene came from (`scene_source`), so that a shard converted from another
root, or from files changed since, is never taken for a finished scene. Shards are written with fixed zip
timestamps: the same scene converted twice gives the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Iterator

import numpy as np

from fsg_jax.data.output_files import savez_deterministic

SHARD_DIR = "_scenes"
PNG_FIELDS = ("rgb", "depth", "label", "owner", "angle", "width")
SOURCE_KEY = "_source"


def shard_path(out: str, scene_id: int) -> str:
    return os.path.join(out, SHARD_DIR, f"scene_{scene_id:04d}.npz")


def _scene_files(root: str, scene_id: int, object_ids: list[int]) -> list[str]:
    """Every file a conversion of the scene reads: its scene folder, its collision labels and the grasp
    labels of its objects (those that exist; a missing one fails the conversion itself)."""
    name = f"scene_{scene_id:04d}"
    files = []
    for top in (os.path.join(root, "scenes", name), os.path.join(root, "collision_label", name)):
        for dirpath, dirnames, filenames in os.walk(top):
            dirnames.sort()
            files += [os.path.join(dirpath, f) for f in sorted(filenames)]
    labels = [os.path.join(root, "grasp_label", f"{o:03d}_labels.npz") for o in sorted(object_ids)]
    return files + [p for p in labels if os.path.isfile(p)]


def scene_source(root: str, scene_id: int, object_ids: list[int]) -> dict:
    """The identity of a scene's source: the root's real path, the scene id and a fingerprint of the
    (relative path, size, modification time) of every file the conversion reads — the quick check rsync
    uses; hashing contents would re-read the whole root on every resume."""
    real = os.path.realpath(root)
    digest = hashlib.sha256()
    for path in _scene_files(real, scene_id, object_ids):
        st = os.stat(path)
        digest.update(f"{os.path.relpath(path, real)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return {"root": real, "scene_id": int(scene_id), "fingerprint": digest.hexdigest()}


def write_shard(path: str, arrays: dict[str, np.ndarray], source: dict) -> None:
    """Write a scene's shard atomically (a temporary sibling renamed into place)."""
    record = np.frombuffer(json.dumps(source, sort_keys=True).encode(), np.uint8)
    savez_deterministic(path, {**arrays, SOURCE_KEY: record}, compress=False)


def read_shard_source(path: str) -> dict | None:
    """The `scene_source` recorded in a shard; None for a shard without one (or one that cannot be read)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(z[SOURCE_KEY].tobytes()) if SOURCE_KEY in z.files else None
    except (OSError, ValueError, KeyError):
        return None


def _scene_of(path: str) -> int:
    return int(os.path.basename(path)[6:10])


def iter_shard_examples(path: str) -> Iterator[tuple[str, dict]]:
    """(key, example) of every frame of a scene shard, in frame order."""
    scene_id = _scene_of(path)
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


def shard_index(path: str, min_pixels: int) -> tuple[list[list[int]], list[dict[int, bool]]]:
    """([scene, ann] per frame, {obj_id: covers >= min_pixels} per frame) of a shard."""
    scene_id = _scene_of(path)
    frames, classes = [], []
    with np.load(path, allow_pickle=False) as z:
        for ann in z["ann_ids"].tolist():
            ids, px = z[f"{ann:04d}.object_ids"], z[f"{ann:04d}.object_pixels"]
            frames.append([scene_id, ann])
            classes.append({int(i): bool(n >= min_pixels) for i, n in zip(ids, px)})
    return frames, classes
