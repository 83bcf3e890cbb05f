"""Few-shot fine-tune (stage 1) of ASGNet, FSG-Net's few-shot module, on one fold (`fold=N`, default 3):
trains the head on the other folds' classes, validates on the fold's classes (test_seen). SGD momentum
0.9, wd 1e-4, poly 0.9; trunk frozen (`_common.fss_config`). Work dirs ``fss_fold<N>`` (what
`experiments/quality.py`, `joint.py` and the tables read).

Launch (paper setting; COCO ASGNet weights imported with `fsg-jax import-weights` first)::

    fsg-jax train --config experiments/fss_asgnet.py:fold=3 --workdir runs/fss_fold3 \
        --config.data.path=/data/graspnet_offline --config.init.fss=weights/asgnet_coco_5shot

Quick (synthetic dataset, CPU)::

    fsg-jax train --config experiments/fss_asgnet.py:quick,fold=3 --workdir runs/fss_fold3_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import fss_config  # noqa: E402


def get_config(arg=None):
    return fss_config(arg, "asgnet", None, __file__)  # quick: base_config's ASGNet (no layer4)
