"""Quality module (stage 4): smooth L1 vs the blurred 1/0.25/0 target; backbone and FSS (fold 3) frozen.

Trains on the classes the fold-3 FSS fine-tune never saw (everything but folds 0-2).

Launch (paper setting, GraspNet offline dataset at data.path)::

    fsg-jax train --config experiments/quality.py --workdir runs/quality --config.data.path=/data/graspnet_offline

Quick (synthetic dataset, CPU, minutes)::

    fsg-jax train --config experiments/quality.py:quick --workdir runs/quality_quick

Out of fold (what `make demo` does; needs the four few-shot folds' work dirs runs/fss_fold{0..3}[_quick]):
step s draws targets of fold s mod 4 and runs that fold's few-shot module (`train.out_of_fold_fss`)::

    fsg-jax train --config experiments/quality.py:quick,out_of_fold=1 --workdir runs/quality_oof_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import stage_config, workdir  # noqa: E402


def get_config(arg=None):
    config, variant, kv = stage_config(arg, "quality", __file__, init={"backbone": "backbone", "fss": "fss_fold3"},
                                       keys=("out_of_fold",))
    if kv.get("out_of_fold", "0") not in ("0", "1"):
        raise ValueError(f"{__file__}: out_of_fold must be 0 or 1, got {kv['out_of_fold']!r}")
    if kv.get("out_of_fold") == "1":
        config.train.out_of_fold_fss = [workdir(f"fss_fold{k}", variant) for k in range(len(config.data.folds))]
    if variant == "quick":
        config.train.num_steps = 1000  # 150 steps left the quality map's maximum on border artefacts (demo)
    return config
