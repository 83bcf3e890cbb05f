"""Few-shot fine-tune (stage 1) of PFENet on one fold, for the few-shot table (`experiments/table2.py`,
work dirs ``fss_pfenet_fold<N>``). Same recipe as ASGNet's (`_common.fss_config`); trunk frozen.

Launch (paper setting; COCO PFENet weights imported with `fsg-jax import-weights --name pfenet` first)::

    fsg-jax train --config experiments/fss_pfenet.py:fold=3 --workdir runs/fss_pfenet_fold3 \
        --config.data.path=/data/graspnet_offline --config.init.fss=weights/pfenet_coco_5shot

Quick (synthetic dataset, CPU)::

    fsg-jax train --config experiments/fss_pfenet.py:quick,fold=3 --workdir runs/fss_pfenet_fold3_quick

The quick trunk is the quick ASGNet's (one block per stage, width 8, reduce_dim 64, feature dropout 0.1)
*with* layer4: PFENet's training-free prior is the cosine similarity of the query's and the masked support's
layer4 features (no gradient flows through it, as upstream, so the quick run's layer4 keeps its random
weights; its BatchNorm averages are updated).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import fss_config  # noqa: E402

QUICK_PFENET = dict(layers=[1, 1, 1, 1], width=8, stem_width=8, reduce_dim=64, feat_dropout_rate=0.1)


def get_config(arg=None):
    return fss_config(arg, "pfenet", QUICK_PFENET, __file__)
