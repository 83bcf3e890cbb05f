"""Few-shot fine-tune (stage 1) of ASGNet on fold 0: trains the head on the other folds' classes,
validates on fold 0's classes (test_seen). SGD momentum 0.9, wd 1e-4, poly 0.9; trunk frozen.

Launch (paper setting; COCO ASGNet weights imported with `fsg-jax import-weights` first)::

    fsg-jax train --config experiments/fss_fold0.py --workdir runs/fss_fold0 \
        --config.data.path=/data/graspnet_offline --config.init.fss=weights/asgnet_coco_5shot

Quick (synthetic dataset, CPU)::

    fsg-jax train --config experiments/fss_fold0.py:quick --workdir runs/fss_fold0_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import parse_arg  # noqa: E402

from fsg_jax.train.config import base_config  # noqa: E402


def get_config(arg=None):
    variant, _ = parse_arg(arg)
    config = base_config("fss", variant)
    config.data.fold = 0
    return config
