"""A hand-built two-object frame in the offline dataset's record layout, whose answers are known (tests)."""

from __future__ import annotations

import numpy as np

# the GT grasp centres (u, v) of object 1 (the target in the tests) and object 2; each has one horizontal
# rect of 30 px opening, jaw 20 px
CENTRES = ((20, 20), (44, 44))


def two_object_frame(i: int, size: int = 64, fx: float = 500.0, depth_mm: int = 500) -> dict:
    """Frame `i` (ann id) of scene 130: objects 1 (red) and 2 (green) on a grey `size` x `size` table, every
    pixel `depth_mm` away, camera focal length `fx` with the principal point at the centre; empty grasp maps."""
    label = np.zeros((size, size), np.uint8)
    label[10:31, 5:36] = 2  # object 1 (label = id + 1)
    label[34:55, 29:60] = 3  # object 2
    rgb = np.full((size, size, 3), 90, np.uint8)
    rgb[label == 2] = (200, 40, 40)
    rgb[label == 3] = (40, 200, 40)
    rects = np.array([[u, v, u + 15, v, 20, 0.1, k + 1] for k, (u, v) in enumerate(CENTRES)], np.float32)
    z = np.zeros((size, size), np.uint8)
    return {"rgb": rgb, "depth": np.full((size, size), depth_mm, np.uint16), "label": label, "owner": z,
            "angle": z, "width": z, "rects": rects, "object_ids": np.array([1, 2], np.int32),
            "object_pixels": np.array([(label == 2).sum(), (label == 3).sum()], np.int32),
            "camK": np.array([[fx, 0, size / 2], [0, fx, size / 2], [0, 0, 1]]), "scene_id": 130, "ann_id": i}
