"""Few-shot fine-tune (stage 1) of SCL-PFENet on one fold, for the few-shot table (`experiments/table2.py`,
work dirs ``fss_scl_fold<N>``). Same recipe as ASGNet's (`_common.fss_config`), except that SCL trains
1-shot, as upstream (its self-guided support passes take one support; there is no k-shot training code):
`data.shots` = 1 here, and the table evaluates it 5-shot (`eval.fss_shots`) with SCL's inference-only
cross-guided fusion. The loss adds both support passes' CE + aux CE (`losses.scl_support_loss`).

Launch (paper setting; COCO SCL weights imported with `fsg-jax import-weights --name scl` first)::

    fsg-jax train --config experiments/fss_scl.py:fold=3 --workdir runs/fss_scl_fold3 \
        --config.data.path=/data/graspnet_offline --config.init.fss=weights/scl_coco_1shot

Quick (synthetic dataset, CPU; PFENet's quick trunk with layer4, `fss_pfenet.QUICK_PFENET`)::

    fsg-jax train --config experiments/fss_scl.py:quick,fold=3 --workdir runs/fss_scl_fold3_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import fss_config  # noqa: E402
from fss_pfenet import QUICK_PFENET  # noqa: E402


def get_config(arg=None):
    config = fss_config(arg, "scl", QUICK_PFENET, __file__)
    config.data.shots = 1
    return config
