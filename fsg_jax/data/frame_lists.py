"""Which frames of a split a stage trains or validates on: upstream's list files, or a per-scene subset.

Upstream FSG-Net's grasp stages read `lists/train_split.txt` (3,655 frames of scenes 0-99, about 37 of each
scene's 256 views) and `lists/validation_split.txt` (1,506 frames of scenes 100-129, about 50 views each),
one frame a line: ``scene_XXXX/<camera>/rgb/NNNN.png <label> <depth> <rect>``; only the first field
matters here (the camera and the frame come from its path). Without a list, `per_scene_subset` keeps a
deterministic subset of that size, so an epoch means what it meant upstream (docs/fidelity.md).
"""

from __future__ import annotations

import os
import re
from typing import Sequence

import numpy as np

_FRAME = re.compile(r"scene_(\d+)/([^/\s]+)/rgb/(\d+)\.png$")
SUBSET_SALT = 29  # the per-scene draw's seed is (scene id, SUBSET_SALT): the same subset for every run


def read_frame_list(path: str, what: str, camera: str | None = None) -> list[tuple[int, int, int]]:
    """[(scene id, frame id, line number)] of an upstream-format list; one-line errors name `what`, the
    file and the line (a malformed line, or a camera other than the dataset's `camera`)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} ({what}) does not exist")
    out = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            first = line.split()[0] if line.split() else ""
            if not first:
                continue
            m = _FRAME.search(first)
            if m is None:
                raise ValueError(f"{path} line {n} ({what}): expected 'scene_XXXX/<camera>/rgb/NNNN.png ...', "
                                 f"got {first[:80]!r}")
            if camera is not None and m.group(2) != camera:
                raise ValueError(f"{path} line {n} ({what}): a {m.group(2)} frame, but the dataset holds {camera} "
                                 "frames")
            out.append((int(m.group(1)), int(m.group(3)), n))
    if not out:
        raise ValueError(f"{path} ({what}) lists no frame")
    return out


def listed_indices(frames: Sequence[tuple[int, int]], listed: Sequence[tuple[int, int, int]], path: str,
                   what: str, split: str) -> list[int]:
    """Record indices of the listed frames in `frames` ((scene, frame) of each record of `split`); a listed
    frame the split lacks is one error naming the list and the line."""
    where = {(int(s), int(a)): i for i, (s, a) in enumerate(frames)}
    out = []
    for scene, ann, n in listed:
        i = where.get((scene, ann))
        if i is None:
            raise ValueError(f"{path} line {n} ({what}): scene {scene:04d} frame {ann:04d} is not in split "
                             f"{split!r} of the dataset")
        out.append(i)
    return sorted(set(out))


def per_scene_subset(frames: Sequence[tuple[int, int]], views: int) -> list[int]:
    """Record indices of at most `views` frames of each scene, drawn without replacement with the seed
    (scene id, `SUBSET_SALT`): the same frames whatever the run's seed, and a scene's draw does not depend on
    the others."""
    by_scene: dict[int, list[int]] = {}
    for i, (scene, _) in enumerate(frames):
        by_scene.setdefault(int(scene), []).append(i)
    out = []
    for scene, idx in sorted(by_scene.items()):
        if len(idx) > views:
            idx = np.random.default_rng([scene, SUBSET_SALT]).choice(idx, views, replace=False).tolist()
        out.extend(int(i) for i in idx)
    return sorted(out)
